"""Build the MuJoCo model: the shared Panda URDF (loaded by MjSpec) plus the scene, added
programmatically.

Collision classes: arm/tool geoms have contype=2, conaffinity=1 and world geoms (table,
workpiece, target) contype=1, conaffinity=2, so the arm touches the world but never itself.
URDF collision meshes go to geom group 3 (not rendered); visual meshes stay in group 1.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from peghole_cli.config import Config
from peghole_cli.geometry import pose
from peghole_cli.scene.appearance import Appearance, ImageEffects, resolve_appearance, sheet_texture
from peghole_cli.scene.peg import peg_vertices_pegtip
from peghole_cli.scene.robot_description import ARM_JOINTS, FLANGE_LINK
from peghole_cli.scene.target import PLATE_THICKNESS_M
from peghole_cli.scene.tool import T_left_right
from peghole_cli.scene.world import Scene

from .config import MujocoBackendConfig

ARM_TYPE, ARM_AFFINITY = 2, 1
WORLD_TYPE, WORLD_AFFINITY = 1, 2
HIDDEN_GROUP = 3
STEEL_FRICTION = (0.3, 0.005, 0.0001)
PEG = "peg"
LEFT_CAM, RIGHT_CAM = "ir_left", "ir_right"
TARGET_BODY = "calibration_target"
TARGET_AWAY_M = np.array([0.0, 0.0, -2.0])
WORKPIECE_BODY = "workpiece"
# Where the workpiece waits (an offset from its placement) while the cell is calibrated: below
# the table and apart from the stowed target.
WORKPIECE_AWAY_M = np.array([1.0, 1.0, -2.0])
IMAGE_EFFECTS = "appearance_image_effects"
"""Custom numeric of a model whose images carry `ImageEffects` (absent: none)."""
R_CV_MJ = np.diag([1.0, -1.0, -1.0])
"""OpenCV optical frame (z forward, y down) → MuJoCo camera frame (-z forward, y up)."""


@dataclass(frozen=True)
class ContactParams:
    """Steel on steel: stiff (time constant 2 steps), critically damped, tiny margin."""

    solref: tuple[float, float]
    solimp: tuple[float, float, float, float, float] = (0.95, 0.99, 0.0002, 0.5, 2.0)
    margin_m: float = 0.0
    condim: int = 4


def quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix → MuJoCo quaternion (w, x, y, z)."""
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z])


def _place(el, T: np.ndarray) -> None:
    el.pos = T[:3, 3]
    el.quat = quat(T[:3, :3])


def _texture(spec: mujoco.MjSpec, name: str, grey: np.ndarray) -> None:
    rgb = np.repeat(grey[:, :, None], 3, axis=2)
    tex = spec.add_texture(name=name, type=mujoco.mjtTexture.mjTEXTURE_2D,
                           width=grey.shape[1], height=grey.shape[0], nchannel=3)
    tex.data = np.ascontiguousarray(rgb).tobytes()
    mat = spec.add_material(name=name)
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = name
    mat.specular, mat.shininess, mat.reflectance = 0.0, 0.0, 0.0


def _world_geom(body, contact: ContactParams, **kw):
    g = body.add_geom(contype=WORLD_TYPE, conaffinity=WORLD_AFFINITY, friction=STEEL_FRICTION,
                      solref=contact.solref, solimp=contact.solimp, margin=contact.margin_m,
                      condim=contact.condim, **kw)
    return g


def _textured_mesh(spec, name: str, verts, faces, uv) -> None:
    mesh = spec.add_mesh(name=name)
    mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL  # an open surface has no volume
    mesh.uservert = np.asarray(verts, dtype=np.float32).ravel()
    mesh.userface = np.asarray(faces, dtype=np.int32).ravel()
    mesh.usertexcoord = np.asarray(uv, dtype=np.float32).ravel()
    mesh.userfacetexcoord = np.asarray(faces, dtype=np.int32).ravel()


def add_workpiece(spec: mujoco.MjSpec, scene: Scene, contact: ContactParams,
                  app: Appearance | None = None) -> None:
    wp = scene.workpiece
    app = app or Appearance()
    body = spec.worldbody.add_body(name=WORKPIECE_BODY)
    _place(body, scene.T_base_workpiece)
    _texture(spec, "speckle", sheet_texture(wp, app))
    if app.specular > 0:  # bare steel glints through the thin paint
        mat = spec.material("speckle")
        mat.specular, mat.shininess = app.specular, app.shininess
    _textured_mesh(spec, "sheet_top", wp.vertices_m, wp.faces, wp.texcoords)
    body.add_geom(name="sheet_visual", type=mujoco.mjtGeom.mjGEOM_MESH, meshname="sheet_top",
                  material="speckle", contype=0, conaffinity=0, group=1)
    for i, box in enumerate(wp.boxes):
        leg = i in wp.leg_boxes
        g = _world_geom(body, contact, name=f"sheet_box{i}", type=mujoco.mjtGeom.mjGEOM_BOX,
                        size=box.half_size_m, group=1 if leg else HIDDEN_GROUP,
                        rgba=(0.85, 0.85, 0.85, 1.0))
        _place(g, box.T_workpiece_box)
        if leg and app.specular > 0:
            mat = spec.add_material(name=f"flange_steel{i}", rgba=(1.0, 1.0, 1.0, 1.0))
            mat.specular, mat.shininess = app.specular, app.shininess
            g.material = mat.name


