"""Figures of the paper, drawn from a run's own data with matplotlib (Agg backend)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from torchdrift._io import atomic_write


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
    return _save(fig, path)


def _save(fig, path) -> Path:
    path = Path(path)
    fig.tight_layout()
    atomic_write(path, lambda fh: fig.savefig(fh, dpi=120, format=path.suffix[1:]))
    plt.close(fig)
    return path


def trajectory_figure(track_xy, first_xy, last_xy, first_lap: int, last_lap: int,
                      path) -> Path:
    """Paper Fig. 4: lap ``first_lap`` (blue) and ``last_lap`` (red) over the reference."""
    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    ax.plot(track_xy[:, 0], track_xy[:, 1], ":", color="goldenrod", lw=2, label="reference")
    ax.plot(first_xy[:, 0], first_xy[:, 1], color="tab:blue", label=f"lap {first_lap} (nominal)")
    ax.plot(last_xy[:, 0], last_xy[:, 1], color="tab:red", label=f"lap {last_lap} (GP)")
    ax.set_aspect("equal")
    ax.set_xlabel("X (m)")
    ax.set_ylabel("Y (m)")
    ax.legend(loc="best")
    ax.grid(alpha=0.3)
    return _save(fig, path)


def lateral_error_figure(laps: list[tuple[int, np.ndarray, np.ndarray]], path) -> Path:
    """Paper Fig. 5: lateral error over the lap progress for every lap ``(lap, s, e)``."""
    fig, ax = plt.subplots(figsize=(7, 3.6))
    cmap = plt.get_cmap("viridis", max(2, len(laps)))
    for i, (lap, s, e) in enumerate(laps):
        ax.plot(s, e, color=cmap(i), label=f"lap {lap}")
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xlabel("distance along the lap (m)")
    ax.set_ylabel("lateral error e (m)")
    ax.legend(ncol=3, fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def cost_figure(laps: list[tuple[int, np.ndarray, np.ndarray]], path) -> Path:
    """Paper Fig. 6: equilibrium-tracking cost over time, one colour per lap, and its mean."""
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9, 3.4), gridspec_kw={"width_ratios": [3, 1]})
    cmap = plt.get_cmap("viridis", max(2, len(laps)))
    for i, (lap, t, c) in enumerate(laps):
        ax1.plot(t, c, color=cmap(i), lw=0.8, label=f"lap {lap}")
    ax1.set_xlabel("time (s)")
    ax1.set_ylabel(r"$\|x-x_{ref}\|^2_Q + \|u-u_{ref}\|^2_R$")
    ax1.set_yscale("log")
    ax1.legend(ncol=3, fontsize=8)
    ax2.bar([lap for lap, _, _ in laps], [float(np.mean(c)) for _, _, c in laps],
            color=[cmap(i) for i in range(len(laps))])
    ax2.set_xlabel("lap")
    ax2.set_ylabel("average cost")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
    return _save(fig, path)


def compensation_figure(t, model_error, gp_mean, gp_std, lap: int, path) -> Path:
    """Paper Fig. 7: nominal model error (dots), GP compensation (line) and 95 % band."""
    names = [r"$V$ (m/s)", r"$\beta$ (rad)", r"$r$ (rad/s)"]
    fig, axes = plt.subplots(3, 1, figsize=(7, 6.5), sharex=True)
    for d, ax in enumerate(axes):
        ax.fill_between(t, gp_mean[:, d] - 1.96 * gp_std[:, d], gp_mean[:, d] + 1.96 * gp_std[:, d],
                        color="lightblue", alpha=0.7, label="95 % interval")
        ax.plot(t, model_error[:, d], "k.", ms=3, label="nominal model error")
        ax.plot(t, gp_mean[:, d], color="tab:red", label="GP compensation")
        ax.set_ylabel(names[d])
        ax.grid(alpha=0.3)
    axes[0].set_title(f"one-step residual, lap {lap}")
    axes[0].legend(fontsize=8, ncol=3)
    axes[-1].set_xlabel("time (s)")
    return _save(fig, path)


def timing_figure(laps, admm_ms, ipopt_ms, path) -> Path:
    """Paper Fig. 8: median solve time per lap, ADMM-iLQR vs IPOPT (if measured)."""
    fig, ax = plt.subplots(figsize=(6, 3.4))
    ax.plot(laps, admm_ms, "o-", label="ADMM-iLQR (this package)")
    if ipopt_ms is not None and np.isfinite(ipopt_ms).all():
        ax.plot(laps, ipopt_ms, "s-", label="CasADi + IPOPT")
    ax.set_xlabel("lap")
    ax.set_ylabel("median solve time per step (ms)")
    ax.legend()
    ax.grid(alpha=0.3)
    return _save(fig, path)


def friction_figure(t, road, arms: list[tuple[str, np.ndarray]], path) -> Path:
    """The controller's friction estimate over time ``t [T]`` (s), one line per arm
    ``(name, estimate [T])``, against the road's friction ``road [T]`` (dashed)."""
    fig, ax = plt.subplots(figsize=(7, 3.4))
    ax.plot(t, road, "k--", lw=1, label="road (plant)")
    for name, estimate in arms:
        ax.plot(t, estimate, lw=1.2, label=f"estimate, {name}")
    ax.set_xlabel("time (s)")
    ax.set_ylabel(r"friction $\mu$")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def arm_comparison_figure(mu: list[float], laps: list[list[dict]],
                          nominal_laps: list[list[dict]], path,
                          key: str = "rmse_lateral_m") -> Path:
    """RMSE lateral error per lap of the GP arm (solid) and its nominal twin (dashed), one
    colour per friction; a line that ends early is an arm that failed."""
    fig, ax = plt.subplots(figsize=(7, 3.8))
    cmap = plt.get_cmap("tab10")
    for i, (m, gp, nom) in enumerate(zip(mu, laps, nominal_laps)):
        for arm, style, name in ((gp, "-o", "GP"), (nom, "--s", "nominal")):
            ax.plot([r["lap"] for r in arm], [r[key] for r in arm], style, color=cmap(i % 10),
                    label=f"mu = {m:.2f} {name}", ms=4)
    ax.set_xlabel("lap")
    ax.set_ylabel("RMSE lateral error (m)" if key == "rmse_lateral_m" else key)
    ax.set_title("GP arm vs nominal arm (same plant, track and start)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2, loc="best")
    return _save(fig, path)


def _distinct(summaries: list[dict], key: str | None) -> dict[str, object]:
    """The values of parameter ``key`` in the set, each once and in order, keyed by their
    ``repr`` (lists, a track's waypoints, are not hashable)."""
    return {repr(s["parameters"].get(key)): s["parameters"].get(key) for s in summaries}


def _varying(summaries: list[dict], keys: list[str]) -> list[str]:
    """The parameters that take more than one value in the set."""
    return [k for k in keys if len(_distinct(summaries, k)) > 1]


def _tick_labels(summaries: list[dict], key: str | None) -> list[str]:
    """The distinct values of parameter ``key`` in the set, in order, as short labels
    (:func:`~torchdrift.sim.scenario_set.short_value`: a track's waypoints as their number),
    numbered where two values would read the same."""
    from torchdrift.sim.scenario_set import short_value

    labels = ["" if v is None else short_value(v) for v in _distinct(summaries, key).values()]
    return [f"{text} #{i + 1}" if labels.count(text) > 1 else text
            for i, text in enumerate(labels)]


def scenario_map_figure(summaries: list[dict], keys: list[str], path) -> Path:
    """A scenario set at a glance, over its first two varying parameters (cells average
    the scenarios that differ in the other ones): the GP arm's RMSE over its laps >= 2,
    the controlled ratio GP / nominal arm, and the share of scenarios whose GP arm and
    whose nominal arm failed. Grey: no finished lap to show."""
    varying = _varying(summaries, keys)
    x_key, y_key, *others = [*varying, None, None][: max(len(varying), 2)]
    xs, ys = (list(_distinct(summaries, k)) for k in (x_key, y_key))

    def grid(value):
        total, count = np.zeros((len(ys), len(xs))), np.zeros((len(ys), len(xs)))
        for s in summaries:
            v = value(s)
            if v is None:
                continue
            i = ys.index(repr(s["parameters"].get(y_key)))
            j = xs.index(repr(s["parameters"].get(x_key)))
            total[i, j] += v
            count[i, j] += 1
        with np.errstate(invalid="ignore"):
            return np.where(count > 0, total / np.maximum(count, 1), np.nan)

    controlled = lambda s: (s["comparison"] or {}).get("controlled", {}).get(  # noqa: E731
        "rmse_lateral_m")
    panels = [("GP arm RMSE, laps >= 2 (m)", grid(lambda s: s["gp_rmse_later_laps_m"]),
               "viridis", None),
              ("GP / nominal RMSE (controlled)", grid(controlled), "RdBu_r", (0.5, 1.5)),
              ("GP arm failed (share)", grid(lambda s: float(s["failure"] is not None)),
               "Reds", (0, 1))]
    if any(s["nominal_failure"] is not None or s["nominal_laps"] for s in summaries):
        panels.append(("nominal arm failed (share)",
                       grid(lambda s: float(s["nominal_failure"] is not None)), "Reds", (0, 1)))
    fig, axes = plt.subplots(1, len(panels), figsize=(3.6 * len(panels), 3.4), squeeze=False)
    for ax, (title, values, cmap, limits) in zip(axes[0], panels):
        cm = plt.get_cmap(cmap).with_extremes(bad="0.85")
        vmin, vmax = limits or (np.nanmin(values) if np.isfinite(values).any() else 0,
                                np.nanmax(values) if np.isfinite(values).any() else 1)
        im = ax.imshow(np.ma.masked_invalid(values), cmap=cm, vmin=vmin, vmax=vmax,
                       origin="lower", aspect="auto")
        for (i, j), v in np.ndenumerate(values):
            if np.isfinite(v):
                ax.text(j, i, f"{v:.2f}", ha="center", va="center", fontsize=7)
        ax.set_xticks(range(len(xs)), _tick_labels(summaries, x_key), fontsize=7)
        ax.set_yticks(range(len(ys)), _tick_labels(summaries, y_key), fontsize=7)
        ax.set_xlabel(x_key or "")
        ax.set_ylabel(y_key or "")
        ax.set_title(title, fontsize=9)
        fig.colorbar(im, ax=ax, shrink=0.8)
    if others:
        fig.suptitle(f"each cell: the mean over {', '.join(others)}", fontsize=9)
    return _save(fig, path)
