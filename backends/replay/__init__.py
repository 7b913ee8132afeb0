"""The replay backend (see backend.py)."""