def add_table(spec: mujoco.MjSpec, scene: Scene, contact: ContactParams) -> None:
    z = scene.config.scene.table_height_m
    _world_geom(spec.worldbody, contact, name="table", type=mujoco.mjtGeom.mjGEOM_PLANE,
                size=(2.0, 2.0, 0.01), pos=(0.0, 0.0, z), rgba=(0.22, 0.22, 0.22, 1.0), group=1)


def add_target(spec: mujoco.MjSpec, scene: Scene, contact: ContactParams) -> None:
    """The calibration target as a mocap body, parked below the table until it is placed."""
    tg = scene.target
    body = spec.worldbody.add_body(name=TARGET_BODY, mocap=True, pos=TARGET_AWAY_M)
    (x0, x1), (y0, y1) = tg.x_range_m, tg.y_range_m
    verts = [(x0, y0, 0.0), (x1, y0, 0.0), (x1, y1, 0.0), (x0, y1, 0.0)]
    uv = [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)]
    _texture(spec, "checker", tg.texture)
    _textured_mesh(spec, "target_face", verts, [(0, 1, 2), (0, 2, 3)], uv)
    body.add_geom(name="target_face", type=mujoco.mjtGeom.mjGEOM_MESH, meshname="target_face",
                  material="checker", contype=0, conaffinity=0, group=1)
    c = tg.centre_target_m
    t = PLATE_THICKNESS_M
    _world_geom(body, contact, name="target_plate", type=mujoco.mjtGeom.mjGEOM_BOX,
                size=((x1 - x0) / 2, (y1 - y0) / 2, t / 2), pos=(c[0], c[1], -t / 2 - 1e-5),
                rgba=(0.3, 0.3, 0.3, 1.0), group=1)


def _arm_geom(body, contact: ContactParams, **kw):
    return body.add_geom(contype=ARM_TYPE, conaffinity=ARM_AFFINITY, friction=STEEL_FRICTION,
                         solref=contact.solref, solimp=contact.solimp, margin=contact.margin_m,
                         condim=contact.condim, **kw)


def add_peg(spec: mujoco.MjSpec, flange, scene: Scene, contact: ContactParams) -> None:
    peg = scene.config.scene.peg
    v_pegtip = peg_vertices_pegtip(peg)
    v_flange = (scene.T_flange_pegtip[:3, :3] @ v_pegtip.T).T + scene.T_flange_pegtip[:3, 3]
    mesh = spec.add_mesh(name="peg")
    mesh.uservert = v_flange.astype(np.float32).ravel()
    _arm_geom(flange, contact, name=PEG, type=mujoco.mjtGeom.mjGEOM_MESH, meshname="peg",
              rgba=(0.55, 0.56, 0.58, 1.0), group=1)


def add_camera(spec: mujoco.MjSpec, flange, scene: Scene, contact: ContactParams) -> None:
    """The D435 on its 3D-printed support, and the two IR imagers as MuJoCo cameras."""
    cam = scene.config.camera
    T_fl = scene.T_flange_camera
    T_fr = T_fl @ T_left_right(cam)
    fovy = np.rad2deg(2.0 * np.arctan(0.5 * cam.height_px / cam.fy_px))
    for name, T in ((LEFT_CAM, T_fl), (RIGHT_CAM, T_fr)):
        c = flange.add_camera(name=name, fovy=fovy)
        _place(c, pose(T[:3, :3] @ R_CV_MJ, T[:3, 3]))
    # Housing 90 x 25 x 25 mm, lens face at the optical origin, centred 25 mm right of the left.
    T_case = T_fl @ pose(np.eye(3), np.array([cam.baseline_m / 2, 0.0, -0.0125]))
    g = _arm_geom(flange, contact, name="camera_case", type=mujoco.mjtGeom.mjGEOM_BOX,
                  size=(0.045, 0.0125, 0.0125), rgba=(0.1, 0.1, 0.1, 1.0), group=1)
    _place(g, T_case)
    # Support: a plate from the flange to the camera's back.
    p = T_fl[:3, 3]
    g = _arm_geom(flange, contact, name="camera_support", type=mujoco.mjtGeom.mjGEOM_BOX,
                  size=(0.012, 0.003, p[2] / 2), rgba=(0.15, 0.3, 0.7, 1.0), group=1)
    yaw = np.arctan2(p[1], p[0])
    R = Rotation.from_euler("z", yaw + np.pi / 2).as_matrix()
    _place(g, pose(R, np.array([p[0] * 0.9, p[1] * 0.9, p[2] / 2])))


