"""Build the pybullet world: the shared Panda URDF plus the tool, the table, the workpiece and the
calibration target of the backend-neutral `Scene`.

The robot description string is the one the controller's pinocchio model reads; the pybullet
adaptations are made to the copy written into the temp dir: links without an ``<inertial>`` get an
explicit zero one (pybullet would give them 1 kg), the tool the scene puts on the flange (peg,
camera housing and support) is appended as fixed links without mass (the configured load already
stands for them), and the collision meshes are replaced by their convex hulls shrunk by
`MESH_MARGIN_M` (see `shrunk_hull`).  The arm never collides with itself (pybullet's default for
one multibody).

What else only pybullet needs, so that its geometry and contacts are MuJoCo's:

- pybullet keeps at most 16 children per compound collision shape (``MAX_COMPOUND_COLLISION_SHAPES``
  of its command buffer) and silently drops the rest, so the workpiece's collision boxes are split
  over several static bodies of at most 16 each (with one compound of all of them only the first
  16 chord boxes existed: no hole rings, a peg inside a hole 4.8 mm from "the workpiece").
- the ``<contact>`` blocks of pybullet_data's finger links (soft contact, 30 kN/m, friction 1.0)
  are removed: MuJoCo ignores them and the fingers land on steel.
- Bullet combines the friction of a pair as the PRODUCT of the two coefficients (MuJoCo takes the
  maximum), so each side gets the square root of the steel pair's coefficient.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pybullet as p
from scipy.spatial import ConvexHull, HalfspaceIntersection
from scipy.spatial.transform import Rotation

from peghole_cli.geometry import pose
from peghole_cli.scene.appearance import Appearance, resolve_appearance, sheet_texture
from peghole_cli.scene.peg import peg_vertices_pegtip
from peghole_cli.scene.robot_description import ARM_JOINTS, FLANGE_LINK
from peghole_cli.scene.target import PLATE_THICKNESS_M
from peghole_cli.scene.world import Scene

from .config import PybulletBackendConfig

PEG_LINK = "peg"
FINGER_LINKS = ("panda_leftfinger", "panda_rightfinger")
STEEL_PAIR_FRICTION = (0.3, 0.005)
"""Sliding and torsional [m] friction of a steel pair, as in the MuJoCo world (condim 4)."""
STEEL_FRICTION, STEEL_SPINNING_FRICTION = (float(np.sqrt(f)) for f in STEEL_PAIR_FRICTION)
"""Per-body coefficients: Bullet multiplies those of the two bodies in contact."""
MESH_MARGIN_M = 0.001
"""The collision margin pybullet puts around every convex hull of a URDF mesh
(``gUrdfDefaultCollisionMargin``, not changeable: ``changeDynamics(collisionMargin=)`` sets the
link's compound, not its children); the hulls are shrunk by it (`shrunk_hull`)."""
CONTACT_BREAKING_M = 0.0005
"""Distance under which Bullet keeps (speculative) contact points.  Its default, 20 mm, gave the
peg in a hole some 50 contacts with the ring and the sheet, all solved every step (13 ms per
period); 0.5 mm keeps ~12 and is still 50 steps of travel at the insertion's 10 mm/s."""
MAX_COMPOUND_CHILDREN = 16
"""pybullet's ``MAX_COMPOUND_COLLISION_SHAPES``: children beyond it are dropped without a word."""
TARGET_AWAY_M = np.array([0.0, 0.0, -2.0])
# Where the workpiece waits (an offset from its placement) while the cell is calibrated.
WORKPIECE_AWAY_M = np.array([1.0, 1.0, -2.0])
CHECKER_UPSAMPLE = 4


@dataclass(frozen=True)
class World:
    """Body and link ids of what the backend touches after building."""

    robot: int
    arm_joints: tuple[int, ...]
    flange_link: int
    peg_link: int
    finger_links: tuple[int, ...]
    workpiece: tuple[int, ...]
    """The workpiece's collision bodies (its visual surface is a body of its own)."""
    target: int
    workpiece_all: tuple[int, ...] = ()
    """Every body of the workpiece, seen or colliding (all placed at T_base_workpiece)."""


_APPEARANCE: dict[int, Appearance] = {}
"""The appearance (`scene.appearance`) each client's world was built with, for its camera: the
backend builds the camera from the camera section alone, so the world leaves it here, keyed by
the client (a later world on a reused client id replaces it)."""


def world_appearance(c: int) -> Appearance:
    """The appearance of client ``c``'s world (the default one if it has none)."""
    return _APPEARANCE.get(c, Appearance())


def xyzw(R: np.ndarray) -> list[float]:
    """Rotation matrix → pybullet quaternion (x, y, z, w)."""
    return list(Rotation.from_matrix(R).as_quat())


def _rpy(R: np.ndarray) -> str:
    return " ".join(f"{a:.12g}" for a in Rotation.from_matrix(R).as_euler("xyz"))


def _xyz(v) -> str:
    return " ".join(f"{a:.12g}" for a in v)


def write_obj(path: Path, verts: np.ndarray, faces: np.ndarray) -> None:
    lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in verts]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")


