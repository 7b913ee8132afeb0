"""PNG plots of the approach and the insertion: the paper's Fig. 7 (estimated wrench), Fig. 8
(admittance errors) and Fig. 9 (alignment error)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_alignment(path: Path, t_s: np.ndarray, sigma1: np.ndarray, title: str) -> None:
    """Fig. 9: sigma1 of eq. (6) over time (log scale)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.2), dpi=100)
    ax.semilogy(t_s, np.maximum(sigma1, 1e-16))
    ax.set_xlabel("t [s]")
    ax.set_ylabel(r"$\sigma_1$ (eq. 6)")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_wrench(path: Path, t: np.ndarray, h: np.ndarray, h_true: np.ndarray | None) -> None:
    """Fig. 7: filtered estimated forces (a) and moments (b), task axes (z = hole axis)."""
    plt = _plt()
    fig, axes = plt.subplots(2, 1, figsize=(7, 5), dpi=100, sharex=True)
    for ax, sl, unit, name in ((axes[0], slice(0, 3), "N", "f"),
                               (axes[1], slice(3, 6), "N m", r"\mu")):
        for k, lab in enumerate("xyz"):
            ax.plot(t, h[:, sl][:, k], label=f"${name}_{lab}$ est.")
        if h_true is not None:
            for k, lab in enumerate("xyz"):
                ax.plot(t, h_true[:, sl][:, k], "--", lw=0.8, label=f"${name}_{lab}$ true")
        ax.set_ylabel(unit)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
    axes[0].set_title("Estimated external wrench (filtered), task frame")
    axes[1].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_admittance_error(path: Path, t: np.ndarray, x_d: np.ndarray, x_r: np.ndarray) -> None:
    """Fig. 8: x_d - x_r, position [mm] (a) and Euler angles [deg] (b)."""
    plt = _plt()
    e = x_d - x_r
    fig, axes = plt.subplots(2, 1, figsize=(7, 5), dpi=100, sharex=True)
    for k, lab in enumerate("xyz"):
        axes[0].plot(t, e[:, k] * 1e3, label=f"$\\Delta p_{lab}$")
        axes[1].plot(t, np.rad2deg(e[:, 3 + k]), label=f"$\\Delta\\phi_{k + 1}$")
    axes[0].set_ylabel("mm")
    axes[1].set_ylabel("deg")
    axes[1].set_xlabel("t [s]")
    axes[0].set_title("Admittance: desired minus reference pose")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
