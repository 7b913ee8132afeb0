"""The Panda as the plant and the controller see it: same URDF, same visual meshes, same frames.

The visual geometry comes from pinocchio's own URDF parser (``buildGeomFromUrdfString``, VISUAL),
each visual is placed by ``updateGeometryPlacements`` (link frame ∘ visual origin), and the OBJ
meshes the URDF names are sent to meshcat as indexed triangle meshes with per-vertex colours
(material ``Kd`` times the ``map_Kd`` texture at the vertex's texture coordinate).  Sending the
parsed binary arrays rather than the OBJ text keeps the page small and loads without parsing.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from peghole_cli.config import Config


@dataclass(frozen=True)
class MeshArrays:
    """vertices (N, 3) float32, faces (M, 3) uint32, colors (N, 3) float32 in [0, 1]."""

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray


def _read_mtl(path: Path) -> dict[str, tuple[np.ndarray, Path | None]]:
    mats: dict[str, tuple[np.ndarray, Path | None]] = {}
    name = None
    if not path.exists():
        return mats
    for line in path.read_text(errors="replace").splitlines():
        w = line.split()
        if not w:
            continue
        if w[0] == "newmtl":
            name = " ".join(w[1:])
            mats[name] = (np.ones(3), None)
        elif name is not None and w[0] == "Kd":
            mats[name] = (np.array([float(x) for x in w[1:4]]), mats[name][1])
        elif name is not None and w[0] == "map_Kd":
            mats[name] = (mats[name][0], path.parent / w[-1])
    return mats


@lru_cache(maxsize=8)
def _texture(path: Path) -> np.ndarray | None:
    try:
        from PIL import Image

        return np.asarray(Image.open(path).convert("RGB"), dtype=np.float32) / 255.0
    except (OSError, ValueError):
        return None


@lru_cache(maxsize=32)
def load_obj(path: str) -> MeshArrays:
    """Positions, triangles (polygons fanned) and per-vertex colours of an OBJ file."""
    p = Path(path)
    v, vt, tris, corner_vt, corner_mat = [], [], [], [], []
    mats: dict[str, tuple[np.ndarray, Path | None]] = {}
    mat_names: list[str] = [""]
    cur = 0
    for line in p.read_text(errors="replace").splitlines():
        if line.startswith("v "):
            v.append(line.split()[1:4])
        elif line.startswith("vt "):
            vt.append(line.split()[1:3])
        elif line.startswith("f "):
            corners = [c.split("/") for c in line.split()[1:]]
            iv = [int(c[0]) for c in corners]
            it = [int(c[1]) if len(c) > 1 and c[1] else 0 for c in corners]
            for k in range(1, len(iv) - 1):
                tris.append((iv[0], iv[k], iv[k + 1]))
                corner_vt.append((it[0], it[k], it[k + 1]))
                corner_mat.append(cur)
        elif line.startswith("usemtl"):
            name = line[len("usemtl"):].strip()
            if name not in mat_names:
                mat_names.append(name)
            cur = mat_names.index(name)
        elif line.startswith("mtllib"):
            mats.update(_read_mtl(p.parent / line.split(maxsplit=1)[1].strip()))
    verts = np.array(v, dtype=np.float64).reshape(-1, 3)
    faces = np.array(tris, dtype=np.int64).reshape(-1, 3)
    faces = np.where(faces < 0, faces + len(verts), faces - 1)
    colors = np.full((len(verts), 3), 0.85)
    if len(faces):
        uv = np.array(vt, dtype=np.float64).reshape(-1, 2)
        cvt = np.array(corner_vt, dtype=np.int64).reshape(-1, 3) - 1
        cmat = np.repeat(np.array(corner_mat, dtype=np.int64), 3)
        corner_rgb = np.ones((cvt.size, 3))
        for mi, name in enumerate(mat_names):
            sel = cmat == mi
            if not sel.any() or name not in mats:
                continue
            kd, tex_path = mats[name]
            rgb = np.tile(kd, (int(sel.sum()), 1))
            tex = _texture(tex_path) if tex_path is not None else None
            idx = cvt.ravel()[sel]
            if tex is not None and len(uv) and (idx >= 0).all():
                h, w = tex.shape[:2]
                u = np.clip((uv[idx, 0] % 1.0) * (w - 1), 0, w - 1).round().astype(int)
                vv = np.clip((1.0 - uv[idx, 1] % 1.0) * (h - 1), 0, h - 1).round().astype(int)
                rgb = rgb * tex[vv, u]
            corner_rgb[sel] = rgb
        # One colour per position: the last corner written wins (material seams are 1 vertex wide).
        colors[faces.ravel()] = corner_rgb
    return MeshArrays(verts.astype(np.float32), faces.astype(np.uint32),
                      np.clip(colors, 0.0, 1.0).astype(np.float32))


class RobotVisual:
    """Visual geometry of the Panda and its placements for a joint configuration.

    Attributes:
      names: visual names (``panda_link1_0``, ...), one meshcat node each.
      mesh_paths: the OBJ file of each visual.
    """

    def __init__(self, config: Config):
        import pinocchio as pin

        from peghole_cli.control.model import PandaModel

        self._pin = pin
        self.model = PandaModel.from_config(config)
        self.geom = pin.buildGeomFromUrdfString(self.model.model, self.model.urdf,
                                                pin.GeometryType.VISUAL)
        self.gdata = pin.GeometryData(self.geom)
        self.names = [g.name for g in self.geom.geometryObjects]
        self.mesh_paths = [g.meshPath for g in self.geom.geometryObjects]
        self.scales = [np.asarray(g.meshScale, dtype=float) for g in self.geom.geometryObjects]

    def meshes(self) -> list[MeshArrays]:
        out = []
        for path, scale in zip(self.mesh_paths, self.scales):
            m = load_obj(str(path))
            if not np.allclose(scale, 1.0):
                m = MeshArrays((m.vertices * scale).astype(np.float32), m.faces, m.colors)
            out.append(m)
        return out

    def placements(self, q: np.ndarray) -> list[np.ndarray]:
        """T_base_visual (4x4) of every visual at configuration ``q``."""
        pin = self._pin
        q = np.asarray(q, dtype=float)
        pin.framesForwardKinematics(self.model.model, self.model.data, q)
        pin.updateGeometryPlacements(self.model.model, self.model.data, self.geom, self.gdata)
        return [M.homogeneous.copy() for M in self.gdata.oMg]


_CACHE: dict[str, RobotVisual] = {}


def robot_visual(config: Config) -> RobotVisual:
    """A `RobotVisual` for ``config``, built once per process and robot description."""
    key = config.robot.model_dump_json() + config.scene.peg.model_dump_json()
    if key not in _CACHE:
        _CACHE.clear()
        _CACHE[key] = RobotVisual(config)
    return _CACHE[key]
