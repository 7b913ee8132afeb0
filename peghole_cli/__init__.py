"""peghole: autonomous peg-in-hole with stereo 3D-DIC and admittance control."""

__version__ = "0.1.0"
