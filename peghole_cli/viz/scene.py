"""A run directory as a meshcat scene: robot (+ its recorded motion), clouds, mesh, holes, peg-tip
paths and, in simulation, the true workpiece and hole frames beside the estimates.

Scene paths (each a toggle in the viewer's scene tree):
  /meshcat/robot/<visual>, /meshcat/robot/peg     animated by the recording
  /meshcat/clouds/view_XX, /meshcat/clouds/merged, /meshcat/mesh
  /meshcat/holes/estimate/hole_K, /meshcat/holes/truth/hole_K
  /meshcat/paths/approach, /meshcat/paths/insert
  /meshcat/truth/workpiece
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from meshcat import geometry as g
from meshcat.animation import Animation, AnimationFrameVisualizer
from meshcat.path import Path as MeshcatPath

from peghole_cli.config import Config
from peghole_cli.viz import elements as el
from peghole_cli.viz.artefacts import RunArtefacts
from peghole_cli.viz.commands import ROOT, CommandBuffer

ESTIMATE_COLOR = 0xFFD000
TRUTH_COLOR = 0x00E060
APPROACH_COLOR = 0xFF40FF
INSERT_COLOR = 0xFF2020
MESH_COLOR = 0xC8C8C8
ROBOT_PATH = f"{ROOT}/robot"
PEG_NODE = f"{ROBOT_PATH}/peg"
MAX_CLOUD_POINTS = 150_000


@dataclass(frozen=True)
class View:
    """Orbit target and camera position in the base frame [m]."""

    target: np.ndarray
    camera: np.ndarray
    fov_deg: float = 50.0


# ----------------------------------------------------------------------------- robot


def peg_visual_transform(config: Config) -> tuple[g.Cylinder, np.ndarray]:
    """The peg as a cylinder and its pose in Σp (meshcat cylinders lie along their y axis)."""
    peg = config.scene.peg
    length = peg.length_m + peg.grasp_depth_m
    T = np.eye(4)
    T[:3, :3] = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # y -> z
    T[2, 3] = -0.5 * length  # Σp is at the tip face; the peg extends back along -z
    return g.Cylinder(length, 0.5 * peg.diameter_m), T


def draw_robot(buf: CommandBuffer, robot, q: np.ndarray, T_flange_pegtip: np.ndarray,
               config: Config) -> None:
    """Every visual of the Panda at configuration ``q``, plus the peg it holds."""
    for name, mesh, T in zip(robot.names, robot.meshes(), robot.placements(q)):
        mat = g.MeshLambertMaterial(color=0xFFFFFF, vertexColors=True)
        buf.set_object(f"{ROBOT_PATH}/{name}",
                       g.Mesh(g.TriangularMeshGeometry(mesh.vertices, mesh.faces, mesh.colors),
                              mat))
        buf.set_transform(f"{ROBOT_PATH}/{name}", T)
    cyl, T_pegtip_cyl = peg_visual_transform(config)
    buf.set_object(f"{PEG_NODE}/body", cyl, g.MeshPhongMaterial(color=0x9098A0, reflectivity=0.8))
    buf.set_transform(f"{PEG_NODE}/body", T_pegtip_cyl)
    buf.set_transform(PEG_NODE, robot.model.fk(q, T_flange_pegtip))


def robot_animation(robot, t_s: np.ndarray, q: np.ndarray, T_flange_pegtip: np.ndarray,
                    fps: float) -> Animation:
    """Keyframes of every visual and the peg at the recorded (decimated) states."""
    anim = Animation(default_framerate=int(round(fps)))
    last_frame = -1
    for t, qk in zip(t_s, q):
        frame = int(round(t * fps))
        if frame <= last_frame:
            continue
        last_frame = frame
        f = AnimationFrameVisualizer(anim, MeshcatPath((ROOT.strip("/"),)), frame)
        for name, T in zip(robot.names, robot.placements(qk)):
            f[f"robot/{name}"].set_transform(T)
        f["robot/peg"].set_transform(robot.model.fk(qk, T_flange_pegtip))
    return anim


# ----------------------------------------------------------------------------- artefacts


def _subsample(n: int, cap: int) -> np.ndarray:
    return np.arange(n) if n <= cap else np.linspace(0, n - 1, cap).astype(int)


def cloud_colors(c, k: int, color_by: str, zncc_lo: float) -> np.ndarray:
    if color_by == "zncc" and c.zncc is not None:
        return el.colormap(c.zncc, zncc_lo, 1.0)
    return np.tile(el.VIEW_COLORS[k % len(el.VIEW_COLORS)], (len(c.points_base), 1))


def draw_clouds(buf: CommandBuffer, art: RunArtefacts, color_by: str, size_m: float) -> None:
    lo = art.config.reconstruct.min_zncc
    for k, c in enumerate(art.clouds):
        idx = _subsample(len(c.points_base), MAX_CLOUD_POINTS)
        col = cloud_colors(c, k, color_by, lo)[idx]
        buf.set_object(f"{ROOT}/clouds/{c.name}", el.cloud(c.points_base[idx], col, size_m))
    if art.merged is not None:
        m = art.merged
        idx = _subsample(len(m.points_base), MAX_CLOUD_POINTS)
        if m.zncc is not None and (color_by == "zncc" or m.view is None):
            col = el.colormap(m.zncc[idx], lo, 1.0)
        elif m.view is not None:  # the view each point came from, in the views' colours
            col = el.VIEW_COLORS[m.view[idx].astype(int) % len(el.VIEW_COLORS)]
        else:
            col = np.tile(np.array([1.0, 1.0, 0.7], dtype=np.float32), (len(idx), 1))
        buf.set_object(f"{ROOT}/clouds/merged", el.cloud(m.points_base[idx], col, size_m))
        if art.clouds:  # the views already show these points; the merged cloud is a toggle
            buf.set_property(f"{ROOT}/clouds/merged", "visible", False)
    if art.mesh is not None:
        v, f = art.mesh
        mat = g.MeshLambertMaterial(color=MESH_COLOR, opacity=0.4, side=2, depthWrite=False)
        buf.set_object(f"{ROOT}/mesh", el.trimesh(v, f, mat))
        if art.clouds or art.merged is not None:  # over the clouds it washes their colours out
            buf.set_property(f"{ROOT}/mesh", "visible", False)


def draw_hole(buf: CommandBuffer, path: str, T: np.ndarray, color: int, text: str,
              tint: float, label_height_m: float) -> None:
    """Axis triad, the hole axis as a line (3 cm below to 8 cm above), rim and a label."""
    buf.set_transform(path, T)
    buf.set_object(f"{path}/triad", el.triad(0.03, tint))
    buf.set_object(f"{path}/axis", el.segments(np.array([[0, 0, -0.03]]),
                                               np.array([[0, 0, 0.08]]), color))
    buf.set_object(f"{path}/rim", el.polyline(_circle(0.0062), color))
    buf.set_object(f"{path}/label", el.Label(text, 0.05))
    Tl = np.eye(4)
    Tl[2, 3] = label_height_m
    buf.set_transform(f"{path}/label", Tl)


def _circle(r: float, n: int = 48) -> np.ndarray:
    a = np.linspace(0.0, 2 * np.pi, n + 1)
    return np.column_stack([r * np.cos(a), r * np.sin(a), np.zeros_like(a)])


def draw_holes(buf: CommandBuffer, art: RunArtefacts) -> None:
    for h in art.holes:
        star = " *" if art.target_hole is not None and h.index == art.target_hole else ""
        name = f"#{h.id}" if h.id is not None else str(h.index)  # the model number, as overlays
        draw_hole(buf, f"{ROOT}/holes/estimate/hole_{h.index}", h.T_base_hole, ESTIMATE_COLOR,
                  f"hole {name}{star}", 0.0, 0.07)
    if art.truth is not None:
        for k, ht in enumerate(art.truth.holes):
            if ht.T_base_hole is not None:
                draw_hole(buf, f"{ROOT}/holes/truth/hole_{k}", ht.T_base_hole, TRUTH_COLOR,
                          f"true {k}", 0.6, 0.035)


def draw_paths(buf: CommandBuffer, art: RunArtefacts) -> None:
    for stage, color in (("approach", APPROACH_COLOR), ("insert", INSERT_COLOR)):
        p = art.tip_paths.get(stage)
        if p is not None:
            buf.set_object(f"{ROOT}/paths/{stage}", el.polyline(p, color))


def draw_true_workpiece(buf: CommandBuffer, config: Config, T_base_workpiece: np.ndarray) -> None:
    """The seeded sheet posed by the ground truth: a faint top surface (faint, so that clouds
    lying on it keep their colours) with its outline and end flanges drawn solid."""
    from peghole_cli.scene.workpiece import hole_positions, leg_boxes, make_profile, top_mesh

    wc = config.scene.workpiece
    prof = make_profile(wc)
    verts, faces, _ = top_mesh(prof, hole_positions(wc, prof), wc.width_m)
    path = f"{ROOT}/truth/workpiece"
    buf.set_transform(path, T_base_workpiece)
    buf.set_object(f"{path}/top", el.trimesh(verts, faces, g.MeshLambertMaterial(
        color=TRUTH_COLOR, opacity=0.12, side=2, depthWrite=False)))
    n = len(verts) // 2  # top_mesh: the strip's y = -W/2 edge, then its y = +W/2 edge
    outline = np.concatenate([verts[:n], verts[n:][::-1], verts[:1]])
    buf.set_object(f"{path}/outline", el.polyline(outline, TRUTH_COLOR))
    mat = g.MeshLambertMaterial(color=TRUTH_COLOR, opacity=0.35, side=2)
    for i, box in enumerate(leg_boxes(prof, wc.width_m, wc.thickness_m)):
        buf.set_object(f"{path}/flange_{i}", g.Box(2 * box.half_size_m), mat)
        buf.set_transform(f"{path}/flange_{i}", box.T_workpiece_box)


# ----------------------------------------------------------------------------- camera


def default_view(art: RunArtefacts | None, config: Config) -> View:
    """Look at the workpiece (true, else estimated holes, else clouds, else nominal placement)
    from the front right, far enough back to keep the robot in the picture."""
    target = None
    if art is not None:
        if art.truth is not None and art.truth.T_base_workpiece is not None:
            target = art.truth.T_base_workpiece[:3, 3] + [0.0, 0.0, 0.05]
        elif art.holes:
            target = np.mean([h.T_base_hole[:3, 3] for h in art.holes], axis=0)
        elif art.clouds:
            target = np.median(np.concatenate([c.points_base for c in art.clouds]), axis=0)
    if target is None:
        x, y, _ = config.scene.placement.nominal_xyz_m
        target = np.array([x, y, config.scene.table_height_m + 0.05])
    target = np.asarray(target, dtype=float)
    # Close to the workpiece, from the front right and above; the arm stays in the picture.
    centre = np.array([0.9 * target[0], 0.9 * target[1], target[2] + 0.05])
    return View(centre, centre + np.array([0.5, -0.72, 0.52]))


def draw_table(buf: CommandBuffer, config: Config) -> None:
    """A 1.4 m x 1.2 m table top under the robot and the workpiece (replaces the default grid)."""
    buf.set_property("/Grid", "visible", False)
    T = np.eye(4)
    T[:3, 3] = [0.35, 0.0, config.scene.table_height_m - 0.0015]
    buf.set_object(f"{ROOT}/table", g.Box([1.4, 1.2, 0.002]), g.MeshLambertMaterial(color=0x59606A))
    buf.set_transform(f"{ROOT}/table", T)


def set_view(buf: CommandBuffer, view: View) -> None:
    # The viewer's camera node is y-up (meshcat rotates it): base (x, y, z) -> (x, z, -y).
    c = view.camera
    buf.set_transform("/Cameras/default", np.eye(4))
    buf.set_property("/Cameras/default/rotated/<object>", "position", [c[0], c[2], -c[1]])
    buf.set_property("/Cameras/default/rotated/<object>", "fov", view.fov_deg)


def orbit_target_js(view: View) -> str:
    """JS that points the viewer's orbit controls at the target (meshcat 0.3 has no command)."""
    t = view.target
    return (f"viewer.controls.target.set({t[0]:.6f}, {t[2]:.6f}, {-t[1]:.6f}); "
            "viewer.controls.update(); viewer.set_dirty();")


