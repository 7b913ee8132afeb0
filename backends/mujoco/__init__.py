"""The mujoco backend (see backend.py)."""
