"""Backend registry: a lazy map ``name -> "module:Class"``, imported on first use.

Third-party backends register through the ``peghole.backends`` entry-point group::

    [project.entry-points."peghole.backends"]
    mysim = "mysim_peghole.backend:MySimBackend"

A backend class is constructed as ``Class(config)`` with the whole `peghole_cli.config.Config`
and must implement `peghole_cli.interfaces.Backend`.
"""

from __future__ import annotations

import importlib
import importlib.util
from dataclasses import dataclass
from importlib import metadata

from peghole_cli.errors import BackendUnavailable


@dataclass(frozen=True)
class BackendEntry:
    name: str
    target: str  # "module:Class"
    extra: str | None  # the pip extra that brings its dependencies
    requires: tuple[str, ...]  # importable modules it needs
    description: str


BUILTIN: dict[str, BackendEntry] = {
    e.name: e
    for e in (
        BackendEntry("mujoco", "backends.mujoco.backend:MujocoBackend", "mujoco",
                     ("mujoco", "pinocchio"), "MuJoCo simulation (the default)"),
        BackendEntry("pybullet", "backends.pybullet.backend:PybulletBackend", "pybullet",
                     ("pybullet", "pinocchio"), "pybullet simulation"),
        BackendEntry("libfranka_stub", "backends.libfranka_stub.backend:LibfrankaStubBackend",
                     "panda", ("pinocchio",),
                     "real Panda (libfranka 0.9.2 via panda-python) + D435 (librealsense), or the "
                     "FCI emulator; not verified on a physical robot"),
        BackendEntry("replay", "backends.replay.backend:ReplayBackend", None, ("mcap",),
                     "serves a recording and checks every command against it"),
    )
}

ENTRY_POINT_GROUP = "peghole.backends"


def _entry_point_backends() -> dict[str, BackendEntry]:
    found = {}
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        if ep.name not in BUILTIN:
            found[ep.name] = BackendEntry(ep.name, ep.value, None, (), f"plugin ({ep.value})")
    return found


def registry() -> dict[str, BackendEntry]:
    """All known backends: the built-in ones, then plugins."""
    return {**BUILTIN, **_entry_point_backends()}


def missing_dependencies(entry: BackendEntry) -> list[str]:
    """Modules the backend needs that are not installed (found without importing them)."""
    return [mod for mod in entry.requires if importlib.util.find_spec(mod) is None]


def backend_class(name: str) -> type:
    """Import and return the class registered under ``name``."""
    reg = registry()
    if name not in reg:
        valid = ", ".join(sorted(reg))
        raise BackendUnavailable(f"unknown backend {name!r}; valid backends: {valid}")
    entry = reg[name]
    missing = missing_dependencies(entry)
    if missing:
        hint = f"pip install 'peghole[{entry.extra}]'" if entry.extra else "install them"
        raise BackendUnavailable(
            f"backend {name!r} needs {', '.join(missing)}, which cannot be imported; {hint}"
        )
    module_name, _, attr = entry.target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name and (module_name == exc.name or module_name.startswith(exc.name + ".")):
            raise BackendUnavailable(
                f"backend {name!r} is registered but not implemented in this version "
                f"({module_name} does not exist)"
            ) from None
        hint = f"; pip install 'peghole[{entry.extra}]'" if entry.extra else ""
        raise BackendUnavailable(f"backend {name!r} cannot be imported: {exc}{hint}") from None
    try:
        return getattr(module, attr)
    except AttributeError:
        raise BackendUnavailable(f"backend {name!r}: {module_name} has no {attr}") from None


def create_backend(config):
    """Construct the backend that ``config.backend.kind`` names."""
    return backend_class(config.backend.kind)(config)


def status() -> list[tuple[BackendEntry, list[str], bool]]:
    """For each backend: its entry, its missing dependencies, whether its module exists."""
    rows = []
    for entry in registry().values():
        missing = missing_dependencies(entry)
        module_name = entry.target.partition(":")[0]
        spec_found = importlib.util.find_spec(module_name) is not None if not missing else False
        rows.append((entry, missing, spec_found))
    return rows
