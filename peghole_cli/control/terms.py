"""Per-period model terms for the 1 kHz controllers, computed with few pinocchio passes.

`PandaModel`'s methods are convenient but each runs its own pass and copies; a controller needs
M, C, g and the peg-tip Jacobian for the same (q, dq) every millisecond, so `ArmTerms` runs the
passes once on its own pinocchio ``Data`` and exposes the results as arrays.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from peghole_cli.control import _kernels as K
from peghole_cli.control.model import PandaModel

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


class ArmTerms:
    """Kinematics (and optionally dynamics) of a flange-attached frame, refreshed by `update`.

    Attributes after ``update(q, dq)``:
      T_base_flange (4x4), T_base_frame (4x4), J (6x7, [linear; angular] at the frame origin,
      base frame); with ``dynamics=True`` also M (7x7), C (7x7) and g (7,).
    """

    def __init__(self, model: PandaModel, T_flange_frame: np.ndarray):
        self.pm = model.model
        self.data = self.pm.createData()
        self.fid = model.flange_id
        self.T_ff = np.asarray(T_flange_frame, dtype=float).copy()
        self.T_base_flange = np.eye(4)
        self.T_base_frame = np.eye(4)
        self.J = np.zeros((6, 7))
        self.M = np.zeros((7, 7))
        self.C = np.zeros((7, 7))
        self.g = np.zeros(7)
        self._p_ff = self.T_ff[:3, 3].copy()

    def update(self, q: np.ndarray, dq: np.ndarray | None = None, dynamics: bool = False) -> None:
        pm, d = self.pm, self.data
        pin.computeJointJacobians(pm, d, q)
        T_flange = pin.updateFramePlacement(pm, d, self.fid).homogeneous
        J = pin.getFrameJacobian(pm, d, self.fid, _LWA)
        # Frame pose, and the linear rows shifted from the flange to the frame origin.
        K.frame_terms(T_flange, self.T_ff, J, self._p_ff, self.T_base_flange, self.T_base_frame,
                      self.J)
        if dynamics:
            K.symmetrize_upper(pin.crba(pm, d, q), self.M)  # crba fills the upper triangle
            self.C[:] = pin.computeCoriolisMatrix(pm, d, q, dq)
            self.g[:] = pin.computeGeneralizedGravity(pm, d, q)
