"""A mocap file's position unit and quaternion order, checked against the agent's IMU (pure functions).

A pose CSV states its units and its quaternion order only through its header, and writers get both wrong:
positions in millimetres under EuRoC's ``p_RS_R_x [m]``, or ``x, y, z, w`` written under EuRoC's w-first
names ``q_RS_w, q_RS_x ...``. Either makes the truth wrong by orders of magnitude (or by rotations that
change from sample to sample) while every stage exits 0. The IMU recorded the same motion, so the data
can tell:

- **Position unit** (:func:`position_unit_misfits`). The mocap acceleration ``a`` (second divided
  differences over ``ACCEL_STEP_S``) read in unit ``u`` and the accelerometer's specific force ``f``
  averaged with the same (hat) kernel must agree in magnitude, ``|u a - g_W| = |f|``, for every sample.
  The comparison is between their distributions (quantiles ``UNIT_QUANTILES``), so it needs no common
  clock, no rotation and no ``T_B_M``. Gravity fixes the scale: read in metres, millimetre positions give
  ``|a - g_W|`` a thousand times the true dynamics, at least the mocap noise's second differences
  (0.3 mm at 120 Hz: 0.07 m/s^2, i.e. 70 m/s^2 read as metres), while the accelerometer says ``|f|`` ~ g.
  A metre file's misfit is what the two estimates leave: mocap noise (0.07-0.7 m/s^2 at 0.3-3 mm), the
  kernel averaging a rotating body frame (< 0.2 m/s^2 below 3 rad/s), accelerometer bias and scale
  (< 0.3), and, without a common clock, different flight phases in the two spans (a few m/s^2).
- **Quaternion order** (:func:`quaternion_order_misfits`), for the order as read and the other one:
  *gravity*: the mean up direction in B seen by the mocap, ``mean R_W_B^T e_z``, against the
  accelerometer's ``mean f / g`` (no clock needed; 0.0-0.1 for the right order, whatever the motion,
  as ``mean R_W_B^T a`` is small against g); *gyro*: the mocap's rotation increments over
  ``GYRO_STEP_S``, ``log(R_W_B(t)^T R_W_B(t + step))``, against the integrated gyro, on the IMU clock
  after a clock offset estimate from the rate magnitudes (:func:`stream_offset`, which does not depend on
  the order; within +-0.5 s, as the window stage's); needs the streams to overlap in time and the body
  to rotate.
- With the clocks aligned, the unit is also checked per sample, ``|u a - g_W - R_W_B f|``
  (:func:`position_unit_vector_misfits`): first order in the horizontal accelerations too, which the
  magnitudes are not, so it tells cm from mm on a level flight.

Exchanging the quaternion's scalar and vector parts changes what every sample means, but not the angle
between consecutive samples (``|q_i . q_j|`` is invariant under any fixed permutation), which is why
the rate *magnitudes* cannot tell the orders apart and the vectors are compared.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vifuse_cli.geometry import quat_to_matrix, so3_log

Array = NDArray[np.float64]
NS = 1e-9

POSITION_FACTORS = {"m": 1.0, "cm": 1e-2, "mm": 1e-3}
ACCEL_STEP_S = 0.1  # s, half-width of the second differences (and of the accelerometer's hat kernel)
UNIT_QUANTILES = (0.1, 0.5, 0.9)
UNIT_ACCEPT = 3.0  # m/s^2: largest quantile misfit of a unit that fits (see the module docstring)
UNIT_REJECT = 10.0  # m/s^2 (~1 g): smallest misfit of the metre reading for another unit to be taken
MIN_SAMPLES = 50  # accelerations (or rotation increments) needed on each side for a verdict

GYRO_STEP_S = 0.1  # s, span of the rotation increments compared with the integrated gyro
GYRO_MIN_INCREMENT = 0.02  # rad: increments smaller than this (below 0.2 rad/s) are not compared
MAX_PAIRS = 20000  # rotation increments (and samples of the mean up direction) used at most
GYRO_SEGMENT_S = 600.0  # s: the gyro check uses at most this much of the overlap (its middle)
GYRO_MIN_CORRELATION = 0.8  # rate-magnitude correlation needed to trust the latency (and the gyro check)
ORDER_FIT = {"gravity": 0.25, "gyro": 0.3}  # misfit of an order that fits
ORDER_MISFIT = {"gravity": 0.5, "gyro": 0.6}  # misfit of an order that does not


@dataclass(frozen=True)
class ImuSamples:
    """One agent's IMU on its own clock: times (ns), gyro (rad/s) and accelerometer (m/s^2), sorted."""

    t_ns: NDArray[np.int64]
    gyro: Array
    accel: Array


