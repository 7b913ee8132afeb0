"""Imports point down the layers (issue 16, COMMON layers): checked on the source, by `ast`.

Every ``import`` and ``from ... import`` of every module counts, also those inside functions
(a lazy import is still an arrow).  The layers, top to bottom: commands/cli -> pipeline ->
stages -> planning, viz -> vision, dic, control -> scene -> interfaces, limits, geometry, config,
errors, artefacts, registry (the top-level modules of peghole_cli but cli: the primitives beside the
contracts).  Backends import only lower layers.
"""

from __future__ import annotations

import ast
from functools import cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("peghole_cli", "backends")
STAGES = ("calibrate", "scan", "detect", "reconstruct", "localize", "approach", "insert")
SIMULATORS = ("mujoco", "pybullet")
TOP = ("cli",)


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    """The absolute names a module imports (``from a import b`` gives ``a`` and ``a.b``)."""
    tree = ast.parse(path.read_text(), str(path))
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)
    return out


@cache
def modules() -> dict[str, set[str]]:
    found = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            found[_module_name(path)] = _imports(path)
    assert len(found) > 100, "the source tree was not found"
    return found


def _under(name: str, *prefixes: str) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def violations(importer: tuple[str, ...], forbidden: tuple[str, ...],
               allowed=lambda mod, imp: False) -> list[str]:
    """``module -> import`` for every module under ``importer`` importing under ``forbidden``."""
    bad = []
    for mod, imports in modules().items():
        if not _under(mod, *importer):
            continue
        for imp in sorted(imports):
            if _under(imp, *forbidden) and not allowed(mod, imp):
                bad.append(f"{mod} -> {imp}")
    return bad


def test_the_checker_sees_imports_inside_functions_and_relative_ones(tmp_path):
    pkg = tmp_path / "peghole_cli" / "stages"
    pkg.mkdir(parents=True)
    f = pkg / "x.py"
    f.write_text("def run():\n    import mujoco\n    from .approach import y\n")
    global ROOT
    saved, ROOT = ROOT, tmp_path
    try:
        assert _imports(f) >= {"mujoco", "peghole_cli.stages.approach",
                               "peghole_cli.stages.approach.y"}
    finally:
        ROOT = saved


def test_recording_imports_no_pipeline_stage_or_backend():
    assert violations(("peghole_cli.recording",),
                      ("peghole_cli.pipeline", "peghole_cli.stages", "backends")) == []


def test_scene_does_not_import_control():
    assert violations(("peghole_cli.scene",), ("peghole_cli.control",)) == []


def test_control_imports_no_stage_pipeline_backend_or_simulator():
    assert violations(("peghole_cli.control",),
                      ("peghole_cli.stages", "peghole_cli.pipeline", "backends",
                       *SIMULATORS)) == []


def test_no_stage_imports_a_simulator_a_backend_or_another_stage():
    def own(mod: str, imp: str) -> bool:
        return _under(imp, mod) or imp == "peghole_cli.stages"

    stage_modules = tuple(f"peghole_cli.stages.{s}" for s in STAGES)
    assert violations(stage_modules, (*SIMULATORS, "backends", *stage_modules), own) == []


def test_the_bottom_layer_imports_only_the_bottom_layer():
    bottom = tuple(f"peghole_cli.{p.stem}" for p in (ROOT / "peghole_cli").glob("*.py")
                   if p.stem not in ("__init__", *TOP))
    assert {"peghole_cli.interfaces", "peghole_cli.config", "peghole_cli.limits"} <= set(bottom)

    def low(mod: str, imp: str) -> bool:
        # ``from peghole_cli import registry`` names the package too: its __init__ is empty.
        return imp == "peghole_cli" or _under(imp, *bottom, "peghole_cli.assets")

    assert violations(bottom, ("peghole_cli", "backends"), low) == []


def test_backends_import_only_lower_layers():
    """Interfaces, limits, geometry, config, scene, control's model and kernels, and the
    recording's data side (the replay backend, the emulator's ground-truth codec)."""
    higher = ("pipeline", "stages", "commands", "cli", "sweep", "viz", "vision", "dic", "planning")
    assert violations(("backends",), tuple(f"peghole_cli.{m}" for m in higher)) == []