# ----------------------------------------------------------------------------- all together


def build_scene(art: RunArtefacts, *, fps: float = 30.0, color_by: str = "view",
                play: bool = False, point_size_m: float = 0.0025,
                robot=None) -> tuple[CommandBuffer, View, list[str]]:
    """The commands that show ``art``; returns (buffer, view, what was drawn)."""
    from peghole_cli.scene.tool import nominal_T_flange_pegtip

    buf = CommandBuffer()
    shown: list[str] = []
    view = default_view(art, art.config)
    set_view(buf, view)
    draw_table(buf, art.config)
    T_fp = (art.truth.T_flange_pegtip if art.truth is not None and art.truth.T_flange_pegtip
            is not None else nominal_T_flange_pegtip(art.config.scene.peg))
    if robot is None:
        from peghole_cli.viz.robot import robot_visual

        robot = robot_visual(art.config)
    q_show = art.q[-1] if len(art.q) else np.asarray(art.config.robot.q_home_rad, dtype=float)
    draw_robot(buf, robot, q_show, T_fp, art.config)
    shown.append("robot" + (" (final recorded pose)" if len(art.q) else " (home pose, no states)"))
    if len(art.q) >= 2:
        buf.set_animation(robot_animation(robot, art.t_s, art.q, T_fp, fps), play=play)
        shown.append(f"motion: {len(art.q)} states over {art.t_s[-1]:.1f} s at <= {fps:g} fps "
                     f"(from {art.motion_source})")
    shown += draw_artefacts(buf, art, color_by=color_by, point_size_m=point_size_m)
    return buf, view, shown


