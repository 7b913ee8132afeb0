"""The 3D scene of a run as Foxglove messages (protobuf, built with Foxglove's SDK).

Written into the recording by the session when a stage ends, from that stage's artefacts (the
run directory is the single source, as for the meshcat view), stamped with the robot time:

- detect: ``/camera/{left,right}/detections`` (``foxglove.ImageAnnotations``: box, centroid and
  score of each hole, stamped with the capture time of its image);
- reconstruct: ``/reconstruct/view_NN/cloud`` and ``/reconstruct/merged/cloud``
  (``foxglove.PointCloud``, float32 x y z + zncc, base frame) and ``/reconstruct/mesh``
  (``foxglove.SceneUpdate``, the Delaunay mesh);
- localize: ``/localize/holes`` (``foxglove.SceneUpdate``: each hole's axes as arrows, its rim
  as a ring, its index as text; the target in another colour) and the frames base -> hole_N
  on ``/tf``;
- in simulation, once: ``/truth/scene`` (the true workpiece and hole frames) and base ->
  true/workpiece, true/hole_N on ``/tf``;
- once, at the first motion: ``/robot/model`` (the Panda's visual meshes, coarsened by vertex
  clustering, each entity locked to its visual's frame that ``/tf`` moves).  The coarse meshes
  and each visual's mount on its joint are shipped (`ROBOT_ASSET`, made by `make_robot_asset`
  from the URDF's meshes, checked current by a test), so a run loads no mesh file for them.

Sizes are kept small for the committed recordings: clouds are thinned to `CLOUD_VOXEL_M`
voxels, float32 on a 61 um grid, meshes are coarsened to `ROBOT_CELL_M` / `MESH_CELL_M` cells
and their vertices rounded to a 2^-14 m grid (`MESH_GRID`).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np

from peghole_cli.recording import foxglove as fx

CLOUD_VOXEL_M = 0.002
"""One point per voxel of this size in the view clouds and the merged cloud (the DIC grid
pitch is about 2 mm at the scan distance, so the merged cloud loses the view overlap only)."""
MESH_CELL_M = 0.003
ROBOT_CELL_M = 0.010
ROBOT_GRID = 2.0 ** 12
"""The robot's display mesh: 10 mm clusters, vertices on a 0.24 mm grid."""
MESH_GRID = 2.0 ** 14
"""Mesh vertices are rounded to a 2^-14 m grid (61 um): few mantissa bits, which zstd packs."""

WHITE = (0.9, 0.9, 0.9, 1.0)
HOLE_COLOR = (0.1, 0.6, 1.0, 1.0)
TARGET_COLOR = (1.0, 0.55, 0.0, 1.0)
TRUTH_COLOR = (0.2, 0.85, 0.3, 0.35)
MESH_COLOR = (0.75, 0.75, 0.8, 0.8)


def _color(rgba):
    import foxglove.messages as fm

    r, g, b, a = rgba
    return fm.Color(r=r, g=g, b=b, a=a)


def _point(p, grid: float = fx.GRID):
    import foxglove.messages as fm

    return fm.Point3(x=fx._grid(p[0], grid), y=fx._grid(p[1], grid), z=fx._grid(p[2], grid))