def _cumulative(t: Array, x: Array) -> Array:
    """Trapezoidal running integral of ``x`` (n, d) over ``t`` (n,), starting at 0."""
    out = np.zeros_like(x)
    out[1:] = np.cumsum(0.5 * (x[1:] + x[:-1]) * np.diff(t)[:, None], axis=0)
    return out


def _interp_rows(t_query: Array, t: Array, x: Array) -> Array:
    return np.column_stack([np.interp(t_query, t, x[:, k]) for k in range(x.shape[1])])


def mocap_accelerations(t_s: Array, position: Array, step: float = ACCEL_STEP_S) -> tuple[NDArray[np.intp], Array]:
    """Second divided differences ``2 [(p+ - p)/(t+ - t) - (p - p-)/(t - t-)] / (t+ - t-)`` with ``t-`` and
    ``t+`` the samples nearest ``t -+ step`` (within 1.5 ``step``), every ``step / 2``: the centre samples'
    indices (k,) and the accelerations (k, 3)."""
    n = t_s.size
    if n < 5:
        return np.empty(0, np.intp), np.empty((0, 3))
    dt = float(np.median(np.diff(t_s)))
    stride = max(1, int(round(0.5 * step / max(dt, 1e-9))))
    centre = np.arange(0, n, stride)
    lo = np.searchsorted(t_s, t_s[centre] - step, side="right") - 1
    hi = np.searchsorted(t_s, t_s[centre] + step, side="left")
    ok = (lo >= 0) & (hi < n)
    centre, lo, hi = centre[ok], lo[ok], hi[ok]
    before, after = t_s[centre] - t_s[lo], t_s[hi] - t_s[centre]
    ok = (before > 0.5 * step) & (before < 1.5 * step) & (after > 0.5 * step) & (after < 1.5 * step)
    centre, lo, hi, before, after = centre[ok], lo[ok], hi[ok], before[ok], after[ok]
    slope_after = (position[hi] - position[centre]) / after[:, None]
    slope_before = (position[centre] - position[lo]) / before[:, None]
    return centre, 2.0 * (slope_after - slope_before) / (before + after)[:, None]


def hat_mean_specific_force(imu: ImuSamples, centre_s: Array, step: float = ACCEL_STEP_S) -> Array:
    """The accelerometer averaged with the hat kernel of half-width ``step`` (the kernel of a second
    difference; computed as the second difference of its double integral) at ``centre_s`` (s since the
    first IMU sample): (k, 3), NaN where the kernel leaves the IMU span or covers an IMU gap (> 5 median
    intervals)."""
    t = (imu.t_ns - imu.t_ns[0]) * NS
    out = np.full((centre_s.size, 3), np.nan)
    if t.size < 10:
        return out
    mean = imu.accel.mean(axis=0)
    f2 = _cumulative(t, _cumulative(t, imu.accel - mean))
    ok = (centre_s - step >= t[0]) & (centre_s + step <= t[-1])
    dt = np.diff(t)
    gap = np.concatenate([[0], np.cumsum(dt > 5.0 * float(np.median(dt)))])
    c = centre_s[ok]
    ok[ok] = gap[np.searchsorted(t, c + step)] == gap[np.searchsorted(t, c - step, side="right") - 1]
    c = centre_s[ok]
    at, lo, hi = (_interp_rows(x, t, f2) for x in (c, c - step, c + step))
    out[ok] = mean + ((hi - at) - (at - lo)) / step**2
    return out