def _zero_inertial(link: ET.Element) -> None:
    el = ET.SubElement(link, "inertial")
    ET.SubElement(el, "origin", xyz="0 0 0", rpy="0 0 0")
    ET.SubElement(el, "mass", value="0")
    ET.SubElement(el, "inertia", ixx="0", ixy="0", ixz="0", iyy="0", iyz="0", izz="0")


def obj_vertices(path: Path) -> np.ndarray:
    """(n, 3) vertices of a Wavefront OBJ file (all its objects)."""
    rows = [ln.split()[1:4] for ln in path.read_text().splitlines() if ln.startswith("v ")]
    return np.array(rows, dtype=float)


def shrunk_hull(verts: np.ndarray, margin_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and triangles of the convex hull of ``verts`` with every face moved inward by
    ``margin_m``.

    Bullet collides a hull inflated by its margin (a Minkowski sum with a ball), so this hull plus
    the margin has the faces of the original hull exactly, edges and corners rounded by the margin
    inside it: the geometry MuJoCo collides with (the hull of the same mesh, no margin) to within
    ``margin_m (1 / cos(a) - 1)`` for a contact normal ``a`` away from a face normal.
    """
    hull = ConvexHull(verts)
    eq = hull.equations.copy()  # n . x + d <= 0 inside
    eq[:, 3] += margin_m
    inside = verts[hull.vertices].mean(axis=0)
    if np.max(eq[:, :3] @ inside + eq[:, 3]) >= 0.0:
        raise ValueError(f"a collision hull is thinner than twice the {margin_m * 1e3:g} mm margin")
    v = HalfspaceIntersection(eq, inside).intersections
    v = np.unique(np.round(v, 12), axis=0)
    out = ConvexHull(v)
    return v, out.simplices


def _margin_compensated_meshes(root: ET.Element, tmp: Path) -> None:
    """Point every ``<collision>`` mesh of the URDF at its hull shrunk by `MESH_MARGIN_M`."""
    for link in root.findall("link"):
        for i, mesh in enumerate(link.iterfind("collision/geometry/mesh")):
            scale = np.array([float(a) for a in mesh.get("scale", "1 1 1").split()])
            verts = obj_vertices(Path(mesh.attrib["filename"])) * scale
            path = tmp / f"collision_{link.get('name')}_{i}.obj"
            write_obj(path, *shrunk_hull(verts, MESH_MARGIN_M))
            mesh.set("filename", str(path))
            mesh.set("scale", "1 1 1")


def _tool_link(root: ET.Element, name: str, shapes, rgba) -> None:
    """A massless link fixed to the flange; ``shapes`` are (T_flange_shape, visual geometry,
    collision geometry)."""
    link = ET.SubElement(root, "link", name=name)
    _zero_inertial(link)
    for T, *geoms in shapes:
        for tag, geom in zip(("visual", "collision"), geoms):
            el = ET.SubElement(link, tag)
            ET.SubElement(el, "origin", xyz=_xyz(T[:3, 3]), rpy=_rpy(T[:3, :3]))
            el.append(geom)
            if tag == "visual":
                mat = ET.SubElement(el, "material", name=f"{name}_mat")
                ET.SubElement(mat, "color", rgba=_xyz(rgba))
    joint = ET.SubElement(root, "joint", name=f"{name}_joint", type="fixed")
    ET.SubElement(joint, "parent", link=FLANGE_LINK)
    ET.SubElement(joint, "child", link=name)
    ET.SubElement(joint, "origin", xyz="0 0 0", rpy="0 0 0")


def _box(half) -> ET.Element:
    return ET.Element("box", size=_xyz(2.0 * np.asarray(half)))


def _mesh(path: Path) -> ET.Element:
    geom = ET.Element("geometry")
    ET.SubElement(geom, "mesh", filename=str(path), scale="1 1 1")
    return geom


def _geometry(child: ET.Element) -> ET.Element:
    geom = ET.Element("geometry")
    geom.append(child)
    return geom


def pybullet_urdf(urdf: str, scene: Scene, tmp: Path) -> Path:
    """The shared URDF with zero inertials on massless links, margin-compensated collision hulls,
    no soft contacts and the tool appended; its path."""
    root = ET.fromstring(urdf)
    for mj in root.findall("mujoco"):
        root.remove(mj)
    for link in root.findall("link"):
        if link.find("inertial") is None:
            _zero_inertial(link)
        for contact in link.findall("contact"):
            link.remove(contact)
    _margin_compensated_meshes(root, tmp)
    peg = scene.config.scene.peg
    v_tip = peg_vertices_pegtip(peg)
    v_fl = (scene.T_flange_pegtip[:3, :3] @ v_tip.T).T + scene.T_flange_pegtip[:3, 3]
    write_obj(tmp / "peg.obj", v_fl, ConvexHull(v_fl).simplices)
    write_obj(tmp / "peg_collision.obj", *shrunk_hull(v_fl, MESH_MARGIN_M))
    _tool_link(root, PEG_LINK,
               [(np.eye(4), _mesh(tmp / "peg.obj"), _mesh(tmp / "peg_collision.obj"))],
               (0.55, 0.56, 0.58, 1.0))
    # Camera housing 90 x 25 x 25 mm and its support plate, as in the MuJoCo scene.
    cam = scene.config.camera
    T_fl = scene.T_flange_camera
    T_case = T_fl @ pose(np.eye(3), np.array([cam.baseline_m / 2, 0.0, -0.0125]))
    pos = T_fl[:3, 3]
    R_sup = Rotation.from_euler("z", np.arctan2(pos[1], pos[0]) + np.pi / 2).as_matrix()
    T_sup = pose(R_sup, np.array([pos[0] * 0.9, pos[1] * 0.9, pos[2] / 2]))
    # Boxes keep their margin inside (btBoxShape): no compensation.
    case = _box((0.045, 0.0125, 0.0125))
    support = _box((0.012, 0.003, pos[2] / 2))
    _tool_link(root, "camera_case", [(T_case, _geometry(case), _geometry(case))],
               (0.1, 0.1, 0.1, 1.0))
    _tool_link(root, "camera_support", [(T_sup, _geometry(support), _geometry(support))],
               (0.15, 0.3, 0.7, 1.0))
    path = tmp / "panda_peghole.urdf"
    path.write_text(ET.tostring(root, encoding="unicode"))
    return path


def _texture(tmp: Path, name: str, grey: np.ndarray, upsample: int = 1) -> Path:
    """The texture as an RGB PNG, ``upsample`` times finer by bilinear interpolation (texel
    centres kept: u = 0 stays the left edge of column 0)."""
    if upsample > 1:
        grey = cv2.resize(grey, None, fx=upsample, fy=upsample, interpolation=cv2.INTER_LINEAR)
    path = tmp / f"{name}.png"
    cv2.imwrite(str(path), cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR))
    return path


def write_textured_obj(path: Path, verts, faces, uv, normals, texture: Path) -> None:
    """An OBJ with per-vertex texture coordinates and normals (index k for v, vt and vn) and a
    material whose diffuse map is ``texture``."""
    mtl = path.with_suffix(".mtl")
    mtl.write_text(f"newmtl skin\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nmap_Kd {texture.name}\n")
    lines = [f"mtllib {mtl.name}", "usemtl skin"]
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in verts]
    lines += [f"vt {a:.9g} {b:.9g}" for a, b in uv]
    lines += [f"vn {x:.9g} {y:.9g} {z:.9g}" for x, y, z in normals]
    lines += ["f " + " ".join(f"{k + 1}/{k + 1}/{k + 1}" for k in tri) for tri in faces]
    path.write_text("\n".join(lines) + "\n")


def _textured_body(c: int, tmp: Path, name: str, verts, faces, uv, normals, texture: Path,
                   T: np.ndarray, collision: int = -1) -> int:
    """A static body with a textured mesh; ``uv`` as the scene gives them (row 0 of
    the texture image at v = 0), flipped in v for pybullet, which puts the last image row at
    v = 0.  The mesh and its texture go through an OBJ file and its material: the EGL renderer
    draws no mesh given as vertices, nor a texture set by ``changeVisualShape``."""
    uv_gl = np.asarray(uv, dtype=float) * (1.0, -1.0) + (0.0, 1.0)
    path = tmp / f"{name}.obj"
    write_textured_obj(path, np.asarray(verts), np.asarray(faces), uv_gl, np.asarray(normals),
                       texture)
    vis = p.createVisualShape(p.GEOM_MESH, fileName=str(path), physicsClientId=c)
    body = p.createMultiBody(0.0, collision, vis, T[:3, 3].tolist(), xyzw(T[:3, :3]),
                             physicsClientId=c)
    p.changeVisualShape(body, -1, rgbaColor=(1, 1, 1, 1), physicsClientId=c)
    return body


def _vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    n = np.zeros_like(verts, dtype=float)
    fn = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _steel(c: int, body: int, link: int = -1) -> None:
    p.changeDynamics(body, link, lateralFriction=STEEL_FRICTION,
                     spinningFriction=STEEL_SPINNING_FRICTION, rollingFriction=0.0,
                     physicsClientId=c)


def _box_bodies(c: int, boxes, T: np.ndarray) -> tuple[int, ...]:
    """Static collision-only bodies at ``T`` holding ``boxes``, `MAX_COMPOUND_CHILDREN` each."""
    bodies = []
    for k in range(0, len(boxes), MAX_COMPOUND_CHILDREN):
        part = boxes[k:k + MAX_COMPOUND_CHILDREN]
        coll = p.createCollisionShapeArray(
            [p.GEOM_BOX] * len(part), halfExtents=[b.half_size_m.tolist() for b in part],
            collisionFramePositions=[b.T_workpiece_box[:3, 3].tolist() for b in part],
            collisionFrameOrientations=[xyzw(b.T_workpiece_box[:3, :3]) for b in part],
            physicsClientId=c)
        body = p.createMultiBody(0.0, coll, -1, T[:3, 3].tolist(), xyzw(T[:3, :3]),
                                 physicsClientId=c)
        # The OpenGL renderer draws a body without a visual shape from its collision shape.
        p.changeVisualShape(body, -1, rgbaColor=(1.0, 1.0, 1.0, 0.0), physicsClientId=c)
        _steel(c, body)
        bodies.append(body)
    return tuple(bodies)


def add_workpiece(c: int, scene: Scene, tmp: Path, app: Appearance | None = None
                  ) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """The speckled top surface and the end flanges (seen), and the collision boxes (chords,
    hole rings, flanges) in static bodies of at most 16 boxes each; returns those collision
    bodies, and every body of the workpiece.  ``app`` paints the holes' interiors and rims
    (`scene.appearance.sheet_texture`, the same texture as the MuJoCo world's)."""
    wp = scene.workpiece
    boxes = wp.boxes
    T = scene.T_base_workpiece
    tex = _texture(tmp, "speckle", sheet_texture(wp, app or Appearance()))
    verts = np.asarray(wp.vertices_m, dtype=float)
    faces = np.asarray(wp.faces, dtype=int)
    top = _textured_body(c, tmp, "sheet_top", verts, faces, wp.texcoords,
                         _vertex_normals(verts, faces), tex, T)
    # The end flanges are seen (plain white); the other boxes are collision only.
    legs = [boxes[i] for i in wp.leg_boxes]
    vis = p.createVisualShapeArray(
        [p.GEOM_BOX] * len(legs), halfExtents=[b.half_size_m.tolist() for b in legs],
        visualFramePositions=[b.T_workpiece_box[:3, 3].tolist() for b in legs],
        visualFrameOrientations=[xyzw(b.T_workpiece_box[:3, :3]) for b in legs],
        rgbaColors=[(0.85, 0.85, 0.85, 1.0)] * len(legs), physicsClientId=c)
    flanges = p.createMultiBody(0.0, -1, vis, T[:3, 3].tolist(), xyzw(T[:3, :3]),
                                physicsClientId=c)
    bodies = _box_bodies(c, boxes, T)
    n = sum(len(p.getCollisionShapeData(b, -1, physicsClientId=c)) for b in bodies)
    if n != len(boxes):
        raise RuntimeError(f"pybullet kept {n} of the workpiece's {len(boxes)} collision boxes")
    return bodies, (top, flanges, *bodies)


def add_table(c: int, scene: Scene) -> int:
    z = scene.config.scene.table_height_m
    coll = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=c)
    vis = p.createVisualShape(p.GEOM_BOX, halfExtents=(2.0, 2.0, 0.005),
                              visualFramePosition=(0, 0, -0.005), rgbaColor=(0.22, 0.22, 0.22, 1),
                              physicsClientId=c)
    body = p.createMultiBody(0.0, coll, vis, (0.0, 0.0, z), physicsClientId=c)
    _steel(c, body)
    return body


def add_target(c: int, scene: Scene, tmp: Path) -> int:
    """The checkerboard plate, parked below the table until it is placed."""
    tg = scene.target
    (x0, x1), (y0, y1) = tg.x_range_m, tg.y_range_m
    verts = np.array([(x0, y0, 0.0), (x1, y0, 0.0), (x1, y1, 0.0), (x0, y1, 0.0)])
    uv = [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)]
    faces = np.array([(0, 1, 2), (0, 2, 3)])
    t = PLATE_THICKNESS_M
    ctr = tg.centre_target_m
    coll = p.createCollisionShape(p.GEOM_BOX, halfExtents=((x1 - x0) / 2, (y1 - y0) / 2, t / 2),
                                  collisionFramePosition=(ctr[0], ctr[1], -t / 2 - 1e-5),
                                  physicsClientId=c)
    tex = _texture(tmp, "checker", tg.texture, CHECKER_UPSAMPLE)
    normals = np.tile((0.0, 0.0, 1.0), (4, 1))
    body = _textured_body(c, tmp, "target_face", verts, faces, uv, normals, tex,
                          pose(np.eye(3), TARGET_AWAY_M), coll)
    _steel(c, body)
    return body