def voxel_thin(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """Indices of the first point in each occupied voxel, in input order (deterministic)."""
    if not len(points):
        return np.zeros(0, dtype=np.int64)
    keys = np.floor(points / voxel_m).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return np.sort(first)


def cluster_mesh(V: np.ndarray, F: np.ndarray, cell_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertex-clustering simplification: vertices in one cell merge to their mean, triangles that
    collapse are dropped (Rossignac-Borrel); enough for a display mesh."""
    keys = np.floor(np.asarray(V, dtype=float) / cell_m).astype(np.int64)
    uniq, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.ravel()
    Vc = np.zeros((len(uniq), 3))
    np.add.at(Vc, inv, V)
    Vc /= np.bincount(inv, minlength=len(uniq))[:, None]
    Fc = inv[np.asarray(F, dtype=np.int64)]
    keep = (Fc[:, 0] != Fc[:, 1]) & (Fc[:, 1] != Fc[:, 2]) & (Fc[:, 0] != Fc[:, 2])
    Fc = Fc[keep]
    _, first = np.unique(np.sort(Fc, axis=1), axis=0, return_index=True)
    return Vc, Fc[np.sort(first)]


def triangles(V: np.ndarray, F: np.ndarray, rgba, T: np.ndarray | None = None,
              grid: float = MESH_GRID):
    import foxglove.messages as fm

    Vg = (np.round(np.asarray(V, dtype=float) * grid) / grid).tolist()
    return fm.TriangleListPrimitive(pose=fx.pose(np.eye(4) if T is None else T),
                                    points=[fm.Point3(x=x, y=y, z=z) for x, y, z in Vg],
                                    color=_color(rgba),
                                    indices=[int(i) for i in np.asarray(F).ravel()])


def point_cloud(points_base: np.ndarray, zncc: np.ndarray | None, time_ns: int) -> bytes:
    """foxglove.PointCloud of float32 x, y, z (and zncc) in the base frame; coordinates on the
    `MESH_GRID` (61 um, far below the DIC's 2 mm spacing), zncc on a 2^-10 grid."""
    import foxglove.messages as fm

    F32 = fm.PackedElementFieldNumericType.Float32
    cols = [np.round(np.asarray(points_base, dtype=float) * MESH_GRID) / MESH_GRID]
    fields = [fm.PackedElementField(name=n, offset=4 * i, type=F32) for i, n in enumerate("xyz")]
    if zncc is not None:
        cols.append(np.round(np.asarray(zncc, dtype=float).reshape(-1, 1) * 1024.0) / 1024.0)
        fields.append(fm.PackedElementField(name="zncc", offset=12, type=F32))
    data = np.ascontiguousarray(np.hstack(cols), dtype="<f4")
    return fm.PointCloud(timestamp=fx.timestamp(time_ns), frame_id="base", pose=fx.pose(np.eye(4)),
                         point_stride=4 * data.shape[1], fields=fields,
                         data=data.tobytes()).encode()


def axes_arrows(T: np.ndarray, length_m: float = 0.02):
    """Arrows along x (red), y (green), z (blue) of frame T (foxglove arrows point along +x)."""
    import foxglove.messages as fm

    out = []
    for i, rgba in enumerate(((1, 0, 0, 1), (0, 0.8, 0, 1), (0, 0.3, 1, 1))):
        R = np.asarray(T, dtype=float)[:3, :3]
        x = R[:, i]
        # an orthonormal frame whose x is axis i of T
        other = R[:, (i + 1) % 3]
        z = np.cross(x, other)
        Ta = np.eye(4)
        Ta[:3, :3] = np.column_stack([x, other, z])
        Ta[:3, 3] = np.asarray(T)[:3, 3]
        out.append(fm.ArrowPrimitive(pose=fx.pose(Ta), shaft_length=0.8 * length_m,
                                     shaft_diameter=0.06 * length_m, head_length=0.2 * length_m,
                                     head_diameter=0.15 * length_m, color=_color(rgba)))
    return out


def ring(T: np.ndarray, radius_m: float, rgba, n: int = 32):
    import foxglove.messages as fm

    a = np.linspace(0.0, 2 * np.pi, n + 1)
    pts = np.column_stack([radius_m * np.cos(a), radius_m * np.sin(a), np.zeros_like(a)])
    return fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, pose=fx.pose(T),
                            thickness=0.0008, points=[_point(p) for p in pts],
                            color=_color(rgba))


def label(T: np.ndarray, text: str, rgba):
    import foxglove.messages as fm

    Tl = np.eye(4)
    Tl[:3, 3] = np.asarray(T)[:3, 3] + np.asarray(T)[:3, 2] * 0.025
    return fm.TextPrimitive(pose=fx.pose(Tl), billboard=True, font_size=14.0,
                            scale_invariant=True, color=_color(rgba), text=text)


def entity(id_: str, time_ns: int, frame_id: str = "base", frame_locked: bool = False, **prims):
    import foxglove.messages as fm

    return fm.SceneEntity(timestamp=fx.timestamp(time_ns), frame_id=frame_id, id=id_,
                          frame_locked=frame_locked, **prims)


def scene_update(entities) -> bytes:
    import foxglove.messages as fm

    return fm.SceneUpdate(entities=list(entities)).encode()


# ----------------------------------------------------------------------------- frames


def rig_frames(config, run_dir: Path | None, truth=None, with_links: bool = True) -> fx.RigFrames:
    """The rig's frames from the run directory: the calibrated hand-eye and stereo extrinsics of
    ``calibrate/calibration.json`` where it exists, else the config's nominal mount."""
    import json

    from peghole_cli.scene.tool import (
        T_left_right,
        nominal_T_flange_camera,
        nominal_T_flange_pegtip,
    )

    T_fc = nominal_T_flange_camera(config.camera)
    T_lr = T_left_right(config.camera)
    cal = None if run_dir is None else Path(run_dir) / "calibrate" / "calibration.json"
    if cal is not None and cal.exists():
        try:
            d = json.loads(cal.read_text())
            T_fc = np.asarray(d["T_flange_camera"], dtype=float).reshape(4, 4)
            T_rl = np.eye(4)
            T_rl[:3, :3] = np.asarray(d["R_right_left"], dtype=float).reshape(3, 3)
            T_rl[:3, 3] = np.asarray(d["T_right_left_m"], dtype=float).ravel()
            T_lr = np.linalg.inv(T_rl)
        except (OSError, ValueError, KeyError, TypeError):
            pass
    links = robot_links(config) if with_links else None
    return fx.RigFrames(T_fc, T_lr, nominal_T_flange_pegtip(config.scene.peg),
                        None if truth is None else truth.T_flange_camera,
                        None if truth is None else truth.T_flange_pegtip, links)


# ----------------------------------------------------------------------------- stage scenes


def reconstruct_messages(run_dir: Path, config, time_ns: int) -> list[tuple[str, bytes]]:
    from peghole_cli.viz.artefacts import load_run

    art = load_run(run_dir, states=False, recording=False)
    out = []
    clouds = list(art.clouds) + ([art.merged] if art.merged is not None else [])
    for c in clouds:
        keep = voxel_thin(c.points_base, CLOUD_VOXEL_M)
        zn = None if c.zncc is None else c.zncc[keep]
        out.append((f"/reconstruct/{c.name}/cloud", point_cloud(c.points_base[keep], zn, time_ns)))
    if art.mesh is not None:
        V, F = cluster_mesh(art.mesh[0], art.mesh[1], MESH_CELL_M)
        out.append(("/reconstruct/mesh", scene_update([
            entity("reconstruct/mesh", time_ns, triangles=[triangles(V, F, MESH_COLOR)])])))
    return out


def detect_messages(run_dir: Path, time_ns: int) -> list[tuple[str, bytes, int]]:
    """The detections of every scan image as foxglove.ImageAnnotations on
    ``/camera/{side}/detections``, stamped with their image's capture time (so that Foxglove's
    image panel draws them on their image): box, centroid, score."""
    import json

    import foxglove.messages as fm

    try:
        det = json.loads((run_dir / "detect" / "detections.json").read_text())
        views = json.loads((run_dir / "scan" / "views.json").read_text())["views"]
        t_of = {int(v["index"]): int(v["capture_time_ns"]) for v in views}
    except (OSError, ValueError, KeyError, TypeError):
        return []
    out = []
    for img in det.get("images", []):
        try:
            t = t_of[int(img["view"])]
        except (KeyError, ValueError, TypeError):
            continue
        ts = fx.timestamp(t)
        boxes, circles, texts = [], [], []
        for d in img.get("detections", []):
            x0, y0, x1, y1 = (float(v) for v in d["box_xyxy"])
            cx, cy = (float(v) for v in d["centroid_xy"])
            boxes.append(fm.PointsAnnotation(
                timestamp=ts, type=fm.PointsAnnotationType.LineLoop, thickness=2.0,
                points=[fm.Point2(x=x0, y=y0), fm.Point2(x=x1, y=y0), fm.Point2(x=x1, y=y1),
                        fm.Point2(x=x0, y=y1)], outline_color=_color(TARGET_COLOR)))
            circles.append(fm.CircleAnnotation(timestamp=ts, position=fm.Point2(x=cx, y=cy),
                                               diameter=4.0, thickness=1.5,
                                               outline_color=_color(HOLE_COLOR)))
            texts.append(fm.TextAnnotation(timestamp=ts, position=fm.Point2(x=x0, y=y0 - 4.0),
                                           text=f"hole {float(d.get('score', 0.0)):.3f}",
                                           font_size=14.0, text_color=_color(TARGET_COLOR)))
        msg = fm.ImageAnnotations(circles=circles, points=boxes, texts=texts).encode()
        out.append((f"/camera/{img.get('side', 'left')}/detections", msg, t))
    return out


def localize_messages(run_dir: Path, config, time_ns: int) -> list[tuple[str, bytes]]:
    from peghole_cli.viz.artefacts import load_run

    art = load_run(run_dir, states=False, recording=False)
    if not art.holes:
        return []
    r = 0.5 * config.scene.workpiece.hole_diameter_m
    ents, frames = [], []
    for h in art.holes:
        rgba = TARGET_COLOR if h.index == art.target_hole else HOLE_COLOR
        name = f"hole_{h.index}"
        ents.append(entity(f"localize/{name}", time_ns, arrows=axes_arrows(h.T_base_hole),
                           lines=[ring(h.T_base_hole, r, rgba)],
                           texts=[label(h.T_base_hole, name + (" (target)" if h.index ==
                                                              art.target_hole else ""), rgba)]))
        frames.append(("base", name, h.T_base_hole))
    return [("/localize/holes", scene_update(ents)),
            (fx.TF_TOPIC, fx.frame_transforms(frames, time_ns))]


def truth_messages(config, truth, time_ns: int) -> list[tuple[str, bytes]]:
    """The true workpiece (top surface and end flanges) and hole frames (simulation only)."""
    import foxglove.messages as fm

    from peghole_cli.scene.workpiece import hole_positions, leg_boxes, make_profile, top_mesh

    if truth is None or truth.T_base_workpiece is None:
        return []
    wc = config.scene.workpiece
    prof = make_profile(wc)
    V, F, _ = top_mesh(prof, hole_positions(wc, prof), wc.width_m)
    cubes = [fm.CubePrimitive(pose=fx.pose(b.T_workpiece_box),
                              size=fm.Vector3(x=2 * float(b.half_size_m[0]),
                                              y=2 * float(b.half_size_m[1]),
                                              z=2 * float(b.half_size_m[2])),
                              color=_color(TRUTH_COLOR))
             for b in leg_boxes(prof, wc.width_m, wc.thickness_m)]
    ents = [entity("truth/workpiece", time_ns, "true/workpiece",
                   triangles=[triangles(V, F, TRUTH_COLOR)], cubes=cubes)]
    frames = [("base", "true/workpiece", truth.T_base_workpiece)]
    for i, h in enumerate(truth.holes):
        name = f"true/hole_{i}"
        ents.append(entity(f"truth/hole_{i}", time_ns, arrows=axes_arrows(h.T_base_hole),
                           lines=[ring(h.T_base_hole, 0.5 * h.diameter_m, TRUTH_COLOR)]))
        frames.append(("base", name, h.T_base_hole))
    return [("/truth/scene", scene_update(ents)),
            (fx.TF_TOPIC, fx.frame_transforms(frames, time_ns))]


ROBOT_ASSET = "panda_display.npz"
"""The coarse display meshes of the robot's visuals, made by `make_robot_asset` from the visual
meshes the URDF names (parsing those OBJ files takes seconds; this file loads in milliseconds)."""


def robot_display_meshes(names, meshes) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """name -> (vertices (N, 3) float32, faces (M, 3) uint32, rgb (3,)) at `ROBOT_CELL_M`."""
    out = {}
    for name, m in zip(names, meshes):
        V, F = cluster_mesh(m.vertices.astype(float), m.faces, ROBOT_CELL_M)
        rgb = m.colors.mean(axis=0) if len(m.colors) else np.array(WHITE[:3])
        out[name] = (V.astype(np.float32), F.astype(np.uint32), np.asarray(rgb, dtype=np.float32))
    return out


def robot_asset_path() -> Path:
    from importlib import resources

    return Path(str(resources.files("peghole_cli") / "assets" / "foxglove" / ROBOT_ASSET))


def make_robot_asset(config, path: Path | None = None) -> Path:
    """Write the display meshes of ``config``'s robot (``python -m
    peghole_cli.viz.foxglove_scene``; tests/test_foxglove_layout.py checks it is current)."""
    from peghole_cli.viz.robot import robot_visual

    rv = robot_visual(config)
    path = robot_asset_path() if path is None else Path(path)
    arrays: dict[str, Any] = {}
    for name, (V, F, rgb) in robot_display_meshes(rv.names, rv.meshes()).items():
        arrays[f"{name}/V"], arrays[f"{name}/F"], arrays[f"{name}/rgb"] = V, F, rgb
    joints, placements = visual_mounts(rv)
    arrays |= {"names": np.array(rv.names), "joints": np.array(joints), "placements": placements}
    with open(path, "wb") as fh:
        np.savez_compressed(fh, **arrays)
    return path


def visual_mounts(rv) -> tuple[list[str], np.ndarray]:
    """Each visual's parent joint and its placement in that joint's frame (pinocchio's
    ``GeometryObject.parentJoint`` / ``.placement``): with them a plain kinematic model places
    the visuals without loading any mesh."""
    names = [rv.model.model.names[g.parentJoint] for g in rv.geom.geometryObjects]
    return names, np.array([g.placement.homogeneous for g in rv.geom.geometryObjects])


class VisualPlacer:
    """``q -> [(visual, T_base_visual)]`` from the shipped mounts and the controller's kinematic
    model (no geometry, no meshes: a robot description loads in milliseconds)."""

    def __init__(self, config, names, joints, placements):
        import pinocchio as pin

        from peghole_cli.control.model import PandaModel

        self._pin = pin
        self.model = PandaModel.from_config(config).model
        self.data = self.model.createData()
        self.names = list(names)
        self.joint_ids = [self.model.getJointId(str(j)) for j in joints]
        if any(j >= self.model.njoints for j in self.joint_ids):
            raise ValueError("the robot description has other joints than the shipped mounts")
        self.placements = np.asarray(placements, dtype=float)

    def __call__(self, q) -> list[tuple[str, np.ndarray]]:
        q = np.asarray(q, dtype=float)
        if q.shape[0] < self.model.nq:  # fingers: at their neutral position
            q = np.concatenate([q, self._pin.neutral(self.model)[q.shape[0]:]])
        self._pin.forwardKinematics(self.model, self.data, q)
        return [(n, self.data.oMi[j].homogeneous @ M)
                for n, j, M in zip(self.names, self.joint_ids, self.placements)]


def robot_links(config):
    """The visuals' placements function for ``RigFrames.links``: from the shipped asset when it
    describes this robot, else from the robot's own geometry (`viz.robot.RobotVisual`)."""
    p = robot_asset_path()
    if p.exists():
        with np.load(p, allow_pickle=False) as z:
            names, joints, placements = list(z["names"]), list(z["joints"]), z["placements"]
        try:
            return VisualPlacer(config, names, joints, placements)
        except ValueError:
            pass
    from peghole_cli.viz.robot import robot_visual

    rv = robot_visual(config)
    return lambda q: list(zip(rv.names, rv.placements(q)))


def _robot_display(config):
    p = robot_asset_path()
    if p.exists():
        with np.load(p, allow_pickle=False) as z:
            names = [str(n) for n in z["names"]]
            return {n: (z[f"{n}/V"], z[f"{n}/F"], z[f"{n}/rgb"]) for n in names}
    from peghole_cli.viz.robot import robot_visual

    rv = robot_visual(config)
    return robot_display_meshes(rv.names, rv.meshes())


def robot_model_messages(config, time_ns: int) -> list[tuple[str, bytes]]:
    """The robot's display meshes, one entity per visual locked to its frame on /tf."""
    ents = []
    for name, (V, F, rgb) in _robot_display(config).items():
        ents.append(entity(f"robot/{name}", time_ns, name, frame_locked=True,
                           triangles=[triangles(V, F, (*map(float, rgb), 1.0),
                                                grid=ROBOT_GRID)]))
    return [("/robot/model", scene_update(ents))]


class FoxgloveScene:
    """Session side of the Foxglove channels: the rig frames, the motion hook and the stage-end
    scenes; ``write(topic, bytes, time_ns)`` is the recording writer's ``write_raw``."""

    def __init__(self, writer, config, run_dir: Path):
        self.writer = writer
        self.config = config
        self.run_dir = Path(run_dir)
        self.telemetry: fx.FoxgloveTelemetry | None = None
        self._robot_written = False
        self._truth = None
        self._time = 0

    def attach(self, backend) -> None:
        """Hook into a `RecordingBackend` (its robot's motion hooks, its ground truth)."""
        self._truth = backend.ground_truth()
        self._time = backend.clock.time_ns
        backend.robot.motion_hooks.insert(0, self._on_motion)
        self._guarded("attach", self._attach)

    def _attach(self) -> None:
        frames = rig_frames(self.config, self.run_dir, self._truth)
        self.telemetry = fx.FoxgloveTelemetry(self.writer, frames)
        self._emit(truth_messages(self.config, self._truth, self._time))

    def _emit(self, msgs: list[tuple[str, bytes]], time_ns: int | None = None) -> None:
        for topic, data in msgs:
            self.writer.write_raw(topic, data, self._time if time_ns is None else time_ns)

    def _guarded(self, what: str, fn, *args) -> None:
        """A view must never fail the run it shows: an error skips that part of the channels,
        says so on stderr and in the recording (``/log/foxglove``)."""
        try:
            fn(*args)
        except Exception as exc:  # noqa: BLE001
            msg = f"foxglove channels: {what} skipped ({type(exc).__name__}: {exc})"
            print(f"warning: {msg}", file=sys.stderr)
            self.writer.write("/log/foxglove", {"message": msg}, self._time)

    def _on_motion(self, samples, controller) -> None:
        self._guarded("motion", self._motion, samples, controller)

    def _motion(self, samples, controller) -> None:
        if not self._robot_written and samples:
            self._robot_written = True
            self._emit(robot_model_messages(self.config, int(samples[0][1].time_ns)),
                       int(samples[0][1].time_ns))
        if self.telemetry is not None:
            self.telemetry.on_motion(samples, controller)

    def stage_end(self, stage: str, time_ns: int) -> None:
        """Write the scene of a stage that just ended (its folder is in place)."""
        self._time = int(time_ns)
        self._guarded(f"stage {stage}", self._stage_end, stage, int(time_ns))

    def _stage_end(self, stage: str, time_ns: int) -> None:
        if stage == "calibrate" and self.telemetry is not None:
            frames = rig_frames(self.config, self.run_dir, self._truth, with_links=False)
            self.telemetry.frames.T_flange_camera = frames.T_flange_camera
            self.telemetry.frames.T_left_right = frames.T_left_right
        elif stage == "detect":
            for topic, data, t in detect_messages(self.run_dir, time_ns):
                self.writer.write_raw(topic, data, t)
        elif stage == "reconstruct":
            self._emit(reconstruct_messages(self.run_dir, self.config, time_ns))
        elif stage == "localize":
            self._emit(localize_messages(self.run_dir, self.config, time_ns))


if __name__ == "__main__":
    from peghole_cli.config import Config

    print(make_robot_asset(Config()))
