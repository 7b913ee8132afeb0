"""Distributions of ``--vary KEY=DIST``: parsed once, drawn reproducibly from a trial's seed.

``DIST`` is ``choice(a,b,...)``, ``uniform(lo,hi)``, ``normal(mu,sigma)`` or a fixed value; every
argument and the fixed value are YAML scalars or flow values (``choice([1,2],[3,4])`` works).
"""

from __future__ import annotations

import re
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np
import yaml

from peghole_cli.errors import UserError

_CALL = re.compile(r"^\s*([A-Za-z_]+)\s*\((.*)\)\s*$", re.S)
KINDS = ("choice", "uniform", "normal")


class VaryError(UserError):
    """A bad ``--vary``: unknown key, bad distribution or a value the config rejects."""


@dataclass(frozen=True)
class Dist:
    kind: str  # "fixed" | "choice" | "uniform" | "normal"
    args: tuple[Any, ...]
    text: str

    def draw(self, key: str, seed: int) -> Any:
        """The value of ``key`` for the trial of ``seed``: the same (key, seed) gives the same
        value whatever else is varied, in whatever order the keys are given."""
        if self.kind == "fixed":
            return self.args[0]
        rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0x5357, zlib.crc32(key.encode())])
        if self.kind == "choice":
            return self.args[int(rng.integers(len(self.args)))]
        if self.kind == "uniform":
            return float(rng.uniform(self.args[0], self.args[1]))
        return float(rng.normal(self.args[0], self.args[1]))

    @property
    def numeric(self) -> bool:
        return self.kind in ("uniform", "normal") or all(
            isinstance(a, (int, float)) and not isinstance(a, bool) for a in self.args)


def split_args(body: str) -> list[str]:
    """Split on top-level commas (not inside brackets, braces or quotes)."""
    parts: list[str] = []
    cur: list[str] = []
    depth, quote = 0, ""
    for ch in body:
        if quote:
            if ch == quote:
                quote = ""
        elif ch in "'\"":
            quote = ch
        elif ch in "[{(":
            depth += 1
        elif ch in "]})":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append("".join(cur))
            cur = []
            continue
        cur.append(ch)
    parts.append("".join(cur))
    return [p.strip() for p in parts]


def _yaml(text: str, where: str) -> Any:
    try:
        return yaml.safe_load(text) if text.strip() else ""
    except yaml.YAMLError as exc:
        raise VaryError(f"{where}: {text!r} is not a valid YAML value "
                        f"({getattr(exc, 'problem', exc)})") from None


def _number(v: Any, where: str, name: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        raise VaryError(f"{where}: {name} must be a finite number, got {v!r}")
    return float(v)


def parse_dist(text: str, where: str) -> Dist:
    """``where`` names the option in messages, e.g. ``--vary insert.K_p=...``."""
    if not isinstance(text, str):  # a YAML sweep file may give a number or list directly
        return Dist("fixed", (text,), repr(text))
    m = _CALL.match(text)
    if m is None:
        return Dist("fixed", (_yaml(text, where),), text.strip())
    name, body = m.group(1), m.group(2)
    if name not in KINDS:
        raise VaryError(f"{where}: unknown distribution {name!r}; use choice(a,b,...), "
                        f"uniform(lo,hi), normal(mu,sigma) or a fixed value")
    raw = split_args(body)
    if raw == [""]:
        raw = []
    args = [_yaml(a, where) for a in raw]
    if name == "choice":
        if not args:
            raise VaryError(f"{where}: choice() needs at least one value")
        return Dist("choice", tuple(args), text.strip())
    if len(args) != 2:
        raise VaryError(f"{where}: {name}() takes 2 numbers, got {len(args)}")
    a, b = (_number(v, where, f"{name}'s argument") for v in args)
    if name == "uniform" and not a < b:
        raise VaryError(f"{where}: uniform(lo,hi) needs lo < hi, got {a:g}, {b:g}")
    if name == "normal" and not b > 0:
        raise VaryError(f"{where}: normal(mu,sigma) needs sigma > 0, got {b:g}")
    return Dist(name, (a, b), text.strip())


def parse_vary(item: str) -> tuple[str, Dist]:
    """``"KEY=DIST"`` → ``(key, Dist)``."""
    if "=" not in item:
        raise VaryError(f"--vary {item!r}: expected KEY=DIST, e.g. "
                        "insert.dead_zone_force_N=uniform(1.5,3)")
    key, text = item.split("=", 1)
    key = key.strip()
    if not key or not all(key.split(".")):
        raise VaryError(f"--vary {item!r}: bad key path {key!r}")
    return key, parse_dist(text, f"--vary {key}")
