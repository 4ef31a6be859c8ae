"""The error definitions of BENCHMARKS.md and their summary statistics (pure numpy, vectorized).

Cooperative (estimate ``^``, truth without):

- scale error %      ``100 | |P^| - |P| | / |P|``
- position error     ``|P^ - P|`` in m and ``100 |P^ - P| / |P|`` in %
- speed error %      ``100 |V^ - V| / |V|`` (and ``|V^ - V|`` in m/s: % explodes when |V| -> 0)
- rotation error deg angle of ``R^^T R``

Single agent: speed %, roll and pitch error deg (wrapped to [0, 180]), gravity direction error deg
(angle between chi^ and chi), distance error % per feature ``100 | |F^_k| - |F_k| | / |F_k|``.

Every function takes stacked inputs (leading dimension = windows) and returns NaN where an input is
NaN, so a missing truth can never turn into a zero error.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vifuse_cli.geometry import rotation_error_deg

Array = NDArray[np.float64]

STAT_KEYS = ("median", "mean", "rmse", "p90", "max")


def _norm(x: ArrayLike) -> Array:
    return np.linalg.norm(np.asarray(x, dtype=float), axis=-1)


def _ratio_pct(num: Array, den: Array) -> Array:
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0, 100.0 * num / np.where(den > 0, den, 1.0), np.nan)


def scale_error_pct(estimate: ArrayLike, truth: ArrayLike) -> Array:
    """``100 | |x^| - |x| | / |x|`` over the last axis (P for coop, F_k for single-agent features)."""
    return _ratio_pct(np.abs(_norm(estimate) - _norm(truth)), _norm(truth))


def position_error_m(estimate: ArrayLike, truth: ArrayLike) -> Array:
    """``|P^ - P|`` in metres."""
    return _norm(np.asarray(estimate, dtype=float) - np.asarray(truth, dtype=float))


def position_error_pct(estimate: ArrayLike, truth: ArrayLike) -> Array:
    """``100 |P^ - P| / |P|``."""
    return _ratio_pct(position_error_m(estimate, truth), _norm(truth))


def velocity_error_mps(estimate: ArrayLike, truth: ArrayLike) -> Array:
    """``|V^ - V|`` in m/s."""
    return position_error_m(estimate, truth)


def speed_error_pct(estimate: ArrayLike, truth: ArrayLike) -> Array:
    """``100 |V^ - V| / |V|`` (BENCHMARKS.md speed error)."""
    return _ratio_pct(velocity_error_mps(estimate, truth), _norm(truth))


def rotation_error(estimate: ArrayLike, truth: ArrayLike) -> Array:
    """Angle in degrees of ``R^^T R``; NaN where either matrix holds a NaN."""
    e = np.asarray(estimate, dtype=float)
    t = np.asarray(truth, dtype=float)
    bad = ~(np.all(np.isfinite(e), axis=(-1, -2)) & np.all(np.isfinite(t), axis=(-1, -2)))
    eye = np.broadcast_to(np.eye(3), e.shape)
    out = rotation_error_deg(np.where(bad[..., None, None], eye, e), np.where(bad[..., None, None], eye, t))
    return np.where(bad, np.nan, out)


def angle_difference_deg(estimate_rad: ArrayLike, truth_rad: ArrayLike) -> Array:
    """``|estimate - truth|`` in degrees, wrapped to [0, 180] (roll and pitch errors)."""
    d = np.asarray(estimate_rad, dtype=float) - np.asarray(truth_rad, dtype=float)
    wrapped = (d + np.pi) % (2 * np.pi) - np.pi
    return np.degrees(np.abs(wrapped))


def direction_error_deg(estimate: ArrayLike, truth: ArrayLike) -> Array:
    """Angle in degrees between two vectors (gravity direction error), robust near 0 and 180."""
    e = np.asarray(estimate, dtype=float)
    t = np.asarray(truth, dtype=float)
    cross = _norm(np.cross(e, t))
    dot = np.sum(e * t, axis=-1)
    return np.degrees(np.arctan2(cross, dot))


def summary_stats(values: ArrayLike) -> dict[str, float | int | None]:
    """{n, median, mean, rmse, p90, max} of the finite values; statistics are None when there are none."""
    v = np.asarray(values, dtype=float).reshape(-1)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"n": 0, **{k: None for k in STAT_KEYS}}
    return {
        "n": int(v.size),
        "median": float(np.median(v)),
        "mean": float(np.mean(v)),
        "rmse": float(np.sqrt(np.mean(v * v))),
        "p90": float(np.percentile(v, 90)),
        "max": float(np.max(v)),
    }
