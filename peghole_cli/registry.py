"""The backend registry: a lazy map ``name -> "module:Class"``, imported on first use.

Each backend owns its config model beside its code (``backends/<name>/config.py``); selecting a
backend is two steps: read ``backend.kind``, look it up here, validate the section with that
backend's model (`config_model`).  Nothing is imported until a name is looked up, and looking up
a built-in backend's config model imports only its config module (not the simulator).

Third-party backends register through the ``peghole.backends`` entry-point group::

    [project.entry-points."peghole.backends"]
    mysim = "mysim_peghole.backend:MySimBackend"

and are then selectable from YAML (``backend: {kind: mysim, ...}``).  A plugin's backend class
names its config model in the class attribute ``config_model`` (a subclass of
`peghole_cli.config.BackendSection` whose ``kind`` is ``Literal["mysim"]``).  A backend class is
constructed as ``Class(config)`` with the whole `peghole_cli.config.Config` and must implement
`peghole_cli.interfaces.Backend`.

This module is at the bottom layer: it imports nothing of peghole but its errors.
"""

from __future__ import annotations

import importlib
import importlib.util
from dataclasses import dataclass
from importlib import metadata
from typing import Any

from peghole_cli.errors import BackendUnavailable

ENTRY_POINT_GROUP = "peghole.backends"


@dataclass(frozen=True)
class BackendEntry:
    name: str
    target: str
    """``"module:Class"`` of the backend."""
    extra: str | None
    """The pip extra that brings its dependencies."""
    requires: tuple[str, ...]
    """Importable modules it needs (checked without importing them)."""
    description: str
    config: str | None = None
    """``"module:Class"`` of its config model; None: the backend class's ``config_model``."""


def _builtin(name: str, cls: str, extra: str | None, requires: tuple[str, ...],
             description: str, config_cls: str) -> BackendEntry:
    return BackendEntry(name, f"backends.{name}.backend:{cls}", extra, requires, description,
                        f"backends.{name}.config:{config_cls}")


BUILTIN: dict[str, BackendEntry] = {
    e.name: e
    for e in (
        _builtin("mujoco", "MujocoBackend", "mujoco", ("mujoco", "pinocchio"),
                 "MuJoCo simulation (the default)", "MujocoBackendConfig"),
        _builtin("pybullet", "PybulletBackend", "pybullet", ("pybullet", "pinocchio"),
                 "pybullet simulation", "PybulletBackendConfig"),
        _builtin("libfranka_stub", "LibfrankaStubBackend", "panda", ("pinocchio",),
                 "real Panda (libfranka 0.9.2 via panda-python) + D435 (librealsense), or the "
                 "FCI emulator; not verified on a physical robot", "LibfrankaStubConfig"),
        _builtin("replay", "ReplayBackend", None, ("mcap",),
                 "serves a recording and checks every command against it", "ReplayBackendConfig"),
    )
}


def _entry_point_backends() -> dict[str, BackendEntry]:
    found = {}
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        if ep.name not in BUILTIN:
            found[ep.name] = BackendEntry(ep.name, ep.value, None, (), f"plugin ({ep.value})")
    return found


def registry() -> dict[str, BackendEntry]:
    """All known backends: the built-in ones, then plugins."""
    return {**BUILTIN, **_entry_point_backends()}


def names() -> list[str]:
    """The valid ``backend.kind`` values, sorted."""
    return sorted(registry())


def entry(name: str) -> BackendEntry:
    """The registered backend ``name``; an unknown one is a `BackendUnavailable` naming all."""
    reg = registry()
    if name not in reg:
        raise BackendUnavailable(f"unknown backend {name!r}; valid backends: "
                                 f"{', '.join(sorted(reg))}")
    return reg[name]


def missing_dependencies(entry: BackendEntry) -> list[str]:
    """Modules the backend needs that are not installed (found without importing them)."""
    return [mod for mod in entry.requires if importlib.util.find_spec(mod) is None]


def _load(name: str, target: str, extra: str | None) -> Any:
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name and (module_name == exc.name or module_name.startswith(exc.name + ".")):
            raise BackendUnavailable(
                f"backend {name!r} is registered but not implemented in this version "
                f"({module_name} does not exist)"
            ) from None
        hint = f"; pip install 'peghole[{extra}]'" if extra else ""
        raise BackendUnavailable(f"backend {name!r} cannot be imported: {exc}{hint}") from None
    except Exception as exc:  # noqa: BLE001 - a plugin's import error is one line, not a trace
        raise BackendUnavailable(f"backend {name!r}: importing {module_name} failed: "
                                 f"{type(exc).__name__}: {exc}") from None
    try:
        return getattr(module, attr)
    except AttributeError:
        raise BackendUnavailable(f"backend {name!r}: {module_name} has no {attr}") from None


def backend_class(name: str) -> type:
    """Import and return the class registered under ``name``."""
    e = entry(name)
    missing = missing_dependencies(e)
    if missing:
        hint = f"pip install 'peghole[{e.extra}]'" if e.extra else "install them"
        raise BackendUnavailable(
            f"backend {name!r} needs {', '.join(missing)}, which cannot be imported; {hint}"
        )
    return _load(name, e.target, e.extra)


def config_model(name: str) -> type:
    """The config model of backend ``name`` (a `peghole_cli.config.BackendSection` subclass).

    A built-in backend's comes from its config module, without importing the simulator; a
    plugin's is its backend class's ``config_model``.
    """
    e = entry(name)
    if e.config is not None:
        model = _load(name, e.config, e.extra)
    else:
        model = getattr(backend_class(name), "config_model", None)
        if model is None:
            raise BackendUnavailable(f"backend {name!r} ({e.target}) has no config_model: a "
                                     "plugin's backend class names its config model there")
    if not isinstance(model, type):
        raise BackendUnavailable(f"backend {name!r}: its config model is not a class")
    return model


def create_backend(config: Any) -> Any:
    """Construct the backend that ``config.backend.kind`` names."""
    return backend_class(config.backend.kind)(config)


def status() -> list[tuple[BackendEntry, list[str], bool]]:
    """For each backend: its entry, its missing dependencies, whether its module exists."""
    rows = []
    for e in registry().values():
        missing = missing_dependencies(e)
        module_name = e.target.partition(":")[0]
        spec_found = False
        if not missing:
            try:
                spec_found = importlib.util.find_spec(module_name) is not None
            except ModuleNotFoundError:  # its parent package is not there
                spec_found = False
        rows.append((e, missing, spec_found))
    return rows