def configure_arm(spec: mujoco.MjSpec, config: Config, contact: ContactParams) -> None:
    """Joint armature, gravity compensation through the actuators, velocity-loop actuators."""
    bcfg = MujocoBackendConfig.of(config)
    for body in spec.bodies:
        if body.name.startswith("panda_"):
            body.gravcomp = 1.0
    for g in spec.geoms:
        if g.contype == 1 and g.group == 0:  # URDF collision geoms
            g.contype, g.conaffinity, g.group = ARM_TYPE, ARM_AFFINITY, HIDDEN_GROUP
            g.solref, g.solimp, g.margin = contact.solref, contact.solimp, contact.margin_m
            g.friction = STEEL_FRICTION
    for i, name in enumerate(ARM_JOINTS):
        j = spec.joint(name)
        j.armature = bcfg.armature_kgm2[i]
        j.actgravcomp = True
        kv = bcfg.velocity_gain_Nm_s_per_rad[i]
        effort = 87.0 if i < 4 else 12.0
        a = spec.add_actuator(name=f"vel{i + 1}", target=name,
                              trntype=mujoco.mjtTrn.mjTRN_JOINT)
        a.set_to_velocity(kv=kv)
        a.forcelimited = True
        a.forcerange = (-effort, effort)
        j.actfrclimited = True
        j.actfrcrange = (-effort, effort)


def configure_options(spec: mujoco.MjSpec, config: Config) -> None:
    opt = spec.option
    opt.timestep = MujocoBackendConfig.of(config).timestep_s
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    opt.impratio = 1.0
    cam = config.camera
    vis = spec.visual
    vis.global_.offwidth = max(cam.width_px, 640)
    vis.global_.offheight = max(cam.height_px, 480)
    vis.quality.shadowsize = 0
    vis.headlight.active = 1
    vis.headlight.ambient = (0.55, 0.55, 0.55)
    vis.headlight.diffuse = (0.0, 0.0, 0.0)
    vis.headlight.specular = (0.0, 0.0, 0.0)
    vis.map.znear = 0.005
    vis.map.zfar = 20.0
    spec.stat.extent = 2.0


def add_lights(spec: mujoco.MjSpec, app: Appearance | None = None) -> None:
    """Room light from above (the IR emitter is off): soft, no shadows; tilted, and with a
    specular part when the appearance asks for it."""
    app = app or Appearance()
    light = spec.worldbody.add_light(name="room", pos=(0.5, 0.0, 2.5), dir=(0.0, 0.0, -1.0),
                                     castshadow=False)
    light.type = mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
    light.diffuse = (0.40, 0.40, 0.40)
    light.specular = (0.0, 0.0, 0.0)
    light.ambient = (0.0, 0.0, 0.0)
    if app.lit_differently:
        light.dir = app.light_dir()
        light.specular = (0.6, 0.6, 0.6) if app.specular > 0 else (0.0, 0.0, 0.0)


def add_image_effects(spec: mujoco.MjSpec, effects: ImageEffects) -> None:
    """The optics' image effects travel with the model (the camera reads them back)."""
    if not effects.is_identity:
        spec.add_numeric(name=IMAGE_EFFECTS, data=effects.to_vector(), size=5)


def image_effects(model: mujoco.MjModel) -> ImageEffects | None:
    """`ImageEffects` of a model built by `build_model`, None when it has none."""
    try:
        return ImageEffects.from_vector(model.numeric(IMAGE_EFFECTS).data)
    except KeyError:
        return None


def contact_params(config: Config) -> ContactParams:
    return ContactParams(solref=(max(2.0 * MujocoBackendConfig.of(config).timestep_s, 0.001), 1.0))


def build_model(config: Config, scene: Scene, urdf: str) -> mujoco.MjModel:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pybullet_data OBJ files lack some texture coordinates
        spec = mujoco.MjSpec.from_string(urdf)
    contact = contact_params(config)
    app = resolve_appearance(config)
    configure_options(spec, config)
    configure_arm(spec, config, contact)
    flange = spec.body(FLANGE_LINK)
    add_peg(spec, flange, scene, contact)
    add_camera(spec, flange, scene, contact)
    add_table(spec, scene, contact)
    add_workpiece(spec, scene, contact, app)
    add_target(spec, scene, contact)
    add_lights(spec, app)
    add_image_effects(spec, app.effects)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return spec.compile()
