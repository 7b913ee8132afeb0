"""Inserting into a named hole, or into every hole in turn (#22): target selection by the
holes' ids, the precision check before each insertion, and the per-hole metrics.

The MuJoCo tests give the stages a holes.json made from ground truth (as
`test_stage_approach_insert` does), with ids that differ from the list order so that ordering
and selection by id are exercised."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from peghole_cli.config import Config, PegConfig
from peghole_cli.control.target import Target, load_targets, refusal, requested_holes
from peghole_cli.errors import InputError
from peghole_cli.stages.context import Progress, StageContext

IDS = (2, 0, 3, 1)
"""The id of holes.json entry i (the workpiece model's numbering, not the detection order)."""


def doc_of(T_holes: list[np.ndarray], sigmas: list[float | None] | None = None,
           ids=IDS, target: int = 0) -> dict:
    holes = []
    for i, T in enumerate(T_holes):
        h = {"index": i, "id": ids[i], "p_base_m": T[:3, 3].tolist(),
             "a_base": T[:3, 2].tolist(), "T_base_hole": T.tolist(), "uncertainty_mm": 0.01}
        if sigmas is not None and sigmas[i] is not None:
            h["sigma_lateral_mm"] = sigmas[i]
        holes.append(h)
    return {"target": target, "holes": holes}


def frames(n: int = 4) -> list[np.ndarray]:
    out = []
    for i in range(n):
        T = np.eye(4)
        T[:3, 3] = [0.4 + 0.05 * i, 0.0, 0.05]
        out.append(T)
    return out


# ------------------------------------------------------------------------------- selection


def test_requested_holes_best_by_id_and_all_in_id_order():
    doc = doc_of(frames(), target=2)
    assert [h["index"] for h in requested_holes(doc, "best")] == [2]
    assert [h["index"] for h in requested_holes(doc, 3)] == [2]  # id 3 is entry 2
    assert [h["index"] for h in requested_holes(doc, 0)] == [1]
    assert [h["id"] for h in requested_holes(doc, "all")] == [0, 1, 2, 3]
    with pytest.raises(InputError, match=r"target_hole=7: holes.json has holes \[0, 1, 2, 3\]"):
        requested_holes(doc, 7)
    dup = doc_of(frames(), ids=(1, 1, 2, 3))
    with pytest.raises(InputError, match="not unique"):
        requested_holes(dup, "all")


def test_ids_fall_back_to_the_index_when_localize_gives_none():
    doc = doc_of(frames())
    for h in doc["holes"]:
        del h["id"]
    assert [h["index"] for h in requested_holes(doc, "all")] == [0, 1, 2, 3]
    assert [h["index"] for h in requested_holes(doc, 3)] == [3]


def test_a_hole_that_is_no_model_hole_has_no_id_and_is_not_inserted_into():
    doc = doc_of(frames(), ids=(2, None, 0, 1))
    assert [h["index"] for h in requested_holes(doc, "all")] == [2, 3, 0]
    with pytest.raises(InputError, match=r"holes \[0, 1, 2\] only"):
        requested_holes(doc, 3)
    assert [h["index"] for h in requested_holes(doc, 1)] == [3]  # id 1, not index 1


def test_load_targets_reads_the_lateral_sigma_before_the_position_uncertainty(tmp_path):
    doc = doc_of(frames(), sigmas=[0.07, None, None, None])
    (tmp_path / "holes.json").write_text(json.dumps(doc))
    ts = load_targets(tmp_path, PegConfig(), "all")
    assert [t.hole_id for t in ts] == [0, 1, 2, 3]
    by_id = {t.hole_id: t for t in ts}
    assert by_id[2].sigma_lateral_mm == 0.07 and by_id[0].sigma_lateral_mm == 0.01
    np.testing.assert_allclose(by_id[3].T_base_hole[:3, 3], [0.5, 0.0, 0.05])
    doc["holes"][0]["sigma_lateral_mm"] = "wide"
    (tmp_path / "holes.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="sigma_lateral_mm must be a number"):
        load_targets(tmp_path, PegConfig(), "all")


def test_refusal_bound_is_a_fraction_of_the_radial_clearance():
    T = np.eye(4)

    def target(sigma):
        return Target(0, 5, T, T, sigma)

    # radial clearance (12.4 - 12.2) / 2 = 0.1 mm; half of it: 0.05 mm
    assert refusal(target(0.049), 0.0122, 0.0124, 0.5) == ""
    assert refusal(target(None), 0.0122, 0.0124, 0.5) == ""
    msg = refusal(target(0.051), 0.0122, 0.0124, 0.5)
    assert msg.startswith("lateral uncertainty 0.051 mm exceeds 0.050 mm"), msg
    assert "0.100 mm radial clearance" in msg
    assert refusal(target(0.051), 0.0122, 0.0124, 0.6) == ""
    assert "exceeds 0.025 mm" in refusal(target(0.03), 0.0122, 0.0123, 0.5)  # 0.05 mm clearance
    assert "no clearance" in refusal(target(0.0), 0.0122, 0.0122, 0.5)
    big = Target(0, 5, T, T, 0.06, diameter_m=0.0126)  # the hole's own diameter wins
    assert refusal(big, 0.0122, 0.0124, 0.5) == ""


def test_config_target_hole_takes_an_id_best_or_all():
    assert Config(localize={"target_hole": "all"}).localize.target_hole == "all"
    assert Config(localize={"target_hole": 3}).localize.target_hole == 3
    for bad in ("some", -1, 4):
        with pytest.raises(ValidationError, match="target_hole"):
            Config(localize={"target_hole": bad})
    with pytest.raises(ValidationError, match="max_uncertainty_fraction"):
        Config(insert={"max_uncertainty_fraction": 0.0})


def test_the_sweep_counts_seated_holes_across_trials():
    from peghole_cli.sweep.report import format_table, summarize, wilson
    from peghole_cli.sweep.trial import row_metrics

    ins = {"success": False, "holes_requested": 4, "holes_seated": 3, "max_force_N": 5.0}
    r = row_metrics({"insert": ins})
    assert (r["holes_requested"], r["holes_seated"]) == (4, 3)
    rows = [{"trial": i, "seed": i, "success": i != 1, "category": "" if i != 1 else "x",
             "reason": "", "run_dir": "", "holes_requested": 4, "holes_seated": 4 - (i == 1)}
            for i in range(3)]
    s = summarize(rows, [], {})
    assert (s["n_holes_seated"], s["n_holes_requested"]) == (11, 12)
    assert s["hole_success_rate_ci95"] == list(wilson(11, 12))
    assert "holes seated 11/12" in format_table(s)
    one = summarize([{**rows[0], "holes_requested": 1, "holes_seated": 1}], [], {})
    assert "holes seated" not in format_table(one)  # one hole per trial: the trial count says it


# ------------------------------------------------------------------------------- MuJoCo

def make_ctx(name: str, cfg: Config, backend, root: Path) -> StageContext:
    out = root / name
    out.mkdir(exist_ok=True)
    inputs = {"localize": root / "localize", "approach": root / "approach"}
    return StageContext(name, cfg, out, inputs, lambda: backend, Progress(quiet=True))


class Logged(Progress):
    def __init__(self):
        super().__init__(quiet=True)
        self.lines: list[str] = []

    def log(self, msg: str) -> None:
        self.lines.append(msg)


def run_stages(cfg: Config, root: Path, doc_from_gt, approach_first: bool = True):
    pytest.importorskip("mujoco")
    from backends.mujoco.backend import MujocoBackend
    from peghole_cli.stages import approach, insert

    b = MujocoBackend(cfg)
    try:
        gt = b.ground_truth()
        (root / "localize").mkdir(exist_ok=True)
        (root / "localize" / "holes.json").write_text(json.dumps(doc_from_gt(gt)))
        m_app = approach.run(make_ctx("approach", cfg, b, root)) if approach_first else {}
        progress = Logged()
        ctx = make_ctx("insert", cfg, b, root)
        ctx.progress = progress
        m = insert.run(ctx)
        T_tip = b.T_base_pegtip()
    finally:
        b.close()
    return gt, m_app, m, progress.lines, T_tip


def true_frames(gt) -> list[np.ndarray]:
    return [h.T_base_hole.copy() for h in gt.holes]


@pytest.mark.slow
def test_all_holes_in_turn_seats_every_hole(tmp_path):
    from tests.backend_contract import contract_config

    cfg = contract_config(3, localize={"target_hole": "all"})
    gt, m_app, m, lines, T_tip = run_stages(cfg, tmp_path, lambda gt: doc_of(true_frames(gt)))
    assert m_app["converged"]
    per = m["per_hole"]
    assert [r["hole_id"] for r in per] == [0, 1, 2, 3], per
    assert [r["index"] for r in per] == [1, 3, 0, 2]
    assert m["success"] and m["holes_seated"] == m["holes_requested"] == 4, per
    depth_min = cfg.scene.peg.length_m * 1e3 - 0.5
    for r in per:
        assert r["success"] and "reason" not in r, r
        assert r["insertion_depth_mm"] >= depth_min, r
        assert r["lateral_error_mm"] < 0.1, r
        assert r["max_force_N"] <= 20.0, r
        assert r["observer_rms_error_N"] < 2.0, r
        assert r["wall_s"] > 0.0 and r["duration_s"] > 1.0, r
    for r in per[:3]:  # drawn out before the next hole; the peg stays in the last one
        assert 0.0 <= r["withdrawal_max_force_N"] <= 20.0, r
    assert "withdrawal_max_force_N" not in per[3]
    # the scalars are the first requested hole's (id 0 = entry 1), and the peg ended in id 3
    assert m["insertion_depth_mm"] == per[0]["insertion_depth_mm"]
    last = gt.holes[2].T_base_hole
    d = T_tip[:3, 3] - last[:3, 3]
    assert -d @ last[:3, 2] >= depth_min * 1e-3
    assert sorted(p.name for p in (tmp_path / "insert").glob("log_hole*.npz")) == [
        "log_hole1.npz", "log_hole2.npz", "log_hole3.npz"]
    assert any(line.startswith("holes: 0 seated; 1 seated") for line in lines), lines


@pytest.mark.slow
def test_an_imprecise_hole_is_refused_and_the_next_one_inserted(tmp_path):
    """Two holes, all requested; the first (id 0) localized with a 0.2 mm sigma: refused with a
    message naming it, nothing touches it, the peg goes on to id 3 and seats; success false."""
    from tests.backend_contract import contract_config

    cfg = contract_config(3, localize={"target_hole": "all"})
    def doc(gt):
        T = true_frames(gt)
        return doc_of([T[0], T[1]], sigmas=[0.2, 0.01], ids=(0, 3))

    gt, _, m, lines, T_tip = run_stages(cfg, tmp_path, doc)
    T = true_frames(gt)
    per = m["per_hole"]
    assert [r["hole_id"] for r in per] == [0, 3]
    assert not m["success"] and m["holes_seated"] == 1
    refused, seated = per
    assert not refused["success"] and "insertion_depth_mm" not in refused
    assert refused["reason"].startswith("lateral uncertainty 0.200 mm exceeds 0.050 mm")
    assert refused["sigma_lateral_mm"] == 0.2
    assert m["refused"] == refused["reason"]
    assert m["failure"] == f"1 of 2 holes not seated: hole 0: {refused['reason']}"
    assert any(line.startswith("refusing hole 0: lateral uncertainty 0.200 mm")
               for line in lines), lines
    assert seated["success"], seated
    assert seated["lateral_error_mm"] < 0.1
    d = T_tip[:3, 3] - T[1][:3, 3]
    assert -d @ T[1][:3, 2] >= cfg.scene.peg.length_m - 5e-4
    res = json.loads((tmp_path / "insert" / "result.json").read_text())
    assert [h["hole_id"] for h in res["per_hole"]] == [0, 3] and not res["success"]


@pytest.mark.slow
def test_a_named_refused_hole_fails_the_task_without_moving(tmp_path):
    """``target_hole: N`` on a hole above the bound: refused, success false (exit 1), and the
    robot never moved (no approach, no insertion)."""
    from tests.backend_contract import contract_config

    cfg = contract_config(3, localize={"target_hole": 3})
    (tmp_path / "approach").mkdir()
    (tmp_path / "approach" / "result.json").write_text("{}")
    gt, _, m, _, _ = run_stages(cfg, tmp_path, lambda gt: doc_of(
        true_frames(gt), sigmas=[0.01, 0.01, 0.08, 0.01]), approach_first=False)
    assert not m["success"] and m["holes_requested"] == 1
    (r,) = m["per_hole"]
    assert r["hole_id"] == 3 and r["index"] == 2 and "exceeds 0.050 mm" in r["reason"]
    assert "duration_s" not in r
