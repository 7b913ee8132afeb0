"""Backend registry: lazy lookup, unknown names, missing extras, plugins."""

import pytest

import backends
from backends import BackendEntry
from peghole_cli.errors import BackendUnavailable


def test_builtin_names():
    assert {"mujoco", "pybullet", "libfranka_stub", "replay"} <= set(backends.registry())


def test_unknown_name_lists_valid_ones():
    with pytest.raises(BackendUnavailable) as exc:
        backends.backend_class("gazebo")
    msg = str(exc.value)
    assert "gazebo" in msg
    for name in ("mujoco", "pybullet", "libfranka_stub", "replay"):
        assert name in msg


def test_missing_dependency_names_the_extra(monkeypatch):
    entry = BackendEntry("fancy", "fancy_mod:Fancy", "fancy", ("no_such_module_xyz",), "test")
    monkeypatch.setitem(backends.BUILTIN, "fancy", entry)
    with pytest.raises(BackendUnavailable, match=r"no_such_module_xyz.*peghole\[fancy\]"):
        backends.backend_class("fancy")


def test_registered_but_absent_module(monkeypatch):
    entry = BackendEntry("ghost", "backends.ghost.backend:Ghost", None, (), "test")
    monkeypatch.setitem(backends.BUILTIN, "ghost", entry)
    with pytest.raises(BackendUnavailable, match="not implemented"):
        backends.backend_class("ghost")


def test_entry_point_plugins_are_found(monkeypatch):
    class EP:
        name = "plugin_sim"
        value = "tests.test_registry:PluginBackend"

    monkeypatch.setattr(backends.metadata, "entry_points", lambda group: [EP()])
    assert backends.backend_class("plugin_sim") is PluginBackend


class PluginBackend:
    pass
