"""Property: whatever config file and ``--set`` strings a user gives, `peghole config show` and
`peghole run --dry-run` end with exit 0, 1 or 2 -- never an exception -- and a bad input is one
bounded line naming what is wrong; a dry run writes nothing."""

from __future__ import annotations

import contextlib
import io
import tempfile
import typing
from pathlib import Path

import yaml
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel

from backends.mujoco.config import MujocoBackendConfig
from peghole_cli.cli import main
from peghole_cli.config import Config


def _leaf_paths(model: type[BaseModel], prefix: str = "") -> list[str]:
    out = []
    for name, field in model.model_fields.items():
        ann = field.annotation
        if name == "backend":
            out += [f"{prefix}backend.{n}" for n in MujocoBackendConfig.model_fields]
            out += [f"{prefix}backend.recording", f"{prefix}backend.driver"]
        elif isinstance(ann, type) and issubclass(ann, BaseModel):
            out += _leaf_paths(ann, f"{prefix}{name}.")
        else:
            out.append(f"{prefix}{name}")
        del ann
    return out


PATHS = _leaf_paths(Config)
WORDS = ["best", "mujoco", "pybullet", "replay", "libfranka_stub", "builtin", "quadric", "egl",
         "", "nope", "1e999", "-0", "0x10", "~", "null"]

scalars = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-1e3, max_value=1e3),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.integers(min_value=-3, max_value=40),
    st.booleans(), st.none(), st.sampled_from(WORDS),
    st.text(max_size=12),
)
values = st.one_of(scalars, st.lists(scalars, max_size=8),
                   st.dictionaries(st.sampled_from(["a", "kind", "x"]), scalars, max_size=2))


def _flat(d: dict, prefix: str = "") -> dict[str, typing.Any]:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


DEFAULTS = _flat(Config().model_dump(mode="json"))


def _near(default, factor: float, shift: int):
    """A value of the default's type near it (so that many generated configs are valid)."""
    if isinstance(default, bool):
        return bool(shift % 2) if shift else default
    if isinstance(default, int):
        return default + shift
    if isinstance(default, float):
        return default * factor
    if isinstance(default, list):
        return [_near(x, factor, 0) for x in default]
    return default


near_default = st.tuples(st.sampled_from(sorted(DEFAULTS)), st.floats(0.5, 1.5),
                         st.integers(-2, 2)).map(
    lambda t: (t[0], _near(DEFAULTS[t[0]], t[1], t[2])))


def _nest(pairs: list[tuple[str, typing.Any]]) -> dict:
    root: dict = {}
    for path, value in pairs:
        node = root
        parts = path.split(".")
        for p in parts[:-1]:
            child = node.setdefault(p, {})
            if not isinstance(child, dict):
                break
            node = child
        else:
            node[parts[-1]] = value
    return root


def _flow(value) -> str:
    return yaml.safe_dump(value, default_flow_style=True,
                          width=10_000).strip().removesuffix("...").strip()


config_texts = st.one_of(
    st.lists(near_default, max_size=6).map(lambda p: yaml.safe_dump(_nest(p))),
    st.lists(st.tuples(st.sampled_from(PATHS), values),
             max_size=6).map(lambda p: yaml.safe_dump(_nest(p))),
    st.text(max_size=300),  # anything at all
    st.lists(st.tuples(st.sampled_from(PATHS), values), max_size=4).map(
        lambda p: yaml.safe_dump(_nest(p))).flatmap(
        lambda t: st.tuples(st.just(t), st.text(max_size=40), st.integers(0, max(len(t), 1))).map(
            lambda x: x[0][: x[2]] + x[1] + x[0][x[2]:])),  # a valid file, damaged
)
override_strings = st.one_of(
    near_default.map(lambda kv: f"{kv[0]}={_flow(kv[1])}"),
    st.tuples(st.sampled_from(PATHS), values).map(lambda kv: f"{kv[0]}={_flow(kv[1])}"),
    st.tuples(st.sampled_from(PATHS), st.text(max_size=30)).map(lambda kv: f"{kv[0]}={kv[1]}"),
    st.text(max_size=40),
)


def _peghole(args: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(args)  # any exception escaping here fails the property
    return rc, out.getvalue(), err.getvalue()


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(text=config_texts, overrides=st.lists(override_strings, max_size=3),
       verb=st.sampled_from(["show", "dry-run"]))
def test_any_config_and_overrides_exit_0_1_or_2_without_traceback(text, overrides, verb):
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "c.yaml"
        cfg.write_text(text, encoding="utf-8", errors="surrogatepass")
        run_dir = Path(tmp) / "run"
        sets = [a for ov in overrides for a in ("--set", ov)]
        args = (["config", "show", "-c", str(cfg), *sets] if verb == "show" else
                ["run", "--dry-run", "-c", str(cfg), *sets, "--run-dir", str(run_dir)])
        rc, out, err = _peghole(args)
        event(f"{verb} exit {rc}")
        assert rc in (0, 1, 2), (rc, err[-2000:])
        assert "Traceback" not in err
        if rc == 2:
            lines = [ln for ln in err.splitlines() if ln.strip()]
            assert len(lines) == 1, err[-2000:]
            assert len(lines[0]) < 1500
        assert not run_dir.exists(), "a dry run writes nothing"


# ---------------------------------------------------------------------------- every number ranged

# robot.q_home_rad is checked against the Panda's joint range by a validator.  The hardware
# backend's libfranka settings (collision thresholds, impedance, load) belong to the real-Panda
# work and get their ranges there; listed here so that a new unranged number anywhere else fails.
RANGE_EXEMPT = {"robot.q_home_rad", "backend.joint_impedance_Nm_per_rad",
                "backend.lower_torque_thresholds_Nm", "backend.upper_torque_thresholds_Nm",
                "backend.lower_force_thresholds_N", "backend.upper_force_thresholds_N",
                "backend.load_com_m", "backend.load_inertia_kgm2"}


def _ranged(ann, meta) -> bool:
    import types

    import annotated_types as at

    origin = typing.get_origin(ann)
    if ann in (float, int):
        return (any(isinstance(m, (at.Ge, at.Gt)) for m in meta)
                and any(isinstance(m, (at.Le, at.Lt)) for m in meta))
    if origin is typing.Annotated:
        inner, *extra = typing.get_args(ann)
        return _ranged(inner, [*meta, *(m for e in extra for m in getattr(e, "metadata", [e]))])
    if origin is tuple:
        return all(_ranged(a, []) for a in typing.get_args(ann))
    if origin in (typing.Union, types.UnionType):
        return all(_ranged(a, meta) for a in typing.get_args(ann)
                   if a not in (type(None), str) and typing.get_origin(a) is not typing.Literal)
    return True


def _unranged(model: type[BaseModel], prefix: str = "") -> list[str]:
    from peghole_cli import config as C

    bad = []
    for name, field in model.model_fields.items():
        ann = field.annotation
        if name == "backend" and model is Config:
            kinds = [C.backend_model(k) for k in ("mujoco", "pybullet", "libfranka_stub", "replay")]
            for kind in kinds:
                bad += _unranged(kind, "backend.")
        elif isinstance(ann, type) and issubclass(ann, BaseModel):
            bad += _unranged(ann, f"{prefix}{name}.")
        elif not _ranged(ann, field.metadata) and f"{prefix}{name}" not in RANGE_EXEMPT:
            bad.append(f"{prefix}{name}")
    return bad


def test_every_number_in_the_config_has_a_physical_range():
    """Finite is not enough: a force limit of 1e30 N switches the reflex off as surely as inf."""
    assert _unranged(Config) == []
