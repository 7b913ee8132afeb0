"""The compiled model terms (`chain`) against pinocchio; the compiled eigen-decomposition and
null-space projector against numpy's LAPACK."""

from __future__ import annotations

import numpy as np
import pytest

from peghole_cli.config import Config
from peghole_cli.control.chain import SerialChain, chain_terms
from peghole_cli.control.model import PandaModel
from peghole_cli.scene.tool import nominal_T_flange_pegtip

CFG = Config()
T_FP = nominal_T_flange_pegtip(CFG.scene.peg)


@pytest.fixture(scope="module")
def model():
    return PandaModel.from_config(CFG)


def test_chain_terms_equal_pinocchio(model):
    chain = SerialChain.from_pinocchio(model.model, model.flange_id)
    rng = np.random.default_rng(7)
    Tf, Tp, J, M, Ctdq, g = np.eye(4), np.eye(4), np.zeros((6, 7)), np.zeros((7, 7)), \
        np.zeros(7), np.zeros(7)
    for _ in range(20):
        q = rng.uniform(model.q_min_rad, model.q_max_rad)
        dq = rng.normal(size=7) * 2.0
        chain_terms(q, dq, *chain.arrays(), T_FP, Tf, Tp, J, M, Ctdq, g, True)
        np.testing.assert_allclose(Tf, model.fk_flange(q), atol=1e-13)
        np.testing.assert_allclose(Tp, model.fk(q, T_FP), atol=1e-13)
        np.testing.assert_allclose(J, model.jacobian(q, T_FP), atol=1e-13)
        np.testing.assert_allclose(M, model.mass_matrix(q), atol=1e-12)
        np.testing.assert_allclose(g, model.gravity(q), atol=1e-11)
        C = model.coriolis_matrix(q, dq)
        np.testing.assert_allclose(Ctdq, C.T @ dq, atol=1e-12)
        # and C dq is the inverse dynamics' velocity term, so the pair is consistent
        np.testing.assert_allclose(C @ dq + g, model.inverse_dynamics(q, dq, np.zeros(7)),
                                   atol=1e-11)


def test_chain_rejects_a_model_that_is_not_a_revolute_serial_chain():
    import pinocchio as pin

    m = pin.Model()
    j = m.addJoint(0, pin.JointModelPX(), pin.SE3.Identity(), "slider")
    m.appendBodyToJoint(j, pin.Inertia.Random(), pin.SE3.Identity())
    f = m.addFrame(pin.Frame("tip", j, 0, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
    with pytest.raises(ValueError, match="not a revolute"):
        SerialChain.from_pinocchio(m, f)


def test_sym_eig_and_null_projector():
    from peghole_cli.control._kernels import null_projector, sym_eig

    rng = np.random.default_rng(2)
    for n in (3, 4, 6):
        A = rng.normal(size=(n, n))
        A = A + A.T
        w, V = sym_eig(A)
        np.testing.assert_allclose(np.sort(w), np.linalg.eigvalsh(A), atol=1e-12)
        np.testing.assert_allclose(V @ np.diag(w) @ V.T, A, atol=1e-12)
    J = rng.normal(size=(4, 7))
    J[0] *= 1e-8  # a nearly vanishing row (the aligned primary task): dropped as by pinv
    for rc in (1e-6, 1e-10):
        np.testing.assert_allclose(null_projector(J, rc),
                                   np.eye(7) - np.linalg.pinv(J, rcond=rc) @ J, atol=1e-8)