def imu_mean_specific_force(imu: ImuSamples, span_s: tuple[float, float] | None = None,
                            step: float = ACCEL_STEP_S) -> Array:
    """The accelerometer averaged with the hat kernel of :func:`mocap_accelerations` (the second divided
    difference of its double integral), every ``step / 2`` within ``span_s`` (s on the IMU clock, default
    all), skipping kernels that cover an IMU gap (> 5 median intervals): (k, 3), in B."""
    t = (imu.t_ns - imu.t_ns[0]) * NS
    if t.size < 10:
        return np.empty((0, 3))
    first, last = (t[0], t[-1]) if span_s is None else (span_s[0] - imu.t_ns[0] * NS, span_s[1] - imu.t_ns[0] * NS)
    first, last = max(first, t[0]) + step, min(last, t[-1]) - step
    if last <= first:
        return np.empty((0, 3))
    force = hat_mean_specific_force(imu, np.arange(first, last, 0.5 * step), step)
    return force[np.isfinite(force[:, 0])]


def position_unit_misfits(t_ns: NDArray[np.int64], position: Array, imu: ImuSamples, gravity: float,
                          common_span: bool) -> dict[str, float] | None:
    """Per candidate unit (``m``, ``cm``, ``mm``) the largest difference (m/s^2) between the quantiles
    ``UNIT_QUANTILES`` of ``|u a - g_W|`` (mocap, :func:`mocap_accelerations`) and of ``|f|``
    (:func:`imu_mean_specific_force`). ``common_span``: the streams share a clock, so only their overlap is
    compared. None when either side has fewer than ``MIN_SAMPLES`` values."""
    t_s = (np.asarray(t_ns, dtype=np.int64) - int(imu.t_ns[0])) * NS
    p = np.asarray(position, dtype=float)
    span = None
    if common_span:
        lo, hi = max(t_s[0], 0.0), min(t_s[-1], (imu.t_ns[-1] - imu.t_ns[0]) * NS)
        if hi - lo < 10 * ACCEL_STEP_S:
            return None
        inside = (t_s >= lo) & (t_s <= hi)
        t_s, p = t_s[inside], p[inside]
        span = (lo + imu.t_ns[0] * NS, hi + imu.t_ns[0] * NS)
    _, acc = mocap_accelerations(t_s, p)
    force = np.linalg.norm(imu_mean_specific_force(imu, span), axis=1)
    if acc.shape[0] < MIN_SAMPLES or force.size < MIN_SAMPLES:
        return None
    g_w = np.array([0.0, 0.0, -float(gravity)])
    q_imu = np.quantile(force, UNIT_QUANTILES)
    return {unit: float(np.max(np.abs(np.quantile(np.linalg.norm(factor * acc - g_w, axis=1), UNIT_QUANTILES)
                                      - q_imu)))
            for unit, factor in POSITION_FACTORS.items()}


def position_unit_vector_misfits(t_ns: NDArray[np.int64], position: Array, quat_xyzw: Array, r_b_m: Array,
                                 imu: ImuSamples, gravity: float, offset_s: float) -> dict[str, float] | None:
    """With the clocks aligned (``t_imu = t_mocap - offset_s``, :func:`stream_offset`): per unit the RMS over
    time of ``|u a - g_W - R_W_B f|`` (m/s^2; ``a`` as in :func:`mocap_accelerations`, ``f`` the
    accelerometer with the same kernel at the same times, ``R_W_B`` from the mocap and ``r_b_m``). First
    order in every component of the acceleration, where the magnitudes of :func:`position_unit_misfits` are
    first order only in the vertical one: this is what tells cm from mm on a level flight, where
    ``|u a - g_W|`` is ~g for both. None with fewer than ``MIN_SAMPLES``."""
    t_s = (np.asarray(t_ns, dtype=np.int64) - int(imu.t_ns[0])) * NS - offset_s
    centre, acc = mocap_accelerations(t_s, np.asarray(position, dtype=float))
    force = hat_mean_specific_force(imu, t_s[centre])
    ok = np.isfinite(force[:, 0])
    if ok.sum() < MIN_SAMPLES:
        return None
    rot = _body_rotations(np.asarray(quat_xyzw, dtype=float)[centre[ok]], r_b_m)
    imu_acc = np.einsum("nij,nj->ni", rot, force[ok]) + np.array([0.0, 0.0, -float(gravity)])
    return {unit: float(np.sqrt(np.mean(np.sum((factor * acc[ok] - imu_acc) ** 2, axis=1))))
            for unit, factor in POSITION_FACTORS.items()}


