"""The backends shipped with peghole, one package per backend, each with its config model
beside its code (``<name>/config.py``).

The registry that finds them (and third-party ones, by the ``peghole.backends`` entry-point
group) is `peghole_cli.registry`, at the bottom layer so that the config can look up a backend's
model without importing this package's simulators; its names are re-exported here.
"""

from __future__ import annotations

from importlib import metadata

from peghole_cli.registry import (
    BUILTIN,
    ENTRY_POINT_GROUP,
    BackendEntry,
    backend_class,
    config_model,
    create_backend,
    missing_dependencies,
    names,
    registry,
    status,
)

__all__ = ["BUILTIN", "ENTRY_POINT_GROUP", "BackendEntry", "backend_class", "config_model",
           "create_backend", "metadata", "missing_dependencies", "names", "registry", "status"]
