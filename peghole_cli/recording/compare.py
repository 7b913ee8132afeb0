"""How a replay compares what it computes now with what was recorded.

On the recording's own platform (same `platform.fingerprint`) everything is compared bit-exactly:
the same code on the same kernels gives the same bits. On another platform the floating-point
kernels differ (SIMD width, FMA contraction, BLAS blocking, libm), so every float may differ in
its last bits, and those differences propagate. The tolerances below bound that propagation:

- A float64 operation has a relative rounding error of at most eps = 2.2e-16. A result computed
  through a chain of n operations with condition number kappa differs by about n * kappa * eps
  relative. The control periods run chains of a few hundred operations through matrices whose
  condition is bounded by the damped pseudo-inverse (kappa <= ~1e4), and filters and integrators
  carry their state over up to ~1e5 periods: about 1e-16 * 1e2 * 1e4 * 1e2 ~ 1e-8 of the signal's
  scale. But a command also inherits the deviations of its inputs, the outputs of earlier
  stages: OpenCV's corner refinement accumulates in float32 (eps 6e-8), which moves the
  calibration by ~1e-8 relative and the hole frames by ~1e-10 m, and the controllers' gains
  (K = 150 /s) turn that into 1e-7 .. 1.5e-6 rad/s (measured between AVX2 and SSE kernels).
  Commands are compared with `COMMAND_ATOL` (4e-6 rad/s) + `COMMAND_RTOL` x |dq|; a 0.1 %
  change of one insertion gain moves them by 1e-5 rad/s, of an approach gain by 9e-4.
- Stage outputs are the ends of longer computations: iterative solvers (OpenCV's
  Levenberg-Marquardt calibration, IC-GN, robust fits) stop on a convergence test, and a last-bit
  difference can change the iteration at which they stop, which moves the result by up to the
  solver's own tolerance (1e-10 .. 1e-7 relative for the solvers used here). Stage outputs are
  compared per stage with `STAGE_OUTPUT_RTOL` x (|value| + the array's scale): 1e-6 where a
  stage's outputs are the ends of float64 geometry (calibrate, scan, localize), 1e-5 .. 1e-4 where
  they pass through float32 kernels (the detector network, OpenCV's image filters) or integrate
  over thousands of control periods (the approach and insertion logs).
- Integers, booleans and strings are decisions or labels: they must be equal.

The measured deviations, and how far a 0.1 % parameter change lies beyond these tolerances, are
in the README ("Deterministic").

A stage's outputs are stored in the recording as a compact *digest* per file (`digest_file`):
exact hashes of its discrete content and, for every float array, its size, NaN count, min, max,
mean and eight random-sign projections. If every element is within tau of the recorded one, the
min, max and mean are within tau and each projection (scaled by 1/sqrt(N)) within sqrt(N) tau;
a real change of behaviour moves many elements at once and shows in the projections.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

COMMAND_ATOL = 4e-6  # rad/s; the Panda's commands are <= 2.62 rad/s
COMMAND_RTOL = 1e-6
OUTPUT_ATOL = 1e-12
# Per stage, relative to each value plus its array's scale (see the module docstring).
STAGE_OUTPUT_RTOL = {"calibrate": 1e-6, "scan": 1e-6, "detect": 1e-4, "reconstruct": 1e-4,
                     "localize": 1e-6, "approach": 1e-5, "insert": 1e-4}
OUTPUT_RTOL = 1e-4  # stages not in the table
N_PROJECTIONS = 8
FULL_VALUES = 2048
SAMPLED_VALUES = 512
DIGEST_VERSION = 1


@dataclass
class Tolerance:
    """The comparison a replay makes: ``exact`` (same platform, or ``--strict``) or ``within
    tolerance`` (another platform, or ``--atol``)."""

    exact: bool = True
    command_atol: float = COMMAND_ATOL
    command_rtol: float = COMMAND_RTOL
    output_rtol: dict[str, float] = field(default_factory=lambda: dict(STAGE_OUTPUT_RTOL))
    reason: str = "same platform"
    largest: dict[str, tuple[float, str]] = field(default_factory=dict)
    """Per kind of quantity, the largest deviation seen and where."""
    notes: list[str] = field(default_factory=list)
    flips: list[str] = field(default_factory=list)
    """Motion ends where the replayed finish flag differed at a zero command (followed the
    recording)."""

    @classmethod
    def tolerant(cls, reason: str, atol: float | None = None) -> Tolerance:
        if atol is None:
            return cls(exact=False, reason=reason)
        return cls(exact=False, command_atol=atol, command_rtol=0.0, reason=reason)

    def see(self, kind: str, deviation: float, where: str) -> None:
        if deviation > self.largest.get(kind, (0.0, ""))[0]:
            self.largest[kind] = (deviation, where)

    def commands_match(self, recorded: np.ndarray, replayed: np.ndarray) -> tuple[bool, float]:
        """Whether two joint-velocity commands agree; and the largest |difference|."""
        if recorded.shape != replayed.shape:
            return False, math.inf
        if not (np.all(np.isfinite(recorded)) and np.all(np.isfinite(replayed))):
            return bool(np.array_equal(recorded, replayed, equal_nan=True)), 0.0
        dev = float(np.max(np.abs(replayed - recorded), initial=0.0))
        if self.exact:
            return bool(np.array_equal(recorded, replayed)), dev
        bound = self.command_atol + self.command_rtol * np.abs(recorded)
        return bool(np.all(np.abs(replayed - recorded) <= bound)), dev

    def near_zero(self, dq: np.ndarray) -> bool:
        return bool(np.all(np.abs(np.asarray(dq, dtype=float)) <= self.command_atol))

    def describe(self) -> str:
        if self.exact:
            return f"bit-exact ({self.reason})"
        seen = "; ".join(f"max |delta| {dev:.3g} {kind} on {where}"
                         for kind, (dev, where) in self.largest.items()) or "no deviation"
        text = f"within tolerance ({self.reason}): {seen}"
        if self.flips:
            text += (f"; {len(self.flips)} motion end(s) decided at a zero command differed in "
                     f"the last bit and followed the recording ({', '.join(self.flips[:3])}"
                     f"{', ...' if len(self.flips) > 3 else ''})")
        return text


# --------------------------------------------------------------------------- digests

def _signs(n: int, k: int) -> np.ndarray:
    """(k, n) random signs; PCG64's integer stream is the same on every platform."""
    bits = np.random.default_rng(1000).integers(0, 2, size=(k, n), dtype=np.int8)
    return bits.astype(np.float64) * 2.0 - 1.0


