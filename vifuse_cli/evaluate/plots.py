"""PNG plots of an evaluation (matplotlib, an optional extra: ``pip install vifuse[plots]``).

- ``errors_vs_time_<solver>.png``: per-window errors against time, one panel per error, with the
  excitation (|relative inertial acceleration| for coop, |a| for single) from mocap underneath:
  the layout of Fig. 7 in Martinelli, Oliva, Mourrain (RA-L 2019).
- ``error_distribution_<solver>.png``: box plots of each error per method.
- ``top_view.png``: both drones' mocap tracks seen from above, with the estimated positions of B2
  drawn from B1 (``p1 + R_W_B1 P^``) next to the true ones.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from vifuse_cli.evaluate.evaluation import ERRORS
from vifuse_cli.evaluate.report import LABELS
from vifuse_cli.evaluate.truth import NS, BodyTrack, TruthConfig, truth_at


def matplotlib_available() -> bool:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _log_if_wide(ax, values: np.ndarray) -> None:
    v = values[np.isfinite(values) & (values > 0)]
    if v.size >= 2 and v.max() / v.min() > 300:
        from matplotlib.ticker import NullFormatter, NullLocator

        ax.set_yscale("log")
        # minor log ticks with their labels are most of a figure's drawing time, and unreadable at this size
        ax.yaxis.set_minor_locator(NullLocator())
        ax.yaxis.set_minor_formatter(NullFormatter())


def plot_errors_vs_time(table: pd.DataFrame, solver: str, grid_s: np.ndarray, excitation: np.ndarray | None,
                        t0_s: float, path: Path) -> None:
    """Errors of every method against t_ref, with the excitation magnitude in the bottom panel."""
    plt = _pyplot()
    keys = [k for k in ERRORS[solver] if k != "velocity_mps"]
    rows = table[(table["solver"] == solver) & (table["status"] == "ok")]
    fig, axes = plt.subplots(len(keys) + 1, 1, figsize=(10, 1.9 * (len(keys) + 1)), sharex=True)
    for method, sub in rows.groupby("method", sort=True):
        t = sub["t_ref_ns"].to_numpy(dtype=float) * NS - t0_s
        order = np.argsort(t)
        for ax, k in zip(axes[:-1], keys, strict=True):
            ax.plot(t[order], sub[k].to_numpy(dtype=float)[order], ".-", ms=3, lw=0.8, label=method)
    for ax, k in zip(axes[:-1], keys, strict=True):
        ax.set_ylabel(LABELS[k])
        _log_if_wide(ax, rows[k].to_numpy(dtype=float))
        ax.grid(True, alpha=0.3)
    if len(rows):
        axes[0].legend(loc="upper right", fontsize="small", ncol=4)
    missing = table[(table["solver"] == solver) & ~table["has_truth"]].drop_duplicates("t_ref_ns")
    for t_miss in missing["t_ref_ns"].to_numpy(dtype=float) * NS - t0_s:
        for ax in axes:
            ax.axvline(t_miss, color="r", lw=0.6, alpha=0.5)
    ax = axes[-1]
    if excitation is not None and grid_s.size:
        ax.plot(grid_s - t0_s, excitation, "k-", lw=0.8)
    if len(missing):
        ax.plot([], [], "r-", lw=0.6, label="window without mocap truth")
        ax.legend(loc="upper right", fontsize="small")
    label = "|a2 - a1| m/s^2" if solver == "coop" else "|a| m/s^2"
    ax.set_ylabel(label)
    ax.set_xlabel("time s")
    ax.grid(True, alpha=0.3)
    fig.suptitle(f"{solver}: per-window errors and excitation")
    fig.subplots_adjust(left=0.1, right=0.97, bottom=0.06, top=0.94, hspace=0.25)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_error_distribution(table: pd.DataFrame, solver: str, path: Path) -> None:
    """One box plot per error, one box per method (evaluated windows only)."""
    plt = _pyplot()
    keys = [k for k in ERRORS[solver] if k != "velocity_mps"]
    rows = table[(table["solver"] == solver) & (table["status"] == "ok")]
    methods = sorted(rows["method"].unique()) or sorted(table[table["solver"] == solver]["method"].unique())
    ncol = min(3, len(keys))
    nrow = int(np.ceil(len(keys) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.2 * nrow), squeeze=False)
    for ax, k in zip(axes.flat, keys, strict=False):
        data = []
        for m in methods:
            sub = rows[rows["method"] == m]
            if k == "distance_pct":
                v = np.asarray([x for lst in sub["distance_pct_per_feature"] if lst is not None for x in lst], float)
            else:
                v = sub[k].to_numpy(dtype=float)
            data.append(v[np.isfinite(v)])
        if any(len(d) for d in data):
            ax.boxplot([d if len(d) else [np.nan] for d in data], showfliers=True)
            ax.set_xticks(range(1, len(methods) + 1), methods, rotation=20, fontsize="small")
            _log_if_wide(ax, np.concatenate([d for d in data if len(d)]))
        else:
            ax.text(0.5, 0.5, "no evaluated windows", ha="center", va="center", transform=ax.transAxes)
        ax.set_title(LABELS[k])
        ax.grid(True, axis="y", alpha=0.3)
    for ax in list(axes.flat)[len(keys):]:
        ax.axis("off")
    fig.suptitle(f"{solver}: error distribution per method")
    fig.subplots_adjust(left=0.08, right=0.97, bottom=0.12, top=0.86, hspace=0.55, wspace=0.3)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_top_view(table: pd.DataFrame, tracks: dict[str, BodyTrack], method: str | None, config: TruthConfig,
                  path: Path) -> None:
    """Mocap tracks (x, y) of every drone; estimated B2 positions ``p1 + R_W_B1 P^`` drawn from B1."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 7))
    for name, tr in tracks.items():
        if len(tr):
            step = max(1, len(tr) // 4000)
            ax.plot(tr.position[::step, 0], tr.position[::step, 1], "-", lw=0.8, label=f"{name} (mocap)")
    rows = table[(table["solver"] == "coop") & (table["status"] == "ok")]
    if method is not None:
        rows = rows[rows["method"] == method]
    for obs, sub in rows.groupby("observer", sort=True):
        if obs not in tracks:
            continue
        st = truth_at(tracks[obs], sub["t_ref_ns"].to_numpy(dtype=float) * NS, config)
        p_hat = sub[["est_px", "est_py", "est_pz"]].to_numpy(dtype=float)
        p_true = sub[["true_px", "true_py", "true_pz"]].to_numpy(dtype=float)
        est_w = st.position + np.einsum("nij,nj->ni", st.rotation, p_hat)
        true_w = st.position + np.einsum("nij,nj->ni", st.rotation, p_true)
        from matplotlib.collections import LineCollection

        # one artist for all the B1 -> estimated B2 segments (a line per window was most of the figure's drawing)
        ax.add_collection(LineCollection(np.stack([st.position[:, :2], est_w[:, :2]], axis=1), colors="0.6",
                                         linewidths=0.4))
        ax.plot(st.position[:, 0], st.position[:, 1], "k.", ms=3, label=f"B1 = {obs} at t_ref")
        ax.plot(true_w[:, 0], true_w[:, 1], "go", ms=4, mfc="none", label="B2 true")
        ax.plot(est_w[:, 0], est_w[:, 1], "rx", ms=4, label=f"B2 estimated ({method})")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x W m")
    ax.set_ylabel("y W m")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize="small", framealpha=0.7)  # "best" scans every plotted point
    ax.set_title("top view: mocap tracks and relative positions from B1")
    fig.subplots_adjust(left=0.12, right=0.97, bottom=0.08, top=0.94)
    fig.savefig(path, dpi=100)
    plt.close(fig)
