"""What a sweep is: its options (from the command line and/or a ``sweep:`` YAML file) and its
trials, each a validated config, planned and checked before any trial starts."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from peghole_cli.config import Config, dump_config, load_config
from peghole_cli.errors import ConfigError, UserError
from peghole_cli.pipeline.graph import STAGE_NAMES
from peghole_cli.sweep.dist import Dist, VaryError, parse_dist, parse_vary

EXECUTORS = ("local", "ray")
_SPEC_KEYS = {"config", "trials", "seed_start", "vary", "set", "workers", "executor", "address",
              "out", "until", "cell_seed", "share_calibration", "retry_failed"}


@dataclass
class SweepSpec:
    config_path: Path | None
    trials: int
    out: Path
    seed_start: int = 0
    vary: list[tuple[str, Dist]] = field(default_factory=list)
    overrides: list[str] = field(default_factory=list)
    workers: int = 1
    executor: str = "local"
    address: str | None = None
    until: str = STAGE_NAMES[-1]
    share_calibration: bool = True
    retry_failed: bool = False
    cell_seed: int | str | None = None
    """scene.cell_seed of every trial; "trial": each trial's own seed; None: the config's, else
    seed_start (one cell, one calibration, for the whole sweep)."""

    @property
    def targets(self) -> tuple[str, ...]:
        return STAGE_NAMES[: STAGE_NAMES.index(self.until) + 1]

    def check(self) -> None:
        if self.trials < 1:
            raise UserError(f"--trials {self.trials}: must be at least 1")
        if self.workers < 1:
            raise UserError(f"--workers {self.workers}: must be at least 1")
        if self.executor not in EXECUTORS:
            raise UserError(f"--executor {self.executor}: use one of {', '.join(EXECUTORS)}")
        if self.address and self.executor != "ray":
            raise UserError("--address is for --executor ray")
        if self.until not in STAGE_NAMES:
            raise UserError(f"--until {self.until}: unknown stage; stages: "
                            f"{', '.join(STAGE_NAMES)}")
        if isinstance(self.cell_seed, str):
            if self.cell_seed.strip().isdigit():
                self.cell_seed = int(self.cell_seed)
            elif self.cell_seed != "trial":
                raise UserError(f"--cell-seed {self.cell_seed}: give a seed (0 or more) or "
                                f"`trial`")
        if isinstance(self.cell_seed, int) and not 0 <= self.cell_seed <= 2**32 - 1:
            raise UserError(f"--cell-seed {self.cell_seed}: must be in [0, 2**32 - 1]")
        keys = [k for k, _ in self.vary]
        dup = sorted({k for k in keys if keys.count(k) > 1})
        if dup:
            raise VaryError(f"--vary {dup[0]}: given more than once")


def read_sweep_file(path: Path) -> dict:
    """The ``sweep:`` mapping of a sweep file (paths in it are relative to the file)."""
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise UserError(f"{path}: cannot read ({exc.strerror})") from None
    except yaml.YAMLError as exc:
        raise UserError(f"{path}: malformed YAML ({getattr(exc, 'problem', exc)})") from None
    if not isinstance(data, dict) or not isinstance(data.get("sweep"), dict):
        raise UserError(f"{path}: a sweep file has one top-level mapping `sweep:`")
    sw = data["sweep"]
    unknown = sorted(set(sw) - _SPEC_KEYS)
    if unknown:
        raise UserError(f"{path}: sweep.{unknown[0]}: unknown key; keys: "
                        f"{', '.join(sorted(_SPEC_KEYS))}")
    for k in ("config", "out"):
        if sw.get(k) is not None:
            p = Path(str(sw[k]))
            sw[k] = p if p.is_absolute() else path.parent / p
    vary = sw.get("vary") or {}
    if not isinstance(vary, dict):
        raise UserError(f"{path}: sweep.vary must map KEY: DIST")
    sw["vary"] = [(str(k), parse_dist(v, f"{path}: sweep.vary.{k}")) for k, v in vary.items()]
    sets = sw.get("set") or {}
    if isinstance(sets, dict):
        sw["set"] = [f"{k}={json.dumps(v)}" for k, v in sets.items()]
    elif isinstance(sets, list):
        sw["set"] = [str(s) for s in sets]
    else:
        raise UserError(f"{path}: sweep.set must map KEY: VALUE")
    return sw


def merge_options(file_opts: dict, cli: dict[str, Any]) -> SweepSpec:
    """Command-line values win over the sweep file's; --vary and --set add to the file's."""
    def pick(name, default=None):
        v = cli.get(name)
        return v if v is not None else file_opts.get(name, default)

    vary = list(file_opts.get("vary", []))
    cli_vary = [parse_vary(v) for v in cli.get("vary") or ()]
    cli_keys = {k for k, _ in cli_vary}
    vary = [kv for kv in vary if kv[0] not in cli_keys] + cli_vary
    out = pick("out")
    trials = pick("trials")
    if out is None:
        raise UserError("--out DIR is required (or sweep.out in the sweep file)")
    if trials is None:
        raise UserError("--trials N is required (or sweep.trials in the sweep file)")
    cfg = pick("config")
    spec = SweepSpec(
        config_path=Path(cfg) if cfg is not None else None, trials=int(trials), out=Path(out),
        seed_start=int(pick("seed_start", 0)), vary=vary,
        overrides=[*file_opts.get("set", []), *(cli.get("overrides") or ())],
        workers=int(pick("workers", 1)), executor=str(pick("executor", "local")),
        address=pick("address"), until=str(pick("until", STAGE_NAMES[-1])),
        share_calibration=bool(pick("share_calibration", True)),
        cell_seed=pick("cell_seed"),
        retry_failed=bool(pick("retry_failed", False)))
    spec.check()
    return spec


@dataclass
class TrialPlan:
    index: int
    name: str
    seed: int
    values: dict[str, Any]
    overrides: list[str]
    config: Config
    run_dir: Path
    digest: str
    calibrate_key: str = ""

    def task(self, spec: SweepSpec) -> dict:
        """What a worker needs, as plain data (a resolved config, no file paths to read)."""
        return {"index": self.index, "name": self.name, "seed": self.seed,
                "cell_seed": self.config.scene.cell, "values": self.values,
                "overrides": self.overrides, "config_yaml": dump_config(self.config),
                "config_path": str(spec.config_path.absolute()) if spec.config_path else None,
                # Absolute: a Ray worker's working directory is not the driver's.
                "run_dir": str(self.run_dir.absolute()), "targets": list(spec.targets),
                "digest": self.digest, "calibrate_key": self.calibrate_key, "shared_dir": None}


def _override(key: str, value: Any) -> str:
    # JSON is YAML: the --set parser reads it back as the same value.
    return f"{key}={json.dumps(value)}"


def check_key(base: Config, key: str) -> None:
    """Name an unknown ``--vary`` key before anything is drawn."""
    node: Any = base
    parts = key.split(".")
    for i, part in enumerate(parts):
        fields = getattr(type(node), "model_fields", None)
        if fields is None:
            where = ".".join(parts[:i])
            raise VaryError(f"--vary {key}: {where} is a value, not a section")
        if part not in fields:
            where = ".".join(parts[:i]) or "the config"
            raise VaryError(f"--vary {key}: unknown config key ({where} has: {', '.join(fields)})")
        node = getattr(node, part)


def _config_message(exc: ConfigError) -> str:
    # load_config prefixes "<file> (with --set ...): "; keep the key path and the problem.
    lines = str(exc).splitlines()
    return "; ".join(line.split("): ", 1)[-1] if "(with --set" in line else line for line in lines)


def _cell_seed(spec: SweepSpec, base: Config, seed: int) -> int:
    if spec.cell_seed == "trial":
        return seed
    if isinstance(spec.cell_seed, int):
        return spec.cell_seed
    return base.scene.cell_seed if base.scene.cell_seed is not None else spec.seed_start


def plan_trials(spec: SweepSpec) -> tuple[Config, list[TrialPlan]]:
    """Every trial's config, validated; a bad --vary raises `VaryError` naming it."""
    base = load_config(spec.config_path, spec.overrides)
    for key, _ in spec.vary:
        check_key(base, key)
    plans = []
    for i in range(spec.trials):
        seed = spec.seed_start + i
        values = {key: dist.draw(key, seed) for key, dist in spec.vary}
        varied = [_override(k, v) for k, v in values.items()]
        for (key, dist), ov in zip(spec.vary, varied):
            try:  # alone first, so that the message blames the right key
                load_config(spec.config_path, [*spec.overrides, ov])
            except ConfigError as exc:
                raise VaryError(f"--vary {key}={dist.text}: trial {i} (seed {seed}) drew "
                                f"{values[key]!r}, which the config rejects: "
                                f"{_config_message(exc)}") from None
        overrides = [*spec.overrides, f"scene.seed={seed}",
                     f"scene.cell_seed={_cell_seed(spec, base, seed)}", *varied]
        try:
            cfg = load_config(spec.config_path, overrides)
        except ConfigError as exc:
            raise VaryError(f"--vary: trial {i} (seed {seed}) with {', '.join(varied)}: "
                            f"{_config_message(exc)}") from None
        text = dump_config(cfg)
        digest = hashlib.sha256(text.encode()).hexdigest()
        name = f"trial-{i:04d}"
        plans.append(TrialPlan(i, name, int(cfg.scene.seed), values, overrides, cfg,
                               spec.out / name, digest))
    return base, plans
