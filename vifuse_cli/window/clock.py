"""Clock alignment: each agent's IMU clock to the motion-capture clock (rig ``clock: per-agent``).

The angular-rate magnitude ``|w|`` does not depend on the frame it is expressed in, so the gyro's
``|w_B|`` and the rate derived from the mocap orientations of the rigid body M (``|w_M| = |w_B|``,
M is rigidly mounted on B) are the same signal, shifted by the clock offset. Convention::

    t_mocap = t_imu + offset

Estimation (:func:`estimate_clock_offset`, pure): both magnitudes are resampled on a common uniform
grid, the normalized cross-correlation is evaluated for every grid lag within ``max_offset_s``, and
the best lag is refined continuously (bounded scalar search on the correlation with the IMU signal
linearly interpolated at the exact shifted times, sub-sample).

Camera time shifts: bearings from ``detect`` are already in the observer's IMU clock
(``t_ns = t_cam + timeshift_cam_imu``, schemas/bearings.schema.json), as are external bearings, so
shifting an agent's clock shifts its IMU samples and the bearings it observed by the same offset.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]
NS = 1e-9


@dataclass(frozen=True)
class ClockOffset:
    """Estimated ``offset_s`` (``t_mocap = t_imu + offset``) and how much to trust it.

    ``correlation``: normalized cross-correlation at the optimum (1 = identical shapes);
    ``second_peak``: the highest other local maximum of the correlation over the lags, more than
    ``exclusion_s`` away (NaN if none; a clear estimate has ``correlation`` well above it);
    ``overlap_s``: seconds of signal used; ``grid_hz``: coarse grid rate.
    """

    offset_s: float
    correlation: float
    second_peak: float
    overlap_s: float
    grid_hz: float
    method: str = "gyro-mocap rate cross-correlation"

    @property
    def offset_ns(self) -> int:
        return round(self.offset_s * 1e9)

    def as_dict(self) -> dict:
        d = asdict(self)
        d["offset_ns"] = self.offset_ns
        return d


def mocap_rate_magnitude(t_ns: ArrayLike, quat_xyzw: ArrayLike) -> tuple[NDArray[np.int64], Array]:
    """``|w|`` (rad/s) from orientations by central differences: the angle of ``q_k-1^-1 q_k+1`` over
    ``t_k+1 - t_k-1``, at the inner sample times (n - 2 values)."""
    t = np.asarray(t_ns, dtype=np.int64)
    q = np.asarray(quat_xyzw, dtype=float)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    a, b = q[:-2], q[2:]
    # relative rotation a^-1 b: vector part and scalar part
    aw, av = a[:, 3], -a[:, :3]
    bw, bv = b[:, 3], b[:, :3]
    rw = aw * bw - np.sum(av * bv, axis=1)
    rv = aw[:, None] * bv + bw[:, None] * av + np.cross(av, bv)
    angle = 2.0 * np.arctan2(np.linalg.norm(rv, axis=1), np.abs(rw))
    dt = (t[2:] - t[:-2]) * NS
    return t[1:-1], angle / dt


def _normalized(x: Array) -> Array:
    x = x - x.mean()
    s = np.linalg.norm(x)
    return x / s if s > 0 else x


def _correlation(imu_t: Array, imu_rate: Array, grid: Array, mocap_on_grid: Array, offset: float) -> float:
    """Normalized correlation of the mocap rate on ``grid`` with the IMU rate at ``grid - offset``."""
    shifted = grid - offset
    ok = (shifted >= imu_t[0]) & (shifted <= imu_t[-1])
    if ok.sum() < 10:
        return -1.0
    a = _normalized(np.interp(shifted[ok], imu_t, imu_rate))
    b = _normalized(mocap_on_grid[ok])
    return float(np.dot(a, b))


def estimate_clock_offset(imu_t_ns: ArrayLike, gyro: ArrayLike, mocap_t_ns: ArrayLike, mocap_quat_xyzw: ArrayLike,
                          max_offset_s: float = 0.5, grid_hz: float = 200.0,
                          exclusion_s: float = 0.05) -> ClockOffset:
    """Clock offset of one agent's IMU to the mocap clock (module docstring); pure.

    Parameters
    ----------
    imu_t_ns, gyro : IMU sample times (IMU clock) and angular rates (N, 3).
    mocap_t_ns, mocap_quat_xyzw : mocap times (mocap clock) and orientations R_W_M (M, 4).
    max_offset_s : search range ``[-max, +max]``.
    """
    imu_t_ns = np.asarray(imu_t_ns, dtype=np.int64)
    t_ref = int(imu_t_ns[0])
    imu_t = (imu_t_ns - t_ref) * NS
    imu_rate = np.linalg.norm(np.asarray(gyro, dtype=float), axis=1)
    m_t_ns, m_rate = mocap_rate_magnitude(mocap_t_ns, mocap_quat_xyzw)
    m_t = (m_t_ns - t_ref) * NS
    if len(m_t) < 10 or len(imu_t) < 10:
        raise ValueError("too few samples to estimate a clock offset (need >= 10 IMU and mocap samples)")
    # grid in the mocap clock, inside the mocap span and inside the IMU span for every candidate lag
    lo = max(m_t[0], imu_t[0] + max_offset_s)
    hi = min(m_t[-1], imu_t[-1] - max_offset_s)
    if hi - lo < 4 * max_offset_s:
        lo, hi = m_t[0], m_t[-1]
    step = 1.0 / grid_hz
    grid = np.arange(lo, hi, step)
    if len(grid) < 20:
        raise ValueError(f"IMU and mocap overlap for only {max(hi - lo, 0):.2f} s: cannot estimate a clock offset")
    mocap_on_grid = np.interp(grid, m_t, m_rate)
    lags = np.arange(-np.floor(max_offset_s * grid_hz), np.floor(max_offset_s * grid_hz) + 1) * step
    scores = np.array([_correlation(imu_t, imu_rate, grid, mocap_on_grid, lag) for lag in lags])
    best = int(np.argmax(scores))
    from scipy.optimize import minimize_scalar  # lazy: only a per-agent clock needs it (0.5 s import)

    res = minimize_scalar(lambda o: -_correlation(imu_t, imu_rate, grid, mocap_on_grid, o),
                          bounds=(lags[best] - 1.5 * step, lags[best] + 1.5 * step), method="bounded",
                          options={"xatol": 1e-6})
    offset = float(res.x)
    corr = -float(res.fun)
    inner = np.zeros(len(scores), dtype=bool)
    inner[1:-1] = (scores[1:-1] >= scores[:-2]) & (scores[1:-1] >= scores[2:])
    others = inner & (np.abs(lags - offset) > exclusion_s)
    second = float(scores[others].max()) if others.any() else float("nan")
    return ClockOffset(offset_s=offset, correlation=corr, second_peak=second, overlap_s=float(hi - lo),
                       grid_hz=grid_hz)
