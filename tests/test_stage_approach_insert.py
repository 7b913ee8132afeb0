"""Stages approach and insert on the MuJoCo backend, with holes.json made from ground truth.

(Tests only: the pipeline's holes.json comes from the localize stage.)
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from peghole_cli.control.target import parse_holes
from peghole_cli.errors import InputError
from peghole_cli.geometry import frame_from_axis
from peghole_cli.stages.context import Progress, StageContext

pytest.importorskip("mujoco")


def holes_doc(gt, target: int, lateral_error_m: float = 0.0) -> dict:
    holes = []
    for i, h in enumerate(gt.holes):
        T = h.T_base_hole.copy()
        T[:3, 3] += lateral_error_m * T[:3, 0]
        holes.append({"index": i, "p_base_m": T[:3, 3].tolist(), "a_base": T[:3, 2].tolist(),
                      "T_base_hole": T.tolist(), "uncertainty_mm": 0.0})
    return {"target": target, "holes": holes}


def test_parse_holes_builds_a_frame_and_rejects_bad_input():
    a = np.array([0.2, -0.1, 0.97])
    a /= np.linalg.norm(a)
    doc = {"target": 1, "holes": [{"index": 0, "p_base_m": [0, 0, 0], "a_base": [0, 0, 1]},
                                  {"index": 1, "p_base_m": [0.5, 0.1, 0.05], "a_base": a.tolist()}]}
    target, T, T_fp = parse_holes(doc)
    assert target == 1 and T_fp is None
    np.testing.assert_allclose(T[:3, 2], a, atol=1e-12)
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(T[:3, :3]), 1.0, atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [0.5, 0.1, 0.05])
    np.testing.assert_allclose(frame_from_axis(np.zeros(3), np.array([1.0, 0, 0]))[:3, 2],
                               [1, 0, 0])
    bads: list[dict] = [{"holes": []}, {"target": 3, "holes": doc["holes"]},
                        {"holes": [{"index": 0, "p_base_m": [0, 0], "a_base": [0, 0, 1]}]}]
    for bad in bads:
        with pytest.raises(InputError):
            parse_holes(bad)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from backends.mujoco.backend import MujocoBackend
    from tests.backend_contract import contract_config

    cfg = contract_config(3)
    b = MujocoBackend(cfg)
    root = tmp_path_factory.mktemp("run")
    (root / "localize").mkdir()
    (root / "localize" / "holes.json").write_text(json.dumps(holes_doc(b.ground_truth(), 0)))
    yield cfg, b, root
    b.close()


def make_ctx(name, cfg, backend, root):
    out = root / name
    out.mkdir(exist_ok=True)
    inputs = {"localize": root / "localize", "approach": root / "approach"}
    return StageContext(name, cfg, out, inputs, lambda: backend, Progress(quiet=True))


@pytest.mark.slow
def test_approach_then_insert_with_true_hole_frames(world):
    from peghole_cli.stages import approach, insert

    cfg, b, root = world
    m_app = approach.run(make_ctx("approach", cfg, b, root))
    assert m_app["converged"]
    assert m_app["alignment_error_sq"] < 1e-6
    assert m_app["position_error_mm"] < 0.02
    assert m_app["alignment_error_sq_true"] < 1e-6 and m_app["position_error_mm_true"] < 0.02
    m = insert.run(make_ctx("insert", cfg, b, root))
    assert m["success"], m
    assert not m["moved_to_P1_first"]
    assert m["insertion_depth_mm"] >= cfg.scene.peg.length_m * 1e3 - 0.5
    assert m["lateral_error_mm"] < 0.1
    assert m["max_force_N"] <= 20.0
    assert m["max_tool_force_N"] <= 30.0
    assert m["observer_rms_error_N"] < 2.0
    for f in ("log.npz", "fig7_wrench.png", "fig8_admittance_error.png", "fig9_alignment.png"):
        assert (root / "insert" / f).stat().st_size > 1000
    with np.load(root / "insert" / "log.npz") as log:
        assert log["h_hat"].shape == (len(log["t_s"]), 6)
        assert "step_us" not in log.files  # no wall-clock values in outputs (replay rule)


@pytest.mark.slow
def test_insert_moves_to_P1_first_when_started_elsewhere(world, tmp_path):
    """A resumed run: the robot is at home, not at P1; insert gets there before inserting."""
    from backends.mujoco.backend import MujocoBackend
    from peghole_cli.stages import insert

    cfg, _, root = world
    if not (root / "approach" / "result.json").exists():
        pytest.skip("needs the approach of the previous test")
    shutil.copytree(root / "localize", tmp_path / "localize")
    shutil.copytree(root / "approach", tmp_path / "approach")
    b = MujocoBackend(cfg)
    try:
        m = insert.run(make_ctx("insert", cfg, b, tmp_path))
    finally:
        b.close()
    assert m["moved_to_P1_first"]
    assert m["success"], m


@pytest.mark.slow
def test_rigid_insertion_with_1mm_error_fails_where_admittance_succeeds(world):
    """Same 1 mm lateral error of the hole frame: pure position control (x_r = x_d) jams or
    trips a reflex; the admittance lets the chamfer guide the peg in."""
    from backends.mujoco.backend import MujocoBackend
    from peghole_cli.control.approach import run_approach
    from peghole_cli.control.insertion import InsertionController, insertion_params
    from peghole_cli.control.model import PandaModel
    from peghole_cli.interfaces import ControlException

    cfg, _, _ = world
    model = PandaModel.from_config(cfg)
    out = {}
    for mode in ("rigid", "admittance"):
        b = MujocoBackend(cfg)
        gt = b.ground_truth()
        T_h = gt.holes[0].T_base_hole.copy()
        T_h[:3, 3] += 0.001 * T_h[:3, 0]
        res, _ = run_approach(b.robot, model, gt.T_flange_pegtip, T_h, cfg.approach)
        assert res.converged
        ctl = InsertionController(insertion_params(cfg.insert, model, gt.T_flange_pegtip, T_h,
                                                   cfg.scene.peg.length_m,
                                                   admittance=(mode == "admittance")))
        reflex = ""
        try:
            b.robot.control_joint_velocities(ctl)
        except ControlException as exc:
            reflex = exc.reason
        reflex = reflex or ctl.reflex
        T_true = gt.holes[0].T_base_hole
        depth = -(b.T_base_pegtip()[:3, 3] - T_true[:3, 3]) @ T_true[:3, 2]
        out[mode] = (reflex, depth)
        b.close()
    rigid_reflex, rigid_depth = out["rigid"]
    adm_reflex, adm_depth = out["admittance"]
    assert rigid_reflex or rigid_depth < 0.002, out
    assert not adm_reflex and adm_depth >= cfg.scene.peg.length_m - 5e-4, out


@pytest.mark.slow
def test_insert_with_0p2mm_lateral_error_keeps_the_true_peg_force_under_20N(world, tmp_path):
    """A 0.2 mm error of the hole frame (twice the 0.1 mm radial clearance): the peg meets the
    rim, and the TRUE contact force on it (simulator) must stay <= 20 N while it goes in."""
    from backends.mujoco.backend import MujocoBackend
    from peghole_cli.stages import approach, insert

    cfg, _, _ = world
    b = MujocoBackend(cfg)
    try:
        (tmp_path / "localize").mkdir()
        doc = holes_doc(b.ground_truth(), 0, lateral_error_m=0.0002)
        (tmp_path / "localize" / "holes.json").write_text(json.dumps(doc))
        assert approach.run(make_ctx("approach", cfg, b, tmp_path))["converged"]
        m = insert.run(make_ctx("insert", cfg, b, tmp_path))
    finally:
        b.close()
    assert m["success"], m
    assert m["max_force_N"] <= 20.0, m


def test_metrics_judge_against_the_true_hole_nearest_the_target_not_the_same_index():
    """A spurious estimated hole shifts the estimated numbering: estimated hole 2 may be true
    hole 1.  The ground-truth metrics take the true hole nearest the estimate."""
    from types import SimpleNamespace as NS

    from peghole_cli.control.evaluation import matching_true_hole

    def frame(x):
        T = np.eye(4)
        T[0, 3] = x
        return T

    gt = NS(holes=[NS(T_base_hole=frame(x)) for x in (0.40, 0.45, 0.50, 0.55)])
    est = frame(0.4502)
    assert matching_true_hole(gt, est)[0, 3] == 0.45  # type: ignore[arg-type]  # duck-typed
