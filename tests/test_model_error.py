"""The insertion under model error (issue 20, item 1): the plant's link masses and payload are not
the controller's.  Without the tare the observer's free-space estimate is the model error, which
passes the dead zone (the admittance yields to it and stops short of the seat) or fakes the
seat; with it the estimate is the contact alone.

The fast tests run the controller on the model-only plant (`tests.model_robot`) built from a
perturbed `PandaDynamics`; the seat is a stiff floor along the hole axis.  The MuJoCo test is
the issue's case (link masses 10 %, friction 30 %, +0.1 kg load, cell 0)."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from peghole_cli.config import Config, Perturbation
from peghole_cli.control.insertion import InsertionController, insertion_params
from peghole_cli.control.model import PandaModel
from peghole_cli.scene.robot_description import nominal_dynamics, panda_urdf, perturbed_dynamics
from peghole_cli.scene.tool import finger_half_opening_m, nominal_T_flange_pegtip
from peghole_cli.scene.world import perturb_mount
from tests.model_robot import ModelRobot

CFG = Config()
T_FP = nominal_T_flange_pegtip(CFG.scene.peg)
PEG_M = CFG.scene.peg.length_m
ABOVE_M = 0.02   # the tip starts this far above the hole
FLOOR_M = 0.0298  # the seat: a floor this deep along the hole axis
DELTA2_M = 0.033  # P2 3.2 mm below it: the admittance presses ≈ 3.5 N on it
FLOOR_K = 2.0e4  # its stiffness [N/m]


@pytest.fixture(scope="module")
def model():
    return PandaModel.from_config(CFG)


def _plant(load_kg: float, mass_scale: float = 1.0) -> PandaModel:
    """The plant: every link ``mass_scale`` times heavier, the payload ``load_kg`` off."""
    dyn = nominal_dynamics(CFG.robot)
    dyn = replace(dyn, mass_kg=dyn.mass_kg * mass_scale,
                  inertia_kgm2=dyn.inertia_kgm2 * mass_scale,
                  load_mass_kg=dyn.load_mass_kg + load_kg)
    return PandaModel(panda_urdf(dyn, finger_half_opening_m(CFG.scene.peg)), dyn)


def _hole(model: PandaModel, q0: np.ndarray) -> np.ndarray:
    T = model.fk(q0, T_FP)
    T_h = T @ np.diag([1.0, -1.0, -1.0, 1.0])  # a_h = -a_p
    T_h[:3, 3] = T[:3, 3] + ABOVE_M * T[:3, 2]
    return T_h


def _insert(model: PandaModel, plant: PandaModel, floor: bool = True, **update):
    """One insertion on ``plant`` with the controller's nominal ``model``; (controller, log,
    the true force along the hole axis per period, the true depth at the end)."""
    q0 = np.array(CFG.robot.q_home_rad)
    T_h = _hole(model, q0)
    a_h, o_h = T_h[:3, 2], T_h[:3, 3]

    def wrench(t, q):
        depth = float((o_h - plant.fk(q, T_FP)[:3, 3]) @ a_h)
        f = FLOOR_K * max(0.0, depth - FLOOR_M) if floor else 0.0
        return np.r_[f * a_h, 0.0, 0.0, 0.0]

    robot = ModelRobot(plant, q0, dynamic=True, wrench=wrench, T_flange_wrench=T_FP, substeps=5)
    cfg = CFG.insert.model_copy(update={"contact_speed_m_s": 0.0, "seat_speed_m_s": 0.0,
                                        "duration_s": 2.0, "hold_s": 0.8,
                                        "delta2_m": DELTA2_M, **update})
    ctl = InsertionController(insertion_params(cfg, model, T_FP, T_h, PEG_M))
    final = robot.control_joint_velocities(ctl)
    log = ctl.log()
    f_true = np.array([wrench(0.0, q)[:3] @ a_h for q in log["q_rad"]])
    depth = float((o_h - plant.fk(final.q, T_FP)[:3, 3]) @ a_h)
    return ctl, log, f_true, depth


def _observer_error(log, f_true) -> tuple[float, float]:
    """The filtered estimate's error along the hole axis [N]: RMS in free space (after the tare's
    first samples, before the floor) and at rest on the floor (the last 0.2 s).  The impact
    between them is left out: it is the same on the nominal plant (the 20 Hz low-pass lags a
    stiff floor's spike)."""
    err = log["h_filtered"][:, 2] - f_true
    t = log["t_s"]
    touch = int(np.argmax(f_true > 0.0)) if (f_true > 0.0).any() else len(t)
    free = err[(t > 0.2) & (np.arange(len(t)) < touch)]
    rest = err[t > t[-1] - 0.2]
    return float(np.sqrt(np.mean(free**2))), float(np.sqrt(np.mean(rest**2)))


@pytest.mark.parametrize("load_kg, mass_scale", [(-0.45, 1.0), (0.3, 1.1), (-0.3, 0.9)])
def test_the_tare_seats_the_peg_on_a_plant_that_is_not_the_model(model, load_kg, mass_scale):
    ctl, log, f_true, depth = _insert(model, _plant(load_kg, mass_scale))
    assert not ctl.reflex
    assert ctl.seated
    assert depth >= PEG_M - CFG.insert.seat_tolerance_m
    # the tared estimate is the floor's force alone, in free space and at rest on the floor
    free, rest = _observer_error(log, f_true)
    assert free < 0.3 and rest < 0.3
    assert f_true.max() < 20.0
    # the tare saw the model error over the whole free descent: a line of many samples
    assert ctl.tare_stats[0] > 500 and not ctl.tare_frozen


@pytest.mark.parametrize("load_kg", [-0.45, 0.45])
def test_without_the_tare_the_model_error_stops_the_insertion_short(model, load_kg):
    """The issue's failure: the untared estimate is the payload error, 4.4 N, above the 3 N dead
    zone.  The admittance yields to it: a lighter plant than modelled stops the peg above the
    seat (the reference creeps, 6 s, so the admittance has the time to yield); a heavier one
    pushes the peg onto the floor until the floor's force less the bias makes the seat's 3 N
    (1.9 N more than with the tare at the end, 7.1 N).  With the tare both seat."""
    end = {}
    for tare in (True, False):
        ctl, log, f_true, depth = _insert(model, _plant(load_kg), tare=tare, duration_s=6.0)
        free, rest = _observer_error(log, f_true)
        end[tare] = f_true[-1]
        if tare:
            assert ctl.seated and free < 0.3 and rest < 0.3
        elif load_kg < 0:
            assert free > 3.0 and not ctl.seated and depth < FLOOR_M - 0.001
        else:  # the bias, not the floor, pushes: more force on the floor than with the tare
            assert free > 3.0 and rest > 3.0 and end[False] > end[True] + 1.5


def test_a_model_error_cannot_fake_the_seat(model):
    """No floor: the peg goes to P2 in free space.  The seat needs depth AND the surface pushing
    back along the axis, on the tared estimate: nothing is felt, nothing is seated."""
    ctl, log, _, depth = _insert(model, _plant(-0.3, 1.1), floor=False)
    assert not ctl.seated and not ctl.reflex
    assert depth > FLOOR_M
    assert np.abs(log["h_filtered"][300:, :3]).max() < 1.0


def test_a_model_error_beyond_the_bound_stops_at_P1_with_one_line(model):
    """3 kg more than modelled (~30 N > tare_max_force_N): refuse to insert under force control."""
    ctl, log, _, depth = _insert(model, _plant(3.0))
    assert ctl.reflex.startswith("tare: the estimated wrench in free space is")
    assert "\n" not in ctl.reflex
    assert depth < 0.0  # never left the free space above the hole
    assert not ctl.seated


def test_perturbation_draws_are_bounded_and_in_a_fixed_order():
    dyn = nominal_dynamics(CFG.robot)
    u = Perturbation(enabled=True, distribution="uniform", link_mass_rel=0.1, friction_rel=0.3,
                     load_mass_spread_kg=0.2)
    loads, masses, frictions = [], [], []
    for seed in range(200):
        d = perturbed_dynamics(dyn, u, np.random.default_rng(seed))
        loads.append(d.load_mass_kg - dyn.load_mass_kg)
        masses.append(d.mass_kg / dyn.mass_kg)
        frictions.append(d.phi1_Nm / dyn.phi1_Nm)
    loads_a, masses_a, frictions_a = np.array(loads), np.array(masses), np.array(frictions)
    assert np.abs(loads_a).max() <= 0.2 and np.abs(loads_a).max() > 0.18
    assert np.abs(masses_a - 1).max() <= 0.1 and np.abs(masses_a - 1).max() > 0.09
    assert np.abs(frictions_a - 1).max() <= 0.3 and np.abs(frictions_a - 1).max() > 0.27
    # without a load spread the draws are those of the normal perturbation before the spread
    # existed: 7 masses then 7 frictions, and the camera mount's after them
    n = Perturbation(enabled=True, link_mass_rel=0.1, friction_rel=0.3)
    rng = np.random.default_rng(7)
    d = perturbed_dynamics(dyn, n, rng)
    ref = np.random.default_rng(7)
    np.testing.assert_array_equal(d.mass_kg, dyn.mass_kg * np.clip(
        1 + 0.1 * ref.standard_normal(7), 0.5, 1.5))
    np.testing.assert_array_equal(d.phi1_Nm, dyn.phi1_Nm * np.clip(
        1 + 0.3 * ref.standard_normal(7), 0.0, 2.0))
    assert d.load_mass_kg == dyn.load_mass_kg
    # the camera mount: uniform within its bounds per axis
    um = Perturbation(enabled=True, distribution="uniform", camera_mount_mm=2.0,
                      camera_mount_deg=1.0)
    for seed in range(50):
        T = perturb_mount(np.eye(4), um, np.random.default_rng(seed))
        assert np.abs(T[:3, 3]).max() <= 2e-3
        angle = np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1)))
        assert angle <= np.sqrt(3) + 1e-9


