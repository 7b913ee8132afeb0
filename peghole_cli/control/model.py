"""The controller's model of the Panda (pinocchio), built from the plant's own description.

Eq. (3) of the paper: ``M(q) ddq + C(q, dq) dq + F(dq) + g(q) = tau + J^T h``.  `PandaModel`
gives M, C (so that ``C^T dq`` of the momentum observer, eq. (10), is available), g, the Gaz
friction ``tau_f(dq)``, forward kinematics of the flange and of frames rigidly attached to it
(Σp of eqs. (1)-(2), the camera of eq. (4)) and their geometric Jacobians in the base frame.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from peghole_cli.config import Config, RobotConfig, SceneConfig
from peghole_cli.control import _kernels as K
from peghole_cli.geometry import skew
from peghole_cli.scene.robot_description import (
    FLANGE_LINK,
    PandaDynamics,
    nominal_dynamics,
    panda_urdf,
)
from peghole_cli.scene.tool import finger_half_opening_m


def gaz_friction(dq: np.ndarray, phi1: np.ndarray, phi2: np.ndarray,
                 phi3: np.ndarray) -> np.ndarray:
    """Gaz 2019 sigmoid friction tau_f(dq) (`_kernels.gaz_friction`, the one implementation)."""
    dq = np.asarray(dq, dtype=float)
    out = np.empty_like(dq)
    K.gaz_friction(dq, np.asarray(phi1, dtype=float), np.asarray(phi2, dtype=float),
                   np.asarray(phi3, dtype=float), out)
    return out


class PandaModel:
    """Kinematics and dynamics of the 7 arm joints; all methods take and return numpy arrays.

    Attributes:
      q_min_rad, q_max_rad: (7,) joint position limits of the URDF.
      dq_max_rad_s, tau_max_Nm: (7,) velocity and effort limits of the URDF.
      dynamics: the `PandaDynamics` the model was built with.
      urdf: the URDF text (the plant loads the same one).
    """

    def __init__(self, urdf: str, dynamics: PandaDynamics):
        self.urdf = urdf
        self.dynamics = dynamics
        self.model = pin.buildModelFromXML(urdf)
        self.data = self.model.createData()
        self.flange_id = self.model.getFrameId(FLANGE_LINK)
        self.q_min_rad = self.model.lowerPositionLimit.copy()
        self.q_max_rad = self.model.upperPositionLimit.copy()
        self.dq_max_rad_s = self.model.velocityLimit.copy()
        self.tau_max_Nm = self.model.effortLimit.copy()

    @classmethod
    def from_config(cls, cfg: Config | RobotConfig, scene: SceneConfig | None = None) -> PandaModel:
        """The nominal model: Gaz links + configured load, fingers closed on the configured peg."""
        if isinstance(cfg, Config):
            robot, scene = cfg.robot, cfg.scene
        else:
            robot, scene = cfg, scene or SceneConfig()
        dyn = nominal_dynamics(robot)
        return cls(panda_urdf(dyn, finger_half_opening_m(scene.peg)), dyn)

    # ------------------------------------------------------------------ kinematics

    def fk_flange(self, q: np.ndarray) -> np.ndarray:
        """T_base_flange (4x4), the pose libfranka reports as ``O_T_EE`` (flange, no EE offset)."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        return self.data.oMf[self.flange_id].homogeneous.copy()

    def fk(self, q: np.ndarray, T_flange_frame: np.ndarray) -> np.ndarray:
        """T_base_frame of a frame rigidly attached to the flange (eqs. (1)-(2))."""
        return self.fk_flange(q) @ T_flange_frame

    def jacobian(self, q: np.ndarray, T_flange_frame: np.ndarray | None = None) -> np.ndarray:
        """6x7 geometric Jacobian [linear; angular] in the base frame of an attached frame's origin.

        ``v_frame = v_flange + w x (p_frame - p_flange)``: the flange Jacobian (pinocchio,
        LOCAL_WORLD_ALIGNED) with its linear rows shifted to the frame origin.
        """
        q = np.asarray(q, dtype=float)
        J = pin.computeFrameJacobian(self.model, self.data, q, self.flange_id,
                                     pin.ReferenceFrame.LOCAL_WORLD_ALIGNED).copy()
        if T_flange_frame is not None:
            R_base_flange = self.data.oMf[self.flange_id].rotation
            r_base = R_base_flange @ np.asarray(T_flange_frame)[:3, 3]
            J[:3] -= skew(r_base) @ J[3:]
        return J

    # ------------------------------------------------------------------ dynamics (eq. 3)

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """M(q), 7x7 symmetric positive definite."""
        M = pin.crba(self.model, self.data, np.asarray(q, dtype=float))
        return np.triu(M) + np.triu(M, 1).T

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """g(q), (7,)."""
        q = np.asarray(q, dtype=float)
        return pin.computeGeneralizedGravity(self.model, self.data, q).copy()

    def coriolis_matrix(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """C(q, dq), 7x7, with ``dM/dt = C + C^T`` (the property the momentum observer uses)."""
        return pin.computeCoriolisMatrix(self.model, self.data, np.asarray(q, dtype=float),
                                         np.asarray(dq, dtype=float)).copy()

    def friction(self, dq: np.ndarray) -> np.ndarray:
        """Gaz sigmoid friction torques tau_f(dq), (7,), with this model's parameters."""
        d = self.dynamics
        return gaz_friction(dq, d.phi1_Nm, d.phi2_s_per_rad, d.phi3_rad_per_s)

    def inverse_dynamics(self, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray) -> np.ndarray:
        """M ddq + C dq + g (RNEA), without friction."""
        return pin.rnea(self.model, self.data, np.asarray(q, float), np.asarray(dq, float),
                        np.asarray(ddq, float)).copy()

    def clamp_to_limits(self, q: np.ndarray, margin_rad: float = 0.0) -> np.ndarray:
        return np.clip(q, self.q_min_rad + margin_rad, self.q_max_rad - margin_rad)