def _link_indices(c: int, robot: int) -> dict[str, int]:
    """Child link name → link (= joint) index."""
    out = {}
    for j in range(p.getNumJoints(robot, physicsClientId=c)):
        info = p.getJointInfo(robot, j, physicsClientId=c)
        out[info[12].decode()] = j
        out["joint:" + info[1].decode()] = j
    return out


def load_robot(c: int, urdf_path: Path) -> tuple[int, tuple[int, ...], int, int, tuple[int, ...]]:
    """Fixed-base arm with the URDF inertias, no damping, default motors off."""
    robot = p.loadURDF(str(urdf_path), useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE,
                       physicsClientId=c)
    idx = _link_indices(c, robot)
    arm = tuple(idx["joint:" + name] for name in ARM_JOINTS)
    for j in range(-1, p.getNumJoints(robot, physicsClientId=c)):
        p.changeDynamics(robot, j, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0,
                         physicsClientId=c)
        _steel(c, robot, j)
    # pybullet's default velocity motors would hold the joints: switch them off for torque control.
    p.setJointMotorControlArray(robot, arm, p.VELOCITY_CONTROL, forces=[0.0] * len(arm),
                                physicsClientId=c)
    return robot, arm, idx[FLANGE_LINK], idx[PEG_LINK], tuple(idx[n] for n in FINGER_LINKS)


def build_world(c: int, scene: Scene, urdf: str, tmp: Path) -> World:
    cfg = scene.config
    p.setGravity(0.0, 0.0, -9.81, physicsClientId=c)
    p.setTimeStep(PybulletBackendConfig.of(cfg).timestep_s, physicsClientId=c)
    p.setPhysicsEngineParameter(numSubSteps=0, deterministicOverlappingPairs=1,
                                contactBreakingThreshold=CONTACT_BREAKING_M, physicsClientId=c)
    robot, arm, flange, peg, fingers = load_robot(c, pybullet_urdf(urdf, scene, tmp))
    add_table(c, scene)
    app = resolve_appearance(cfg)
    _APPEARANCE[c] = app
    wp, wp_all = add_workpiece(c, scene, tmp, app)
    target = add_target(c, scene, tmp)
    return World(robot, arm, flange, peg, fingers, wp, target, wp_all)
