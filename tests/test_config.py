"""Config loading: defaults, overrides, and every kind of user error as one clear ConfigError."""

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from peghole_cli.config import Config, load_config, parse_override
from peghole_cli.errors import ConfigError


def write(tmp_path, text, name="c.yaml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_empty_file_is_the_default(tmp_path):
    assert load_config(write(tmp_path, "")) == Config()


def test_default_yaml_is_valid():
    cfg = load_config("configs/default.yaml")
    assert cfg.backend.kind == "mujoco" and cfg.scene.seed == 0


def test_overrides_are_typed_and_nested(tmp_path):
    cfg = load_config(write(tmp_path, "scene: {seed: 1}"),
                      ["scene.seed=7", "insert.K_p=[1,2,3,4,5,6]", "backend.kind=replay",
                       "backend.recording=x.mcap"])
    assert cfg.scene.seed == 7
    assert cfg.insert.K_p == (1, 2, 3, 4, 5, 6)
    assert cfg.backend.kind == "replay" and cfg.backend.recording == "x.mcap"


def test_discriminated_backend_rejects_fields_of_another_kind(tmp_path):
    with pytest.raises(ConfigError, match=r"backend\.robot_ip: unknown key"):
        load_config(write(tmp_path, "backend: {kind: mujoco, robot_ip: 1.2.3.4}"))


@pytest.mark.parametrize("text, needle", [
    ("bogus: 1", "bogus: unknown key"),
    ("scene: {seed: abc}", "scene.seed"),
    ("scene: {workpiece: {hole_diameter_m: -1}}", "scene.workpiece.hole_diameter_m"),
    ("backend: {kind: gazebo}", "backend"),
    ("- a\n- b", "top level must be a mapping"),
    ("scene: [1\n", "malformed YAML at line"),
    ("scene: {seed: 1", "malformed YAML"),
    ("insert: {K_p: [1, 2]}", "insert.K_p"),
])
def test_user_errors_name_the_file_and_key(tmp_path, text, needle):
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as exc:
        load_config(p)
    assert needle in str(exc.value)
    assert str(p) in str(exc.value)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.yaml")


def test_bad_override_value_names_the_key():
    with pytest.raises(ConfigError, match=r"scene\.seed.*notanumber"):
        load_config(None, ["scene.seed=notanumber"])


@pytest.mark.parametrize("ov", ["noequals", "=3", "a..b=1", "scene.seed.x=1"])
def test_malformed_overrides(ov):
    with pytest.raises(ConfigError):
        load_config(None, [ov])


@settings(max_examples=200, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.text(alphabet=st.characters(codec="utf-8"), max_size=200))
def test_arbitrary_text_never_escapes_as_anything_but_configerror(tmp_path, text):
    p = tmp_path / "fuzz.yaml"
    p.write_text(text, encoding="utf-8")
    try:
        cfg = load_config(p)
    except ConfigError as exc:
        assert str(p) in str(exc)
    else:
        assert isinstance(cfg, Config)


_values = st.one_of(st.none(), st.booleans(), st.integers(), st.floats(allow_nan=False),
                    st.text(max_size=10), st.lists(st.integers(), max_size=8))


@settings(max_examples=200)
@given(section=st.sampled_from(["scene", "camera", "insert", "scan", "backend", "robot"]),
       key=st.sampled_from(["seed", "fx_px", "K_p", "n_views", "kind", "q_home_rad", "xx"]),
       value=_values)
def test_arbitrary_values_validate_or_fail_cleanly(section, key, value):
    flow = yaml.safe_dump(value, default_flow_style=True).strip().removesuffix("...").strip()
    ov = f"{section}.{key}={flow}"
    try:
        load_config(None, [ov])
    except ConfigError as exc:
        assert section in str(exc) or "--set" in str(exc)


def test_parse_override_yaml_scalars():
    assert parse_override("a.b=3") == ("a.b", 3)
    assert parse_override("a.b=3.5") == ("a.b", 3.5)
    assert parse_override("a.b=best") == ("a.b", "best")
    assert parse_override("a.b=[1, 2]") == ("a.b", [1, 2])


def test_every_user_field_has_a_description():
    def walk(model, path):
        for name, field in model.model_fields.items():
            assert field.description, f"{path}{name} has no description"
            ann = field.annotation
            if isinstance(ann, type) and hasattr(ann, "model_fields"):
                walk(ann, f"{path}{name}.")

    walk(Config, "")
