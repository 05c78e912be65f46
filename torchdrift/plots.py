"""Figures of the paper, drawn from a run's own data with matplotlib (Agg backend)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np


def equilibrium_figure(radius, beta, r, path: str | Path, steering_deg: float) -> Path:
    """Paper Fig. 3: equilibrium ``beta`` (deg) and ``r`` (rad/s) over the radius ``R`` (m)."""
    path = Path(path)
    fig, ax1 = plt.subplots(figsize=(6, 3.6))
    ax1.plot(radius, np.degrees(beta), "o-", color="tab:blue", label=r"$\beta^{eq}$")
    ax1.set_xlabel("R (m)")
    ax1.set_ylabel(r"$\beta^{eq}$ (deg)", color="tab:blue")
    ax2 = ax1.twinx()
    ax2.plot(radius, r, "s-", color="tab:red", label=r"$r^{eq}$")
    ax2.set_ylabel(r"$r^{eq}$ (rad/s)", color="tab:red")
    ax1.set_title(rf"Drift equilibria, $\delta^{{eq}}$ = {steering_deg:g} deg")
    ax1.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
