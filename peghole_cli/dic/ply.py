"""The PLY format moved to `peghole_cli.ply` (a bottom-layer artefact format); kept for callers."""

from peghole_cli.ply import read_ply, write_ply

__all__ = ["read_ply", "write_ply"]
