"""What a sweep says: trials.csv, summary.json (Wilson interval, percentiles), the printed table,
the worst trials with the command that opens each, and PNG plots."""

from __future__ import annotations

import csv
import json
import math
import os
import re
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

ERRORS = ("hole_position_error_mm", "target_lateral_error_mm", "hole_axis_error_deg",
          "peak_peg_force_N", "observer_rms_error_N")
PERCENTILES = (50, 90, 95, 99)
_COLUMNS = ("trial", "seed", "cell_seed", "success", "category", "failed_stage", "target_hole",
            "hole_position_error_mm", "hole_axis_error_deg", "target_lateral_error_mm",
            "hole_position_error_mm_max", "hole_axis_error_deg_max", "insertion_depth_mm",
            "peak_peg_force_N", "observer_rms_error_N", "holes_requested", "holes_seated",
            "calibration_shared")


def wilson(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k/n (95 % for the default z)."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def _num(v) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return None
    return float(v)


def percentiles(values: list) -> dict[str, float] | None:
    xs = np.array([x for x in (_num(v) for v in values) if x is not None])
    if xs.size == 0:
        return None
    out = {f"p{q}": float(np.percentile(xs, q)) for q in PERCENTILES}
    out.update(max=float(xs.max()), mean=float(xs.mean()), n=int(xs.size))
    return out


def write_csv(path: Path, rows: list[dict], vary_keys: list[str], stages: tuple[str, ...]) -> None:
    header = [*_COLUMNS[:2], *vary_keys, *_COLUMNS[2:], *[f"wall_{s}_s" for s in stages],
              "wall_trial_s", "reason", "run_dir"]
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(header)
        for r in rows:
            vals = [r.get(c) for c in _COLUMNS[:2]]
            vals += [json.dumps(r["values"].get(k)) if isinstance(r["values"].get(k), (list, dict))
                     else r["values"].get(k) for k in vary_keys]
            vals += [r.get(c) for c in _COLUMNS[2:]]
            vals += [r.get("wall_s", {}).get(s) for s in stages]
            vals += [r.get("wall_trial_s"), r.get("reason"), r.get("run_dir")]
            w.writerow(["" if v is None else v for v in vals])
    os.replace(tmp, path)


def worst(rows: list[dict], n: int = 5) -> list[dict]:
    """Failures first (crashes last among them), then the successes nearest to failing."""
    def badness(r):
        lat = _num(r.get("target_lateral_error_mm")) or 0.0
        force = _num(r.get("peak_peg_force_N")) or 0.0
        return (not r["success"], lat + force / 100.0)
    return sorted(rows, key=badness, reverse=True)[:n]


def summarize(rows: list[dict], vary_keys: list[str], extra: dict[str, Any]) -> dict:
    n = len(rows)
    k = sum(1 for r in rows if r["success"])
    lo, hi = wilson(k, n)
    ok = [r for r in rows if r["success"]]
    holes_n = sum(int(r.get("holes_requested") or 0) for r in rows)
    holes_k = sum(int(r.get("holes_seated") or 0) for r in rows)
    return {
        "n_trials": n, "n_success": k, "n_failed": n - k,
        "success_rate": k / n if n else 0.0, "success_rate_ci95": [lo, hi],
        "n_holes_requested": holes_n, "n_holes_seated": holes_k,
        "hole_success_rate_ci95": list(wilson(holes_k, holes_n)),
        "failures": dict(Counter(r["category"] for r in rows if not r["success"])),
        "errors": {e: percentiles([r.get(e) for r in rows]) for e in ERRORS},
        "errors_successful_trials": {e: percentiles([r.get(e) for r in ok]) for e in ERRORS},
        "wall_trial_s": percentiles([r.get("wall_trial_s") for r in rows]),
        "varied": vary_keys,
        "worst": [{"trial": r["trial"], "seed": r["seed"], "category": r["category"] or "success",
                   "reason": r["reason"], "run_dir": r["run_dir"]} for r in worst(rows)],
        **extra,
    }


def _fmt(v, spec=".3f") -> str:
    x = _num(v)
    return "-" if x is None else format(x, spec)


def format_table(summary: dict) -> str:
    lo, hi = summary["success_rate_ci95"]
    lines = [f"trials {summary['n_trials']}   success {summary['n_success']}/{summary['n_trials']}"
             f" = {100 * summary['success_rate']:.1f} %   95 % CI (Wilson) "
             f"[{100 * lo:.1f}, {100 * hi:.1f}] %"]
    if summary.get("n_holes_requested", 0) > summary["n_trials"]:  # several holes per trial
        h_lo, h_hi = summary["hole_success_rate_ci95"]
        lines.append(f"holes seated {summary['n_holes_seated']}/{summary['n_holes_requested']}"
                     f"   95 % CI (Wilson) [{100 * h_lo:.1f}, {100 * h_hi:.1f}] %")
    if summary["failures"]:
        counts = sorted(summary["failures"].items())
        lines.append("failures: " + ", ".join(f"{c} {n}" for c, n in counts))
    lines.append(f"{'':<26}{'p50':>9}{'p90':>9}{'p95':>9}{'p99':>9}{'max':>9}{'n':>6}")
    for name, p in summary["errors"].items():
        if p is None:
            continue
        lines.append(f"{name:<26}" + "".join(f"{_fmt(p[f'p{q}']):>9}" for q in PERCENTILES)
                     + f"{_fmt(p['max']):>9}{p['n']:>6}")
    if summary.get("trials_per_hour"):
        lines.append(f"throughput {summary['trials_per_hour']:.1f} trials/hour "
                     f"({summary['n_run']} run here in {summary['elapsed_s']:.0f} s)")
    return "\n".join(lines)


def format_worst(summary: dict) -> str:
    lines = ["worst trials:"]
    for w in summary["worst"]:
        lines.append(f"  trial {w['trial']} (seed {w['seed']}): {w['category']}"
                     + (f" - {w['reason']}" if w["reason"] else ""))
        lines.append(f"      peghole viz {w['run_dir']}")
    return "\n".join(lines)


def _slug(key: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", key)


def plot(out_dir: Path, rows: list[dict], vary: list[tuple[str, Any]]) -> list[Path]:
    """Success and errors against each varied key; histograms of the errors."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    errs = [e for e in ERRORS if any(_num(r.get(e)) is not None for r in rows)]
    if errs:
        fig, axes = plt.subplots(1, len(errs), figsize=(3.2 * len(errs), 2.8), squeeze=False)
        for ax, e in zip(axes[0], errs):
            xs = [x for x in (_num(r.get(e)) for r in rows) if x is not None]
            ax.hist(xs, bins=min(30, max(5, len(xs) // 3)), color="tab:blue")
            ax.set_title(e, fontsize=8)
            ax.set_ylabel("trials", fontsize=8)
        fig.tight_layout()
        written.append(out_dir / "error_histograms.png")
        fig.savefig(written[-1], dpi=90)
        plt.close(fig)
    for key, dist in vary:
        vals = [r["values"].get(key) for r in rows]
        numeric = dist.numeric and all(_num(v) is not None for v in vals)
        labels: list[str] = [] if numeric else sorted({json.dumps(v) for v in vals})
        xv = np.array([float(v) if numeric else labels.index(json.dumps(v)) for v in vals])
        ok = np.array([r["success"] for r in rows])
        fig, axes = plt.subplots(1, 1 + len(errs), figsize=(3.2 * (1 + len(errs)), 2.8),
                                 squeeze=False)
        ax = axes[0][0]
        edges = (np.unique(np.quantile(xv, np.linspace(0, 1, 6))) if numeric
                 else np.arange(len(labels) + 1) - 0.5)
        if len(edges) < 2:
            edges = np.array([xv.min() - 0.5, xv.max() + 0.5])
        idx = np.clip(np.searchsorted(edges, xv, side="right") - 1, 0, len(edges) - 2)
        centres, rates, los, his = [], [], [], []
        for b in range(len(edges) - 1):
            m = idx == b
            if m.any():
                lo, hi = wilson(int(ok[m].sum()), int(m.sum()))
                centres.append(0.5 * (edges[b] + edges[b + 1]))
                rates.append(ok[m].mean())
                los.append(rates[-1] - lo)
                his.append(hi - rates[-1])
        ax.errorbar(centres, rates, yerr=[los, his], fmt="o-", capsize=3)
        ax.set_ylim(-0.05, 1.05)
        ax.set_title("success rate (95 % Wilson)", fontsize=8)
        for a, e in zip(axes[0][1:], errs):
            ys = np.array([_num(r.get(e)) if _num(r.get(e)) is not None else np.nan for r in rows])
            a.scatter(xv[ok], ys[ok], s=8, c="tab:blue", label="success")
            a.scatter(xv[~ok], ys[~ok], s=12, c="tab:red", marker="x", label="failed")
            a.set_title(e, fontsize=8)
        for a in axes[0]:
            a.set_xlabel(key, fontsize=8)
            if labels:
                a.set_xticks(range(len(labels)), labels, fontsize=7)
        fig.tight_layout()
        written.append(out_dir / f"vs_{_slug(key)}.png")
        fig.savefig(written[-1], dpi=90)
        plt.close(fig)
    return written