def draw_artefacts(buf: CommandBuffer, art: RunArtefacts, *, color_by: str = "view",
                   point_size_m: float = 0.0025) -> list[str]:
    """Clouds, mesh, holes, peg-tip paths and the truth; returns what was drawn.

    Redundant layers start hidden (toggle them in the viewer's scene tree): the merged cloud and
    the mesh when view clouds are shown."""
    shown: list[str] = []
    if art.clouds or art.merged is not None or art.mesh is not None:
        draw_clouds(buf, art, color_by, point_size_m)
        shown += [f"cloud {c.name}: {len(c.points_base)} points" for c in art.clouds]
        if art.merged is not None:
            shown.append(f"merged cloud: {len(art.merged.points_base)} points"
                         + (" (hidden; toggle in the scene tree)" if art.clouds else ""))
        if art.mesh is not None:
            shown.append(f"mesh: {len(art.mesh[1])} triangles" + (
                " (hidden; toggle in the scene tree)" if art.clouds or art.merged else ""))
    if art.holes or art.truth is not None:
        draw_holes(buf, art)
        if art.holes:
            shown.append(f"estimated holes: {len(art.holes)}")
    draw_paths(buf, art)
    shown += [f"{s} path: {len(p)} points" for s, p in art.tip_paths.items()]
    if art.truth is not None and art.truth.T_base_workpiece is not None:
        draw_true_workpiece(buf, art.config, art.truth.T_base_workpiece)
        shown.append(f"true workpiece and {len(art.truth.holes)} true hole frames")
    return shown