def decide_position_unit(misfits: dict[str, float] | None,
                         vector_misfits: dict[str, float] | None = None) -> str | None:
    """The unit the data show, when they show clearly that it is not metres: the metre reading misfits by
    over ``UNIT_REJECT`` and another unit by under ``UNIT_ACCEPT`` and a quarter of that. Among the units that
    fit, the one with the smallest ``vector_misfits`` when it is under half of the others' (else, without
    them, the best misfit when under a quarter of the others'). Returns None (metres stand) or the unit, or
    ``"ambiguous"`` when not metres but cm and mm cannot be told apart."""
    if not misfits:
        return None
    others = {u: v for u, v in misfits.items() if u != "m"}
    best = min(others, key=others.__getitem__)
    if not (misfits["m"] > UNIT_REJECT and others[best] < UNIT_ACCEPT and 4 * others[best] < misfits["m"]):
        return None
    fitting = [u for u, v in others.items() if v < UNIT_ACCEPT]
    if len(fitting) == 1:
        return fitting[0]
    if vector_misfits:
        ranked = sorted(fitting, key=vector_misfits.__getitem__)
        if 2 * vector_misfits[ranked[0]] < vector_misfits[ranked[1]]:
            return ranked[0]
        return "ambiguous"
    ranked = sorted(fitting, key=others.__getitem__)
    return ranked[0] if 4 * others[ranked[0]] < others[ranked[1]] else "ambiguous"


def other_order(quat_xyzw: Array, read_as: str) -> Array:
    """The quaternions (xyzw) the same four file columns give when read in the other order: ``read_as`` is
    how they were read (``wxyz``: the first column as w, as EuRoC's names say; ``xyzw``: as x)."""
    q = np.asarray(quat_xyzw, dtype=float)
    columns = q[:, [3, 0, 1, 2]] if read_as == "wxyz" else q  # the four columns in file order
    return columns if read_as == "wxyz" else columns[:, [1, 2, 3, 0]]


def _body_rotations(quat_xyzw: Array, r_b_m: Array) -> Array:
    return quat_to_matrix(quat_xyzw) @ np.asarray(r_b_m, dtype=float).T  # R_W_B = R_W_M R_B_M^T


