"""The libfranka_stub backend (see backend.py)."""
