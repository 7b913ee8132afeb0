"""Per-period model terms for the 1 kHz controllers, in one compiled call (`chain.chain_terms`).

`PandaModel`'s methods are convenient but each runs its own pinocchio pass and copies; a
controller needs the peg-tip pose and Jacobian (and M, g, ``C^T dq``) for the same (q, dq) every
millisecond, so `ArmTerms` evaluates the model's chain once into its own arrays.
"""

from __future__ import annotations

import numpy as np

from peghole_cli.control.chain import SerialChain, chain_terms
from peghole_cli.control.model import PandaModel


class ArmTerms:
    """Kinematics (and optionally dynamics) of a flange-attached frame, refreshed by `update`.

    Attributes after ``update(q, dq)``:
      T_base_flange (4x4), T_base_frame (4x4), J (6x7, [linear; angular] at the frame origin,
      base frame); with ``dynamics=True`` also M (7x7), Ctdq (7,) = ``C(q, dq)^T dq`` and g (7,).
    """

    def __init__(self, model: PandaModel, T_flange_frame: np.ndarray):
        self.chain = SerialChain.from_pinocchio(model.model, model.flange_id)
        self._arrays = self.chain.arrays()
        self.T_ff = np.ascontiguousarray(T_flange_frame, dtype=float).copy()
        self.T_base_flange = np.eye(4)
        self.T_base_frame = np.eye(4)
        self.J = np.zeros((6, 7))
        self.M = np.zeros((7, 7))
        self.Ctdq = np.zeros(7)
        self.g = np.zeros(7)
        self._zero = np.zeros(7)

    def update(self, q: np.ndarray, dq: np.ndarray | None = None, dynamics: bool = False) -> None:
        chain_terms(np.asarray(q, dtype=float), self._zero if dq is None else np.asarray(dq, float),
                    *self._arrays, self.T_ff, self.T_base_flange, self.T_base_frame, self.J,
                    self.M, self.Ctdq, self.g, dynamics)