def _mujoco_issue_case(tmp_path, tare: bool) -> dict:
    from backends.mujoco.backend import MujocoBackend
    from peghole_cli.config import load_config
    from peghole_cli.stages import approach, insert
    from peghole_cli.stages.context import Progress, StageContext

    cfg = load_config(None, ["backend.kind=mujoco", "backend.perturbation.enabled=true",
                             "backend.perturbation.link_mass_rel=0.1",
                             "backend.perturbation.friction_rel=0.3",
                             "backend.perturbation.load_mass_kg=0.1",
                             "scene.seed=0", "scene.cell_seed=0", f"insert.tare={tare}"])
    b = MujocoBackend(cfg)
    try:
        gt = b.ground_truth()
        (tmp_path / "localize").mkdir()
        holes = [{"index": i, "p_base_m": h.T_base_hole[:3, 3].tolist(),
                  "a_base": h.T_base_hole[:3, 2].tolist(), "T_base_hole": h.T_base_hole.tolist(),
                  "uncertainty_mm": 0.0} for i, h in enumerate(gt.holes)]
        (tmp_path / "localize" / "holes.json").write_text(json.dumps({"target": 0,
                                                                      "holes": holes}))
        inputs = {"localize": tmp_path / "localize", "approach": tmp_path / "approach"}

        def ctx(name):
            (tmp_path / name).mkdir(exist_ok=True)
            return StageContext(name, cfg, tmp_path / name, inputs, lambda: b,
                                Progress(quiet=True))

        assert approach.run(ctx("approach"))["converged"]
        return insert.run(ctx("insert"))
    finally:
        b.close()


@pytest.mark.slow
@pytest.mark.parametrize("tare", [True, False])
def test_mujoco_issue_case_seats_only_with_the_tare(tmp_path, tare):
    pytest.importorskip("mujoco")
    m = _mujoco_issue_case(tmp_path, tare)
    if tare:
        assert m["success"], m
        assert m["observer_rms_error_N"] <= 1.0
        assert m["max_force_N"] <= 5.0
        assert m["tare_force_N"] > 2.0  # the model error it took out
    else:  # as in the issue: ~4 N of model error, 4.2 N RMS, stops short
        assert not m["success"]
        assert m["observer_rms_error_N"] > 3.0
