"""The workpiece: a 2 mm steel sheet formed into a flat region, a cylindrical bend and a tilted
flat region (extruded along y), standing on its bent-down end flanges, with unchamfered holes whose
axes are the local surface normals (paper §II, Fig. 3).

Workpiece frame W: origin on the table under the centre of the footprint, x along the sheet
length, z up.  The profile of the TOP surface is a curve z(x) parameterised by its arc length s;
the sheet lies below it (thickness along the local normal).  A surface point is (s, y).

Three representations are built from the same numbers:
  - a visual mesh of the top surface with texture coordinates (u = s / S, v = (y + W/2) / W) and a
    speckle texture in which the holes are painted dark;
  - collision boxes: chords of the profile, with square patches cut out around each hole, each
    patch filled by a ring of boxes whose inner faces are tangent to the hole circle (so the free
    hole is a 24-gon of inradius = the hole radius: the radial clearance to the peg is real);
  - ground truth: one frame Σh per hole (origin at the hole centre on the top surface, z = a_h the
    outward normal, x along the profile tangent).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from peghole_cli.config import WorkpieceConfig
from peghole_cli.geometry import pose
from peghole_cli.scene.speckle import HOLE_GL, draw_discs, speckle_image

N_RING = 24
PATCH_HALF_M = 0.012
"""Half side of the square cut out of the sheet boxes around a hole (filled by the ring)."""
ARC_SEGMENT_M = 0.004
HOLE_SPOTS = (
    ("flat", 0.30, -0.040), ("flat", 0.70, 0.045), ("arc", 0.50, 0.0), ("tilted", 0.50, -0.035),
    ("flat", 0.30, 0.040), ("flat", 0.70, -0.040), ("tilted", 0.50, 0.040), ("tilted", 0.80, 0.0),
)
"""Hole places: (region, fraction of the region's developed length, y [m]); the first n are used.
Hole 1 and 2 are on the flat part, 3 on the bend, 4 on the tilted part, so their tilts differ."""


@dataclass(frozen=True)
class SheetProfile:
    """Top-surface profile: flat (length a) → arc (radius rho, angle theta) → tilted (length b)."""

    flat_m: float
    bend_radius_m: float
    bend_angle_rad: float
    tilted_m: float
    base_height_m: float
    x0_m: float

    @property
    def arc_m(self) -> float:
        return self.bend_radius_m * self.bend_angle_rad

    @property
    def total_m(self) -> float:
        return self.flat_m + self.arc_m + self.tilted_m

    def region_start_m(self, region: str) -> float:
        return {"flat": 0.0, "arc": self.flat_m, "tilted": self.flat_m + self.arc_m}[region]

    def region_length_m(self, region: str) -> float:
        return {"flat": self.flat_m, "arc": self.arc_m, "tilted": self.tilted_m}[region]

    def alpha(self, s: ArrayLike) -> np.ndarray:
        """Slope angle of the profile at arc length s."""
        s = np.asarray(s, dtype=float)
        return np.clip((s - self.flat_m) / max(self.bend_radius_m, 1e-12), 0.0, self.bend_angle_rad)

    def point(self, s: ArrayLike) -> np.ndarray:
        """(..., 2) array of (x, z) of the top surface in W."""
        s = np.asarray(s, dtype=float)
        a, rho, th = self.flat_m, self.bend_radius_m, self.bend_angle_rad
        phi = self.alpha(s)
        s_flat = np.minimum(s, a)
        s_tilt = np.maximum(s - a - self.arc_m, 0.0)
        x = self.x0_m + s_flat + rho * np.sin(phi) + s_tilt * np.cos(th)
        z = self.base_height_m + rho * (1.0 - np.cos(phi)) + s_tilt * np.sin(th)
        return np.stack([x, z], axis=-1)

    def T_workpiece_surface(self, s: float, y: float) -> np.ndarray:
        """Frame at surface point (s, y): x = tangent, y = W's y, z = outward normal."""
        al = float(self.alpha(s))
        x, z = self.point(s)
        R = np.array([[np.cos(al), 0.0, -np.sin(al)], [0.0, 1.0, 0.0],
                      [np.sin(al), 0.0, np.cos(al)]])
        return pose(R, np.array([x, y, z]))


def make_profile(cfg: WorkpieceConfig) -> SheetProfile:
    """Profile whose footprint is ``length_m`` long, centred on the W origin."""
    th = np.deg2rad(cfg.bend_angle_deg)
    b = (cfg.length_m - cfg.flat_length_m - cfg.bend_radius_m * np.sin(th)) / np.cos(th)
    if b < 2.5 * PATCH_HALF_M:
        raise ValueError(f"workpiece: flat_length_m + bend leave only {b * 1e3:.1f} mm for the "
                         f"tilted region of a {cfg.length_m * 1e3:.0f} mm sheet")
    return SheetProfile(cfg.flat_length_m, cfg.bend_radius_m, th, b, cfg.base_height_m,
                        -cfg.length_m / 2)


@dataclass(frozen=True)
class Box:
    half_size_m: np.ndarray
    T_workpiece_box: np.ndarray


@dataclass(frozen=True)
class Workpiece:
    """Everything a backend needs to build the workpiece, in the workpiece frame W.

    Attributes:
      hole_s_y_m: (n, 2) developed hole positions (s, y).
      T_workpiece_hole: (n, 4, 4) hole frames Σh.
      boxes: collision (and flange/leg visual) boxes.
      leg_boxes: indices of `boxes` that are the end flanges (rendered plain white).
      vertices_m, faces, texcoords: visual mesh of the top surface.
      texture: uint8 (rows, cols) grey speckle texture; row 0 is v = 0, column 0 is u = 0.
    """

    config: WorkpieceConfig
    profile: SheetProfile
    hole_s_y_m: np.ndarray
    T_workpiece_hole: np.ndarray
    boxes: tuple[Box, ...]
    leg_boxes: tuple[int, ...]
    vertices_m: np.ndarray
    faces: np.ndarray
    texcoords: np.ndarray
    texture: np.ndarray

    @property
    def hole_radius_m(self) -> float:
        return 0.5 * self.config.hole_diameter_m


def hole_positions(cfg: WorkpieceConfig, prof: SheetProfile) -> np.ndarray:
    """(n, 2) (s, y) of the first ``n_holes`` spots, checked to keep their patch on the sheet."""
    r_out = ring_outer_radius_m()
    out = []
    for region, frac, y in HOLE_SPOTS[: cfg.n_holes]:
        s = prof.region_start_m(region) + frac * prof.region_length_m(region)
        if not (r_out <= s <= prof.total_m - r_out and abs(y) <= cfg.width_m / 2 - r_out):
            raise ValueError(f"workpiece: hole at s={s:.3f} m, y={y:.3f} m is too close to an edge")
        out.append((s, y))
    return np.array(out)


def ring_outer_radius_m() -> float:
    return PATCH_HALF_M * np.sqrt(2.0) + 5e-4


def ring_boxes(T_workpiece_hole: np.ndarray, radius_m: float, thickness_m: float) -> list[Box]:
    """N_RING boxes around a hole, inner faces at ``radius_m``, top faces on the hole's plane."""
    r_out = ring_outer_radius_m()
    half = np.array([(r_out - radius_m) / 2, r_out * np.tan(np.pi / N_RING) * 1.2, thickness_m / 2])
    boxes = []
    for k in range(N_RING):
        phi = 2 * np.pi * k / N_RING
        c, s = np.cos(phi), np.sin(phi)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        r_c = (radius_m + r_out) / 2
        T = pose(R, np.array([r_c * c, r_c * s, -thickness_m / 2]))
        boxes.append(Box(half, T_workpiece_hole @ T))
    return boxes


def _breakpoints(prof: SheetProfile, holes_sy: np.ndarray) -> np.ndarray:
    n_arc = max(1, int(np.ceil(prof.arc_m / ARC_SEGMENT_M))) if prof.arc_m > 0 else 0
    s = [0.0, prof.total_m, *(prof.flat_m + prof.arc_m * np.arange(n_arc + 1) / max(n_arc, 1))]
    for sh, _ in holes_sy:
        s += [sh - PATCH_HALF_M, sh + PATCH_HALF_M]
    return np.unique(np.round(np.clip(s, 0.0, prof.total_m), 12))


def _free_y_intervals(s_mid: float, holes_sy: np.ndarray, half_w: float) -> list[tuple[float,
                                                                                       float]]:
    cuts = sorted((y - PATCH_HALF_M, y + PATCH_HALF_M) for s, y in holes_sy
                  if abs(s_mid - s) < PATCH_HALF_M)
    free, lo = [], -half_w
    for a, b in cuts:
        if a > lo:
            free.append((lo, a))
        lo = max(lo, b)
    if lo < half_w:
        free.append((lo, half_w))
    return free


def _chord_box(prof: SheetProfile, s0: float, s1: float, y0: float, y1: float, t: float) -> Box:
    p0, p1 = prof.point(s0), prof.point(s1)
    length = float(np.linalg.norm(p1 - p0))
    d = (p1 - p0) / length
    n = np.array([-d[1], d[0]])
    c = (p0 + p1) / 2 - n * t / 2
    R = np.array([[d[0], 0.0, n[0]], [0.0, 1.0, 0.0], [d[1], 0.0, n[1]]])
    return Box(np.array([length / 2 + 1e-4, (y1 - y0) / 2, t / 2]),
               pose(R, np.array([c[0], (y0 + y1) / 2, c[1]])))


def sheet_boxes(prof: SheetProfile, holes_sy: np.ndarray, width_m: float, t: float) -> list[Box]:
    """Chord boxes of the profile, minus the square patches around the holes."""
    s = _breakpoints(prof, holes_sy)
    boxes = []
    for s0, s1 in zip(s[:-1], s[1:]):
        if s1 - s0 < 1e-6:
            continue
        for y0, y1 in _free_y_intervals(0.5 * (s0 + s1), holes_sy, width_m / 2):
            boxes.append(_chord_box(prof, s0, s1, y0, y1, t))
    return boxes


def leg_boxes(prof: SheetProfile, width_m: float, t: float) -> list[Box]:
    """The two end flanges bent down to the table."""
    out = []
    for s, inward in ((0.0, 1.0), (prof.total_m, -1.0)):
        x, z = prof.point(s)
        out.append(Box(np.array([t / 2, width_m / 2, (z - t) / 2]),
                       pose(np.eye(3), np.array([x + inward * t / 2, 0.0, (z - t) / 2]))))
    return out


def top_mesh(prof: SheetProfile, holes_sy: np.ndarray, width_m: float):
    """Vertices, triangles and texture coordinates of the top surface (a strip along s)."""
    s = _breakpoints(prof, holes_sy)
    xz = prof.point(s)
    verts, uv = [], []
    for y, v in ((-width_m / 2, 0.0), (width_m / 2, 1.0)):
        verts.append(np.column_stack([xz[:, 0], np.full(len(s), y), xz[:, 1]]))
        uv.append(np.column_stack([s / prof.total_m, np.full(len(s), v)]))
    n = len(s)
    i = np.arange(n - 1)
    faces = np.concatenate([np.column_stack([i, i + 1, n + i + 1]),
                            np.column_stack([i, n + i + 1, n + i])])
    return np.concatenate(verts), faces.astype(np.int32), np.concatenate(uv)


def texture_size_px(cfg: WorkpieceConfig, prof: SheetProfile) -> tuple[int, int, float]:
    """(columns, rows, px per m) of the sheet texture."""
    cols = cfg.texture_px
    px_per_m = cols / prof.total_m
    return cols, int(round(cfg.width_m * px_per_m)), px_per_m


def texture_hole_discs(cfg: WorkpieceConfig, prof: SheetProfile,
                       holes_sy: np.ndarray) -> tuple[np.ndarray, float, float]:
    """The holes' discs in the sheet texture: centres (pixel coordinates), radius [px], px per m.
    """
    cols, rows, px_per_m = texture_size_px(cfg, prof)
    # Texture coordinate u = s / S puts u = 0 on the left EDGE of column 0 (OpenGL sampling), so
    # texel j spans u in [j, j + 1] / cols and its centre, where the drawing's pixel coordinate j
    # lies, is at u = (j + 0.5) / cols: a point at u is at pixel coordinate u * cols - 0.5 (the
    # same along v with the rows).  Without the half texel the painted holes sat 0.03 mm off the
    # geometric ones, a bias the localisation then carried.
    centres = np.column_stack([holes_sy[:, 0] / prof.total_m * cols,
                               (holes_sy[:, 1] + cfg.width_m / 2) / cfg.width_m * rows]) - 0.5
    return centres, 0.5 * cfg.hole_diameter_m * px_per_m, px_per_m


def speckle_texture(cfg: WorkpieceConfig, prof: SheetProfile, holes_sy: np.ndarray,
                    speckle_radius_m: float, rng: np.random.Generator) -> np.ndarray:
    """The painted sheet as a texture (row = v along y, column = u along s); holes dark."""
    cols, rows, px_per_m = texture_size_px(cfg, prof)
    img = speckle_image(cols, rows, speckle_radius_m * px_per_m, cfg.speckle_coverage, rng)
    centres, radius_px, _ = texture_hole_discs(cfg, prof, holes_sy)
    draw_discs(img, centres, np.full(len(centres), radius_px), HOLE_GL)
    return img


def make_workpiece(cfg: WorkpieceConfig, speckle_radius_m: float,
                   rng: np.random.Generator) -> Workpiece:
    """Build the workpiece; only the speckle depends on ``rng``."""
    prof = make_profile(cfg)
    holes = hole_positions(cfg, prof)
    T_holes = np.array([prof.T_workpiece_surface(s, y) for s, y in holes])
    t = cfg.thickness_m
    boxes = sheet_boxes(prof, holes, cfg.width_m, t)
    for T in T_holes:
        boxes += ring_boxes(T, 0.5 * cfg.hole_diameter_m, t)
    legs = leg_boxes(prof, cfg.width_m, t)
    leg_idx = tuple(range(len(boxes), len(boxes) + len(legs)))
    verts, faces, uv = top_mesh(prof, holes, cfg.width_m)
    tex = speckle_texture(cfg, prof, holes, speckle_radius_m, rng)
    return Workpiece(cfg, prof, holes, T_holes, tuple(boxes + legs), leg_idx, verts, faces, uv, tex)