def gravity_misfit(quat_xyzw: Array, r_b_m: Array, imu: ImuSamples, gravity: float) -> float:
    """``|mean R_W_B^T e_z - mean f / g|``: the mocap's mean up direction in B against the accelerometer's."""
    q = np.asarray(quat_xyzw, dtype=float)
    q = q[:: max(1, q.shape[0] // MAX_PAIRS)]  # a mean: evenly spread samples are as good as all
    up_mocap = _body_rotations(q, r_b_m)[:, 2, :].mean(axis=0)
    return float(np.linalg.norm(up_mocap - imu.accel.mean(axis=0) / float(gravity)))


def gyro_misfit(t_ns: NDArray[np.int64], quat_xyzw: Array, r_b_m: Array, imu: ImuSamples,
                offset_s: float) -> float | None:
    """Median ``|theta_mocap - theta_gyro|`` over median ``|theta_gyro|`` of the rotation increments over
    ``GYRO_STEP_S`` (``theta_mocap = log(R_i^T R_j)`` in B, ``theta_gyro`` the gyro's integral between the
    same times on the IMU clock, ``t_imu = t_mocap - offset_s``), over increments above
    ``GYRO_MIN_INCREMENT``; None with fewer than ``MIN_SAMPLES`` of them."""
    t_imu = (imu.t_ns - imu.t_ns[0]) * NS
    t = (np.asarray(t_ns, dtype=np.int64) - int(imu.t_ns[0])) * NS - offset_s
    inside = (t >= t_imu[0]) & (t <= t_imu[-1])
    t, q = t[inside], np.asarray(quat_xyzw, dtype=float)[inside]
    if t.size < MIN_SAMPLES:
        return None
    stride = max(1, int(round(0.5 * GYRO_STEP_S / float(np.median(np.diff(t))))),
                 int(np.ceil(t.size / MAX_PAIRS)))  # increments every half step, at most MAX_PAIRS
    i = np.arange(0, t.size, stride)
    j = np.searchsorted(t, t[i] + GYRO_STEP_S, side="left")
    i, j = i[j < t.size], j[j < t.size]
    ok = (t[j] - t[i]) < 1.5 * GYRO_STEP_S
    i, j = i[ok], j[ok]
    angle = _cumulative(t_imu, imu.gyro)
    theta_gyro = _interp_rows(t[j], t_imu, angle) - _interp_rows(t[i], t_imu, angle)
    moving = np.linalg.norm(theta_gyro, axis=1) > GYRO_MIN_INCREMENT
    if moving.sum() < MIN_SAMPLES:
        return None
    i, j, theta_gyro = i[moving], j[moving], theta_gyro[moving]
    theta_mocap = so3_log(np.swapaxes(_body_rotations(q[i], r_b_m), 1, 2) @ _body_rotations(q[j], r_b_m))
    return float(np.median(np.linalg.norm(theta_mocap - theta_gyro, axis=1))
                 / np.median(np.linalg.norm(theta_gyro, axis=1)))


def _middle_segment(t_ns: NDArray[np.int64], imu: ImuSamples) -> tuple[NDArray[np.bool_], ImuSamples] | None:
    """The mocap samples within the middle ``GYRO_SEGMENT_S`` of the overlap, and the IMU around them."""
    lo, hi = max(t_ns[0], imu.t_ns[0]), min(t_ns[-1], imu.t_ns[-1])
    if (hi - lo) * NS < 5.0:
        return None
    middle, half = (lo + hi) // 2, int(0.5 * GYRO_SEGMENT_S * 1e9)
    m_sel = (t_ns >= max(lo, middle - half)) & (t_ns <= min(hi, middle + half))
    i_sel = (imu.t_ns >= max(lo, middle - half) - 10**9) & (imu.t_ns <= min(hi, middle + half) + 10**9)
    return m_sel, ImuSamples(imu.t_ns[i_sel], imu.gyro[i_sel], imu.accel[i_sel])


OFFSET_GRID_HZ = 100.0  # Hz, grid of the rate-magnitude cross-correlation in stream_offset


def stream_offset(t_ns: NDArray[np.int64], quat_xyzw: Array, imu: ImuSamples, max_offset_s: float = 0.5) -> float | None:
    """``t_mocap - t_imu`` (s) within +-``max_offset_s`` (the window stage's range) from the rotation-rate
    magnitudes, which depend neither on the quaternion order nor on ``T_B_M`` (:func:`vifuse_cli.window.clock.
    mocap_rate_magnitude` against ``|gyro|``): the normalized cross-correlation over the whole overlap on an
    ``OFFSET_GRID_HZ`` grid, every lag at once by FFT, the peak refined by a parabola (to ~1 ms: plenty for
    increments over ``GYRO_STEP_S``). None without 5 s of overlap or with a peak correlation below
    ``GYRO_MIN_CORRELATION`` (too little rotation to align on)."""
    from vifuse_cli.window.clock import mocap_rate_magnitude

    t_ns = np.asarray(t_ns, dtype=np.int64)
    if t_ns.size < 10 or imu.t_ns.size < 10:
        return None
    m_t_ns, m_rate = mocap_rate_magnitude(t_ns, quat_xyzw)
    m_t, g_t = (m_t_ns - imu.t_ns[0]) * NS, (imu.t_ns - imu.t_ns[0]) * NS
    lo, hi = max(m_t[0], g_t[0]), min(m_t[-1], g_t[-1])
    if hi - lo < 5.0 + 2 * max_offset_s:
        return None
    step = 1.0 / OFFSET_GRID_HZ
    grid = np.arange(lo, hi, step)
    a = np.interp(grid, m_t, m_rate)
    b = np.interp(grid, g_t, np.linalg.norm(imu.gyro, axis=1))
    a, b = a - a.mean(), b - b.mean()
    scale = float(np.linalg.norm(a) * np.linalg.norm(b))
    if scale <= 0:
        return None
    size = 1 << int(np.ceil(np.log2(2 * grid.size)))
    corr = np.fft.irfft(np.fft.rfft(a, size) * np.conj(np.fft.rfft(b, size)), size)
    max_lag = int(max_offset_s * OFFSET_GRID_HZ)
    lags = np.arange(-max_lag, max_lag + 1)
    # corr[l] = sum_j a[j + l] b[j]: the mocap at t + l step matches the gyro at t
    values = corr[lags % size] * grid.size / np.maximum(grid.size - np.abs(lags), 1) / scale
    best = int(np.argmax(values))
    if not values[best] >= GYRO_MIN_CORRELATION:
        return None
    shift = 0.0
    if 0 < best < values.size - 1:
        y0, y1, y2 = values[best - 1: best + 2]
        denom = y0 - 2 * y1 + y2
        shift = 0.5 * (y0 - y2) / denom if denom < 0 else 0.0
    return float((lags[best] + shift) * step)


def quaternion_order_misfits(t_ns: NDArray[np.int64], quat_xyzw: Array, read_as: str, r_b_m: Array,
                             imu: ImuSamples, gravity: float, offset_s: float | None) -> dict[str, dict[str, float]]:
    """``{"as_read": {"gravity": .., "gyro": ..}, "other": {...}}`` (:func:`gravity_misfit`, :func:`gyro_misfit`;
    the gyro entry only with a clock offset ``offset_s`` (:func:`stream_offset`) and enough rotation)."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    orders = {"as_read": np.asarray(quat_xyzw, dtype=float), "other": other_order(quat_xyzw, read_as)}
    out: dict[str, dict[str, float]] = {k: {"gravity": gravity_misfit(q, r_b_m, imu, gravity)} for k, q in orders.items()}
    segment = _middle_segment(t_ns, imu) if offset_s is not None else None
    if segment is None:
        return out
    m_sel, seg = segment
    for k, q in orders.items():
        misfit = gyro_misfit(t_ns[m_sel], q[m_sel], r_b_m, seg, float(offset_s))  # type: ignore[arg-type]
        if misfit is not None:
            out[k]["gyro"] = misfit
    return out


def decide_quaternion_order(misfits: dict[str, dict[str, float]]) -> tuple[str, str]:
    """``("keep" | "swap" | "neither" | "undecided", evidence)``: swap when a test shows the other order
    fitting and the order as read not (``ORDER_FIT`` / ``ORDER_MISFIT``) and no test shows the reverse;
    ``neither`` when the gyro test fits neither order (a wrong ``T_B_M`` rotation or frame)."""
    read, other = misfits["as_read"], misfits["other"]
    for_other = [k for k in read if k in other and other[k] < ORDER_FIT[k] and read[k] > ORDER_MISFIT[k]]
    for_read = [k for k in read if k in other and read[k] < ORDER_FIT[k] and other[k] > ORDER_MISFIT[k]]
    evidence = ", ".join(f"{k}: {read[k]:.2f} as read, {other[k]:.2f} the other way" for k in read if k in other)
    if for_other and not for_read:
        return "swap", evidence
    if for_read:
        return "keep", evidence
    if "gyro" in read and "gyro" in other and min(read["gyro"], other["gyro"]) > ORDER_MISFIT["gyro"]:
        return "neither", evidence
    return "undecided", evidence
