"""The pybullet backend (see backend.py)."""
