"""Backend registry: lazy lookup, unknown names, missing extras, plugins, config models."""

import subprocess
import sys

import pytest

import backends
from peghole_cli import registry
from peghole_cli.config import BackendSection, load_config
from peghole_cli.errors import BackendUnavailable, ConfigError
from peghole_cli.registry import BackendEntry

BUILTIN_KINDS = ("mujoco", "pybullet", "libfranka_stub", "replay")


def test_builtin_names():
    assert set(BUILTIN_KINDS) <= set(registry.registry())
    assert backends.registry() == registry.registry()  # the package re-exports the registry


def test_unknown_name_lists_valid_ones():
    with pytest.raises(BackendUnavailable) as exc:
        registry.backend_class("gazebo")
    msg = str(exc.value)
    assert "gazebo" in msg
    for name in BUILTIN_KINDS:
        assert name in msg


def test_missing_dependency_names_the_extra(monkeypatch):
    entry = BackendEntry("fancy", "fancy_mod:Fancy", "fancy", ("no_such_module_xyz",), "test")
    monkeypatch.setitem(registry.BUILTIN, "fancy", entry)
    with pytest.raises(BackendUnavailable, match=r"no_such_module_xyz.*peghole\[fancy\]"):
        registry.backend_class("fancy")


def test_registered_but_absent_module(monkeypatch):
    entry = BackendEntry("ghost", "backends.ghost.backend:Ghost", None, (), "test")
    monkeypatch.setitem(registry.BUILTIN, "ghost", entry)
    with pytest.raises(BackendUnavailable, match="not implemented"):
        registry.backend_class("ghost")


class EP:
    name = "plugin_sim"
    value = "tests.test_registry:PluginBackend"


class PluginConfig(BackendSection):
    kind: str = "plugin_sim"


class PluginBackend:
    config_model = PluginConfig


class NoModelBackend:
    pass


def test_entry_point_plugins_are_found(monkeypatch):
    monkeypatch.setattr(registry.metadata, "entry_points", lambda group: [EP()])
    assert registry.backend_class("plugin_sim") is PluginBackend
    assert registry.config_model("plugin_sim") is PluginConfig
    assert type(load_config(None, ["backend.kind=plugin_sim"]).backend) is PluginConfig


def test_a_plugin_without_a_config_model_is_one_clear_line(monkeypatch):
    class NoModel(EP):
        value = "tests.test_registry:NoModelBackend"

    monkeypatch.setattr(registry.metadata, "entry_points", lambda group: [NoModel()])
    with pytest.raises(ConfigError) as exc:
        load_config(None, ["backend.kind=plugin_sim"])
    assert "backend.kind" in str(exc.value) and "config_model" in str(exc.value)
    assert len(str(exc.value).splitlines()) == 1


@pytest.mark.parametrize("kind", BUILTIN_KINDS)
def test_each_builtin_owns_its_config_model_beside_its_code(kind):
    model = registry.config_model(kind)
    assert issubclass(model, BackendSection)
    assert model.__module__ == f"backends.{kind}.config"
    assert model.model_fields["kind"].default == kind
    assert getattr(registry.backend_class(kind), "config_model", model) is model
    cfg = load_config(None, [f"backend.kind={kind}"])
    assert type(cfg.backend) is model and model.of(cfg) is cfg.backend


def test_a_section_of_another_kind_is_refused_by_of():
    cfg = load_config(None, ["backend.kind=replay"])
    with pytest.raises(ConfigError, match="not a MujocoBackendConfig"):
        registry.config_model("mujoco").of(cfg)


def test_validating_a_config_imports_no_simulator():
    code = ("import sys; from peghole_cli.config import load_config, config_schema; "
            "load_config(None, ['backend.kind=pybullet']); load_config(None); config_schema(); "
            "print(sorted(m for m in ('mujoco', 'pybullet', 'pinocchio', 'pyrealsense2', "
            "'panda_py') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert r.stdout.strip() == "[]"
