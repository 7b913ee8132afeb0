"""Stage-runner semantics on two test stages: keys, skip, rerun, --force/--from/--only, atomic
writes."""

import json

import pytest

from peghole_cli.config import load_config
from peghole_cli.errors import StageInputMissing, StageNotImplemented
from peghole_cli.pipeline.graph import StageSpec
from peghole_cli.pipeline.runner import Runner, read_manifest
from peghole_cli.stages.context import Progress
from tests.fake_stages import first, second

STAGES = (
    StageSpec("detect", (), ("detect",), False, module="tests.fake_stages.first"),
    StageSpec("reconstruct", ("detect",), ("reconstruct",), False,
              module="tests.fake_stages.second"),
)
BOTH = ("detect", "reconstruct")


@pytest.fixture(autouse=True)
def _reset():
    first.RUNS.clear()
    second.RUNS.clear()


def runner(tmp_path, *overrides):
    cfg = load_config(None, list(overrides))
    return Runner(cfg, tmp_path / "run", stages=STAGES, progress=Progress(quiet=True))


def runs():
    return first.RUNS + second.RUNS


def test_first_run_runs_everything_and_writes_manifests(tmp_path):
    r = runner(tmp_path).run(BOTH)
    assert [o.action for o in r.outcomes] == ["ran", "ran"]
    m = read_manifest(tmp_path / "run" / "reconstruct")
    assert m["stage"] == "reconstruct"
    assert set(m["outputs"]) == {"double.json"}
    assert m["inputs"] == {"detect": read_manifest(tmp_path / "run" / "detect")["key"]}
    assert m["metrics"]["double"] == pytest.approx(1.0)
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["stages"]["detect"] == {"value": 0.5}


def test_unchanged_stages_are_skipped(tmp_path):
    runner(tmp_path).run(BOTH)
    first.RUNS.clear(), second.RUNS.clear()
    r = runner(tmp_path).run(BOTH)
    assert [o.action for o in r.outcomes] == ["skipped", "skipped"]
    assert runs() == []


def test_own_section_change_reruns_only_downstream_of_it(tmp_path):
    runner(tmp_path).run(BOTH)
    first.RUNS.clear(), second.RUNS.clear()
    r = runner(tmp_path, "reconstruct.min_zncc=0.8").run(BOTH)
    assert [o.action for o in r.outcomes] == ["skipped", "ran"]


def test_input_change_reruns_consumer(tmp_path):
    runner(tmp_path).run(BOTH)
    first.RUNS.clear(), second.RUNS.clear()
    runner(tmp_path, "detect.score_threshold=0.7").run(BOTH)
    assert runs() == ["first", "second"]
    out = json.loads((tmp_path / "run" / "reconstruct" / "double.json").read_text())
    assert out["double"] == pytest.approx(1.4)


def test_new_outputs_of_an_input_invalidate_its_consumer(tmp_path, monkeypatch):
    runner(tmp_path).run(BOTH)
    monkeypatch.setenv("FAKE_STAGE_NONDETERMINISTIC", "1")
    runner(tmp_path).run(BOTH, only="detect")  # same key, different outputs
    first.RUNS.clear(), second.RUNS.clear()
    r = runner(tmp_path).run(BOTH)
    assert [o.action for o in r.outcomes] == ["skipped", "ran"]


def test_identical_outputs_of_a_rerun_input_keep_the_consumer(tmp_path):
    runner(tmp_path).run(BOTH)
    runner(tmp_path).run(BOTH, only="detect")  # deterministic: same outputs again
    first.RUNS.clear(), second.RUNS.clear()
    runner(tmp_path).run(BOTH)
    assert runs() == []


def test_tampered_output_is_not_current(tmp_path):
    runner(tmp_path).run(BOTH)
    (tmp_path / "run" / "reconstruct" / "double.json").write_text("{}")
    first.RUNS.clear(), second.RUNS.clear()
    runner(tmp_path).run(BOTH)
    assert runs() == ["second"]


def test_force_from_only(tmp_path):
    runner(tmp_path).run(BOTH)
    first.RUNS.clear(), second.RUNS.clear()
    runner(tmp_path).run(BOTH, force=True)
    assert runs() == ["first", "second"]
    first.RUNS.clear(), second.RUNS.clear()
    runner(tmp_path).run(BOTH, from_stage="reconstruct")
    assert runs() == ["second"]
    first.RUNS.clear(), second.RUNS.clear()
    runner(tmp_path).run(BOTH, only="detect")
    assert runs() == ["first"]


def test_only_needs_current_inputs(tmp_path):
    with pytest.raises(StageInputMissing, match="detect"):
        runner(tmp_path).run(BOTH, only="reconstruct")
    assert runs() == []


def test_verb_adds_out_of_date_upstream(tmp_path):
    r = runner(tmp_path).run(("reconstruct",))
    assert [o.name for o in r.outcomes] == ["detect", "reconstruct"]


def test_interrupted_stage_is_not_taken_as_complete(tmp_path, monkeypatch):
    runner(tmp_path).run(BOTH)
    monkeypatch.setenv("FAKE_STAGE_INTERRUPT", "first")
    with pytest.raises(KeyboardInterrupt):
        runner(tmp_path, "detect.score_threshold=0.6").run(BOTH)
    run_dir = tmp_path / "run"
    assert not list(run_dir.glob(".tmp-*")), "the half-written output must not be left behind"
    assert not (run_dir / "detect" / "half.txt").exists()
    monkeypatch.delenv("FAKE_STAGE_INTERRUPT")
    first.RUNS.clear(), second.RUNS.clear()
    runner(tmp_path, "detect.score_threshold=0.6").run(BOTH)
    assert runs() == ["first", "second"]
    assert read_manifest(run_dir / "detect")["metrics"]["value"] == pytest.approx(0.6)


def test_crash_leftovers_are_cleaned(tmp_path):
    run_dir = tmp_path / "run"
    (run_dir / ".tmp-detect").mkdir(parents=True)
    (run_dir / ".tmp-detect" / "value.json").write_text("{}")  # as a killed process leaves it
    r = runner(tmp_path).run(BOTH)
    assert [o.action for o in r.outcomes] == ["ran", "ran"]
    assert not (run_dir / ".tmp-detect").exists()


def test_task_failure_is_reported(tmp_path):
    r = runner(tmp_path, "detect.score_threshold=0.95").run(BOTH)
    assert r.task_failed and not r.success


def test_missing_stage_module_is_a_clear_error(tmp_path):
    stages = (StageSpec("detect", (), ("detect",), False, module="tests.fake_stages.nope"),)
    r = Runner(load_config(None), tmp_path / "run", stages=stages, progress=Progress(quiet=True))
    with pytest.raises(StageNotImplemented, match="not implemented"):
        r.run(("detect",))
