"""Small meshcat scene elements meshcat-python 0.3.2 lacks: text labels, polylines, triads.

Labels are three.js Sprites (they always face the camera) textured with the viewer's own
``_text`` canvas texture.
"""

from __future__ import annotations

import numpy as np
from meshcat import geometry as g

VIEW_COLORS = np.array([
    [1.00, 0.50, 0.00],  # orange
    [0.00, 0.85, 1.00],  # cyan
    [0.60, 0.30, 1.00],  # violet
    [1.00, 0.45, 0.65],  # pink
    [0.00, 0.60, 0.50],  # teal
    [0.65, 0.40, 0.10],  # brown
], dtype=np.float32)
"""Per-view cloud colours: saturated hues that neither the robot (white/grey), the background
(blue gradient) nor the truth (green) / estimate (yellow) markers use."""


def hex_color(rgb) -> int:
    r, g_, b = (int(round(255 * float(c))) for c in rgb)
    return (r << 16) | (g_ << 8) | b


class TextTexture(g.Texture):
    def __init__(self, text: str, font_size: int = 56, font_face: str = "sans-serif"):
        super().__init__()
        self.text, self.font_size, self.font_face = text, font_size, font_face

    def lower(self, object_data):
        return {"uuid": self.uuid, "type": "_text", "text": self.text,
                "font_size": self.font_size, "font_face": self.font_face}


class SpriteMaterial(g.Material):
    def __init__(self, texture: g.Texture, color: int = 0xFFFFFF):
        super().__init__()
        self.texture, self.color = texture, color

    def lower(self, object_data):
        return {"uuid": self.uuid, "type": "SpriteMaterial", "color": self.color,
                "map": self.texture.lower_in_object(object_data), "transparent": True,
                "depthTest": False, "sizeAttenuation": True}


class Label(g.Object):
    """A camera-facing text label ``size_m`` wide (the canvas is square; text on its midline)."""

    def __init__(self, text: str, size_m: float = 0.08, color: int = 0x000000):
        g.SceneElement.__init__(self)  # a Sprite has no geometry of its own
        self.material = SpriteMaterial(TextTexture(text), color=color)
        self.size_m = size_m

    def lower(self):
        data = {"metadata": {"version": 4.5, "type": "Object"}, "geometries": [],
                "materials": [], "textures": []}
        m = np.diag([self.size_m, self.size_m, 1.0, 1.0])
        data["object"] = {"uuid": self.uuid, "type": "Sprite",
                          "material": self.material.lower_in_object(data),
                          "matrix": list(m.T.flatten()), "renderOrder": 10}
        return data


def polyline(points: np.ndarray, color: int) -> g.Line:
    """A connected line through (N, 3) points."""
    pts = np.ascontiguousarray(np.asarray(points, dtype=np.float32).T)
    return g.Line(g.PointsGeometry(pts), g.LineBasicMaterial(color=color))


def segments(starts: np.ndarray, ends: np.ndarray, color: int) -> g.LineSegments:
    pts = np.empty((2 * len(starts), 3), dtype=np.float32)
    pts[0::2], pts[1::2] = starts, ends
    return g.LineSegments(g.PointsGeometry(np.ascontiguousarray(pts.T)),
                          g.LineBasicMaterial(color=color))


def triad(scale_m: float, tint: float = 0.0) -> g.LineSegments:
    """x red, y green, z blue; ``tint`` > 0 whitens the colours (truth vs estimate)."""
    pos = np.array([[0, 0, 0], [scale_m, 0, 0], [0, 0, 0], [0, scale_m, 0],
                    [0, 0, 0], [0, 0, scale_m]], dtype=np.float32).T
    base = np.array([[1, 0, 0], [1, 0, 0], [0, 1, 0], [0, 1, 0], [0, 0, 1], [0, 0, 1]], float)
    col = (base + tint * (1 - base)).astype(np.float32).T
    return g.LineSegments(g.PointsGeometry(np.ascontiguousarray(pos), np.ascontiguousarray(col)),
                          g.LineBasicMaterial(vertexColors=True))


def cloud(points: np.ndarray, colors: np.ndarray, size_m: float) -> g.Points:
    return g.PointCloud(np.ascontiguousarray(np.asarray(points, np.float32).T),
                        np.ascontiguousarray(np.asarray(colors, np.float32).T), size=size_m)


def trimesh(vertices: np.ndarray, faces: np.ndarray, material) -> g.Mesh:
    return g.Mesh(g.TriangularMeshGeometry(vertices, faces), material)


_TURBO = np.array([[0.19, 0.07, 0.23], [0.27, 0.51, 0.96], [0.10, 0.90, 0.71],
                   [0.64, 0.99, 0.24], [0.98, 0.73, 0.22], [0.90, 0.29, 0.05], [0.48, 0.02, 0.01]])


def colormap(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """(N, 3) colours of ``values`` on a turbo-like ramp from ``lo`` (dark blue) to ``hi`` (red)."""
    x = np.clip((np.asarray(values, float) - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    knots = np.linspace(0.0, 1.0, len(_TURBO))
    return np.column_stack([np.interp(x, knots, _TURBO[:, c]) for c in range(3)]).astype(np.float32)
