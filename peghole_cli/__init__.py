"""peghole: autonomous peg-in-hole with stereo 3D-DIC and admittance control."""

import os as _os

# MuJoCo picks its OpenGL backend at import time; offscreen EGL is what works on a headless
# machine. Set here so that any import order (tools, tests, plugins) renders.
_os.environ.setdefault("MUJOCO_GL", "egl")
_os.environ.setdefault("PYOPENGL_PLATFORM", _os.environ["MUJOCO_GL"])

__version__ = "0.1.0"