def float_summary(a: np.ndarray) -> dict:
    x = np.asarray(a, dtype=np.float64).ravel()
    nan = ~np.isfinite(x)
    f = x[~nan]
    n = f.size
    out = {"kind": "float", "shape": list(np.shape(a)), "n_nonfinite": int(nan.sum()),
           "nonfinite": hashlib.sha256(np.packbits(nan).tobytes()).hexdigest()[:16]}
    if n == 0:
        return out
    # The summary's own rounding (~N eps scale) is far below the tolerance (~sqrt(N) rtol scale).
    signs = _signs(n, N_PROJECTIONS)
    out.update(min=float(f.min()), max=float(f.max()), mean=float(f.mean()),
               scale=float(np.abs(f).max()),
               proj=[float(p) for p in (signs @ f) / math.sqrt(n)])
    # Small arrays (hole frames, calibrations, detections) element by element; large ones
    # (point clouds, logs) on a fixed sample of elements besides the projections.
    if n <= FULL_VALUES:
        out["values"] = f.tolist()
    else:
        idx = np.linspace(0, n - 1, SAMPLED_VALUES).astype(np.int64)
        out["sample"] = f[idx].tolist()
    return out


def _exact(data: bytes) -> dict:
    return {"kind": "exact", "sha256": hashlib.sha256(data).hexdigest()}


def _array_digest(a: np.ndarray) -> dict:
    a = np.asarray(a)
    if a.dtype.kind == "f" or a.dtype.kind == "c":
        if a.dtype.kind == "c":
            a = np.stack([a.real, a.imag], axis=-1)
        return float_summary(a)
    if a.dtype.kind == "O":
        return _exact(repr(a.tolist()).encode())
    d = _exact(np.ascontiguousarray(a).tobytes())
    d["shape"] = list(a.shape)
    d["dtype"] = a.dtype.str
    return d


def _json_digest(obj) -> dict:
    """A JSON document: its structure and discrete leaves exactly, its floats as one array per
    key path (``holes[].p_base_m``), so that each quantity is compared on its own scale."""
    floats: dict[str, list[float]] = {}

    def skeleton(v, path):
        if isinstance(v, bool) or v is None or isinstance(v, str | int):
            return v
        if isinstance(v, float):
            floats.setdefault(path, []).append(v)
            return "<f>"
        if isinstance(v, list):
            return [skeleton(x, path + "[]") for x in v]
        if isinstance(v, dict):
            return {k: skeleton(x, f"{path}.{k}" if path else k) for k, x in v.items()}
        return repr(v)

    out = {"structure": _exact(json.dumps(skeleton(obj, ""), sort_keys=True).encode())}
    for path, vals in floats.items():
        out[f"floats {path or '.'}"] = float_summary(np.asarray(vals, dtype=np.float64))
    return out


