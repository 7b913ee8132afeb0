"""MuJoCo backend. Offscreen rendering needs an OpenGL platform chosen before mujoco is imported:
EGL by default (``MUJOCO_GL`` from the environment wins)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