_NUMBER = re.compile(rb"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?")


def _text_digest(data: bytes) -> dict:
    """A text with numbers in it (OpenCV FileStorage YAML): the text around the numbers exactly,
    the numbers that have a decimal point or exponent as floats."""
    floats = []

    def repl(m):
        tok = m.group(0)
        if re.search(rb"[.eE]", tok):
            floats.append(float(tok))
            return b"<f>"
        return tok

    # Line breaks and indentation follow the printed numbers' lengths (OpenCV wraps its rows).
    text = re.sub(rb"\s+", b"", _NUMBER.sub(repl, data))
    return {"text": _exact(text), "floats": float_summary(np.asarray(floats, dtype=np.float64))}


def _image_digest(path: Path) -> dict:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        return {"file": _exact(path.read_bytes())}
    h, w = img.shape[:2]
    grid = 8
    # Block means on an 8 x 8 grid (integer sums: exact): an image drawn from floats (a mask, an
    # overlay, a plot) may move an edge by a pixel across platforms; its block then changes by
    # that pixel's share.
    bh, bw = max(1, h // grid), max(1, w // grid)
    gh, gw = min(grid, h // bh), min(grid, w // bw)
    px = img[:gh * bh, :gw * bw].reshape(gh, bh, gw, bw, -1).astype(np.int64)
    blocks = px.sum(axis=(1, 3)) / float(bh * bw)
    block_px = bh * bw
    full = float(np.iinfo(img.dtype.type).max) if img.dtype.kind in "ui" else 1.0  # type: ignore[type-var]
    return {"image": {"kind": "image", "shape": list(img.shape), "dtype": img.dtype.str,
                      "sha256": hashlib.sha256(img.tobytes()).hexdigest(),
                      "blocks": blocks.ravel().tolist(),
                      # Two full-scale pixels per block may differ.
                      "block_tol": 2.0 * full / block_px}}


def digest_file(path: Path) -> dict:
    """The digest of one output file (see the module docstring)."""
    suffix = path.suffix.lower()
    try:
        if suffix == ".json":
            return _json_digest(json.loads(path.read_text()))
        if suffix == ".npy":
            return {"array": _array_digest(np.load(path, allow_pickle=False))}
        if suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                return {k: _array_digest(z[k]) for k in z.files}
        if suffix == ".ply":
            from peghole_cli.viz.ply import read_ply

            ply = read_ply(path)
            out = {"points": _array_digest(ply.points)}
            out.update({f"vertex.{k}": _array_digest(v) for k, v in ply.scalars.items()})
            if ply.faces is not None:
                out["faces"] = _array_digest(np.asarray(ply.faces))
            return out
        if suffix in (".yml", ".yaml", ".txt", ".csv"):
            return _text_digest(path.read_bytes())
        if suffix in (".png", ".tif", ".tiff"):
            return _image_digest(path)
    except Exception:  # noqa: BLE001 - an unparseable output is compared byte for byte
        pass
    return {"file": _exact(path.read_bytes())}


def digest_dir(stage_dir: Path, files: list[str]) -> dict:
    return {"version": DIGEST_VERSION,
            "files": {f: digest_file(stage_dir / f) for f in files if (stage_dir / f).is_file()}}


def _compare_floats(rec: dict, now: dict, rtol: float, where: str, tol: Tolerance,
                    file_scale: float = 0.0) -> str | None:
    if rec.get("shape") != now.get("shape"):
        return f"{where}: shape {rec.get('shape')} recorded, {now.get('shape')} now"
    if rec.get("nonfinite") != now.get("nonfinite"):
        return (f"{where}: {rec.get('n_nonfinite')} non-finite values recorded, "
                f"{now.get('n_nonfinite')} now (or at other places)")
    if "min" not in rec:
        return None
    scale = max(rec["scale"], now["scale"], FILE_SCALE_FLOOR * file_scale)
    t = OUTPUT_ATOL + 2.0 * rtol * scale
    n = int(np.prod(rec["shape"])) - int(rec["n_nonfinite"]) if rec["shape"] else 1
    pairs = [("min", rec["min"], now["min"], t), ("max", rec["max"], now["max"], t),
             ("mean", rec["mean"], now["mean"], t)]
    pairs += [(f"projection {k}", a, b, math.sqrt(max(n, 1)) * t)
              for k, (a, b) in enumerate(zip(rec["proj"], now["proj"]))]
    key = "values" if "values" in rec else "sample"
    if key in rec and key in now:
        ra, na = np.asarray(rec[key]), np.asarray(now[key])
        if ra.shape != na.shape:
            return f"{where}: {ra.size} values recorded, {na.size} now"
        # Per element: relative to the element plus the array's scale (deviations propagated
        # from upstream are offsets of the scale's size, also on elements near zero).
        bound_i = OUTPUT_ATOL + rtol * (np.abs(ra) + scale)
        dev_i = np.abs(na - ra)
        k = int(np.argmax(dev_i / bound_i)) if dev_i.size else 0
        if dev_i.size:
            tol.see("relative to scale", float(dev_i.max()) / max(scale, 1e-300), where)
            if dev_i[k] > bound_i[k]:
                return (f"{where}: element {k} of the {'values' if key == 'values' else 'sample'}"
                        f" {ra[k]!r} recorded, {na[k]!r} now (|delta| {dev_i[k]:.3g} > "
                        f"tolerance {bound_i[k]:.3g})")
    for name, a, b, bound in pairs:
        dev = abs(a - b)
        tol.see("relative to scale", dev / max(scale, 1e-300), where)
        if dev > bound:
            return (f"{where}: {name} {a!r} recorded, {b!r} now (|delta| {dev:.3g} > "
                    f"tolerance {bound:.3g})")
    return None


# Fit residuals and uncertainties (a hand-eye consistency error, an RMS, a sigma) are small
# differences of large numbers: their rounding is relative to what they are the residual of.
_RESIDUAL_WORDS = ("error", "residual", "rms", "std", "sigma", "uncertainty", "disagree", "_err",
                   "cond")
# A small quantity beside large ones in the same file (distortion coefficients beside focal
# lengths, a fit's correction beside positions) is as well determined as its file's numbers, not
# relative to itself: the scale of each comparison is at least this share of the file's.
FILE_SCALE_FLOOR = 1e-3
RESIDUAL_RTOL_FACTOR = 1e3


def _compare_entry(rec: dict, now: dict, where: str, tol: Tolerance,
                   file_scale: float = 0.0) -> str | None:
    kind = rec.get("kind")
    if kind != now.get("kind"):
        return f"{where}: recorded as {kind}, now {now.get('kind')}"
    if kind == "float":
        stage = where.split("/")[0]
        rtol = tol.output_rtol.get(stage, OUTPUT_RTOL)
        if any(w in where.split(":", 1)[-1].lower() for w in _RESIDUAL_WORDS):
            rtol *= RESIDUAL_RTOL_FACTOR
        return _compare_floats(rec, now, rtol, where, tol, file_scale)
    if kind == "image":
        if rec["sha256"] == now["sha256"]:
            return None
        if rec["shape"] != now["shape"] or rec["dtype"] != now["dtype"]:
            return f"{where}: image {rec['shape']} recorded, {now['shape']} now"
        dev = max(abs(a - b) for a, b in zip(rec["blocks"], now["blocks"]))
        tol.see("grey levels (image block means)", dev, where)
        if dev > rec["block_tol"]:
            return (f"{where}: image differs (a block mean by {dev:.3g}, "
                    f"tolerance {rec['block_tol']:.3g})")
        return None
    if rec != now:
        return f"{where}: differs (exact content: {str(rec)[:80]} recorded, {str(now)[:80]} now)"
    return None


def compare_digests(rec: dict, now: dict, stage: str, tol: Tolerance) -> str | None:
    """The first difference beyond tolerance between two stage digests, or None."""
    rf, nf = rec.get("files", {}), now.get("files", {})
    for name in sorted(set(rf) | set(nf)):
        if name not in rf or name not in nf:
            return f"{stage}/{name}: {'absent' if name not in nf else 'not recorded'} now"
        a, b = rf[name], nf[name]
        file_scale = max([e.get("scale", 0.0) for e in (*a.values(), *b.values())
                          if isinstance(e, dict) and e.get("kind") == "float"], default=0.0)
        for part in sorted(set(a) | set(b)):
            if part not in a or part not in b:
                return f"{stage}/{name}: {part} {'absent now' if part not in b else 'not recorded'}"
            why = _compare_entry(a[part], b[part], f"{stage}/{name}:{part}", tol, file_scale)
            if why:
                return why
    return None
