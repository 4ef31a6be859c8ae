"""Static-segment detection and IMU bias estimation (pure numpy).

The closed-form solvers assume a known gyro bias; a MEMS gyro's bias (EuRoC: up to 0.08 rad/s)
ruins them. Before take-off the vehicle is still, so there

- the gyro measures its bias: ``b_g = mean(gyro)`` (Earth rate, 7.3e-5 rad/s, is neglected);
- the accelerometer measures ``R_B_W (-g_W) + b_a``: with ``|g|`` known, the bias component along
  gravity is ``(|mean f| - g) u`` with ``u = mean f / |mean f|`` (the horizontal components are not
  separable from the tilt).

A sample is *still* when, in the window of ``window_s`` seconds centred on it, every gyro axis and
every accelerometer axis has a standard deviation below its threshold and ``| |mean f| - g |`` is below
``max_gravity_error`` and the mean angular rate is below ``max_gyro_bias`` (0.15 rad/s; a quadrotor in a
steady turn reads a constant specific force of about ``g`` and a constant rate). Thresholds are ``k``
times the per-sample white-noise standard deviation from the Kalibr densities (``density * sqrt(rate)``),
with floors.

Vibration. A drone on the ground with its motors idling (or any IMU on a vibrating mount) is still but
its raw samples shake by metres per second squared at the propeller frequencies (80-200 Hz, or their
aliases at the IMU rate). Such a sample is still too when the *low-passed* signals are quiet: two
cascaded centred moving averages of ``lowpass_s`` (a triangle filter: zeros at multiples of
``1 / lowpass_s``, sidelobes falling as ``1 / f^2``) have, over the same window, a standard deviation below
``k`` times the filtered white noise (floors ``lowpass_gyro_floor`` / ``lowpass_accel_floor``), while the
raw standard deviations stay below the ceilings ``vibration_gyro_max`` / ``vibration_accel_max``.
Vibration is zero-mean, so the segment's mean gyro is still the bias (an alias near 0 Hz is not:
it moves the low-passed signal, and the sample is not still).

The static segment is the first run of still samples lasting at least ``min_duration_s``; failing that,
the first lasting at least ``short_min_duration_s`` that begins with the recording or ends it (a drone on
the ground before take-off or after landing; a short pause in flight is not trusted: a constant yaw rate
about the thrust axis looks exactly like a gyro bias to an IMU) (``kind`` says which: ``still``, ``vibrating``,
``short``; the mean of ``N`` samples has a standard error of ``sigma / sqrt(N)``, 3.4e-4 rad/s for 0.3 s
of a 200 Hz EuRoC-like gyro).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vifuse_cli.errors import UsageError

Array = NDArray[np.float64]
NS = 1e-9


@dataclass(frozen=True)
class StaticSegment:
    """A still interval ``[start_ns, end_ns]`` and the statistics measured in it."""

    start_ns: int
    end_ns: int
    n_samples: int
    gyro_mean: tuple[float, float, float]
    accel_mean: tuple[float, float, float]
    gyro_std: float  # max over axes, rad/s
    accel_std: float  # max over axes, m/s^2
    gyro_threshold: float
    accel_threshold: float
    kind: str = "still"  # still | vibrating (raw samples shake, low-passed quiet) | short (< min_duration_s)

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) * NS

    def as_dict(self) -> dict:
        d = asdict(self)
        d["duration_s"] = self.duration_s
        return d


@dataclass(frozen=True)
class BiasChoice:
    """The bias subtracted from one agent's IMU, where it came from and why."""

    gyro_bias: tuple[float, float, float]
    gyro_source: str  # static | zero | given
    gyro_reason: str
    accel_bias: tuple[float, float, float]
    accel_source: str  # static | zero | given
    accel_reason: str
    static_segment: StaticSegment | None

    def as_dict(self) -> dict:
        d = asdict(self)
        d["static_segment"] = self.static_segment.as_dict() if self.static_segment else None
        return d


def _rolling_std(x: Array, half: int) -> Array:
    """Standard deviation of each column over the centred window [i - half, i + half] (clipped)."""
    n = x.shape[0]
    c1 = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x - x.mean(axis=0), axis=0)])
    xc = x - x.mean(axis=0)
    c2 = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(xc * xc, axis=0)])
    lo = np.clip(np.arange(n) - half, 0, n)
    hi = np.clip(np.arange(n) + half + 1, 0, n)
    cnt = (hi - lo)[:, None]
    mean = (c1[hi] - c1[lo]) / cnt
    var = (c2[hi] - c2[lo]) / cnt - mean * mean
    return np.sqrt(np.maximum(var, 0.0))


def _lowpass(x: Array, half: int) -> Array:
    """Two cascaded centred moving averages of ``2 half + 1`` samples (clipped at the ends)."""
    return _rolling_mean(_rolling_mean(x, half), half)


def _lowpass_noise_factor(half: int) -> float:
    """Standard deviation of unit white noise after :func:`_lowpass` (away from the ends)."""
    box = np.full(2 * half + 1, 1.0 / (2 * half + 1))
    return float(np.sqrt(np.sum(np.convolve(box, box) ** 2)))


def _runs(mask: NDArray[np.bool_]) -> list[tuple[int, int]]:
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0] - 1
    return list(zip(starts.tolist(), ends.tolist(), strict=True))


def detect_static_segment(t_ns: ArrayLike, gyro: ArrayLike, accel: ArrayLike, gravity: float,
                          gyro_noise_density: float, accel_noise_density: float, window_s: float = 0.5,
                          min_duration_s: float = 1.0, k_sigma: float = 5.0, gyro_floor: float = 0.01,
                          accel_floor: float = 0.1, max_gravity_error: float = 0.5, lowpass_s: float = 0.2,
                          lowpass_gyro_floor: float = 0.002, lowpass_accel_floor: float = 0.02,
                          vibration_gyro_max: float = 0.5, vibration_accel_max: float = 8.0,
                          short_min_duration_s: float = 0.3, max_gyro_bias: float = 0.15) -> StaticSegment | None:
    """The first still segment of at least ``min_duration_s`` (module docstring), else the first of at least
    ``short_min_duration_s``, or None."""
    t = np.asarray(t_ns, dtype=np.int64)
    w = np.asarray(gyro, dtype=float)
    f = np.asarray(accel, dtype=float)
    n = t.shape[0]
    if n < 3:
        return None
    dt = float(np.median(np.diff(t))) * NS
    rate = 1.0 / dt
    gyro_thr = max(k_sigma * gyro_noise_density * np.sqrt(rate), gyro_floor)
    accel_thr = max(k_sigma * accel_noise_density * np.sqrt(rate), accel_floor)
    half = max(1, round(0.5 * window_s / dt))
    gstd = _rolling_std(w, half).max(axis=1)
    astd = _rolling_std(f, half).max(axis=1)
    fmean_norm = np.linalg.norm(_rolling_mean(f, half), axis=1)
    gravity_ok = np.abs(fmean_norm - gravity) < max_gravity_error
    # a still gyro reads its bias (EuRoC's ADIS16448: up to 0.08 rad/s); a steady turn reads more
    rate_ok = np.linalg.norm(_rolling_mean(w, half), axis=1) < max_gyro_bias
    quiet = (gstd < gyro_thr) & (astd < accel_thr)
    # vibration-tolerant test: the low-passed signals are quiet, the raw ones below the ceilings
    lp_half = max(1, round(0.5 * lowpass_s / dt))
    factor = _lowpass_noise_factor(lp_half)
    lp_gyro_thr = max(k_sigma * gyro_noise_density * np.sqrt(rate) * factor, lowpass_gyro_floor)
    lp_accel_thr = max(k_sigma * accel_noise_density * np.sqrt(rate) * factor, lowpass_accel_floor)
    lp_gstd = _rolling_std(_lowpass(w, lp_half), half).max(axis=1)
    lp_astd = _rolling_std(_lowpass(f, lp_half), half).max(axis=1)
    shaking = ((lp_gstd < lp_gyro_thr) & (lp_astd < lp_accel_thr) & (gstd < vibration_gyro_max)
               & (astd < vibration_accel_max))
    still = (quiet | shaking) & gravity_ok & rate_ok
    if not still.any():
        return None
    runs = _runs(still)
    chosen = next(((s, e) for s, e in runs if (t[e] - t[s]) * NS >= min_duration_s), None)
    short = chosen is None
    if short:  # only at the start or the end of the recording: on the ground, not a pause in flight
        chosen = next(((s, e) for s, e in runs if (t[e] - t[s]) * NS >= short_min_duration_s
                       and (s == 0 or e == n - 1)), None)
        if chosen is None:
            return None
    s, e = chosen
    seg = slice(s, e + 1)
    vibrating = not bool(quiet[seg].all())
    return StaticSegment(
        start_ns=int(t[s]), end_ns=int(t[e]), n_samples=int(e - s + 1),
        gyro_mean=tuple(float(x) for x in w[seg].mean(axis=0)),  # type: ignore[arg-type]
        accel_mean=tuple(float(x) for x in f[seg].mean(axis=0)),  # type: ignore[arg-type]
        gyro_std=float(w[seg].std(axis=0).max()), accel_std=float(f[seg].std(axis=0).max()),
        gyro_threshold=float(gyro_thr if not vibrating else vibration_gyro_max),
        accel_threshold=float(accel_thr if not vibrating else vibration_accel_max),
        kind="short" if short else ("vibrating" if vibrating else "still"),
    )


def _rolling_mean(x: Array, half: int) -> Array:
    n = x.shape[0]
    c1 = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
    lo = np.clip(np.arange(n) - half, 0, n)
    hi = np.clip(np.arange(n) + half + 1, 0, n)
    return (c1[hi] - c1[lo]) / (hi - lo)[:, None]


def accel_bias_along_gravity(accel_mean: ArrayLike, gravity: float) -> Array:
    """``(|mean f| - g) u``, ``u = mean f / |mean f|``: the accelerometer bias component along gravity."""
    m = np.asarray(accel_mean, dtype=float)
    norm = float(np.linalg.norm(m))
    return (norm - gravity) * m / norm


def parse_bias_option(value: str, option: str) -> tuple[str, Array | None]:
    """``static`` | ``zero`` | ``x,y,z`` (and, for ``--accel-bias``, ``single``) -> (kind, vector or None);
    UsageError naming the option otherwise."""
    v = value.strip().lower()
    if v in ("static", "zero"):
        return v, None
    if v == "single" and option == "--accel-bias":
        return v, None
    if v == "mocap" and option == "--gyro-bias":
        return v, None
    parts = [p for p in v.replace(" ", "").split(",") if p]
    try:
        vec = np.array([float(p) for p in parts])
    except ValueError:
        vec = np.zeros(0)
    if vec.shape != (3,) or not np.all(np.isfinite(vec)):
        extra = ", single" if option == "--accel-bias" else ", mocap"
        raise UsageError(f"{option} {value!r}: expected static, zero{extra} or three comma-separated numbers x,y,z")
    return "given", vec


def choose_bias(gyro_option: str, accel_option: str, segment: StaticSegment | None,
                gravity: float) -> BiasChoice:
    """Resolve ``--gyro-bias`` / ``--accel-bias`` for one agent given its static segment (or None)."""
    gkind, gvec = parse_bias_option(gyro_option, "--gyro-bias")
    if gkind == "mocap":  # decided later (build.py, after the clocks); static until then
        gkind = "static"
    akind, avec = parse_bias_option(accel_option, "--accel-bias")
    where = (f"static segment {segment.duration_s:.2f} s ({segment.n_samples} samples, gyro std "
             f"{segment.gyro_std:.4f} < {segment.gyro_threshold:.4f} rad/s, accel std "
             f"{segment.accel_std:.3f} < {segment.accel_threshold:.3f} m/s^2)") if segment else ""
    if segment is not None and segment.kind == "vibrating":
        where += "; vibrating (motors idling?): still by the low-passed signals, vibration averages out"
    elif segment is not None and segment.kind == "short":
        where += "; shorter than 1 s (no longer still run): a less precise bias"
    none = ("no static segment found (no still run of >= 1 s, nor of >= 0.3 s at the start or end): bias assumed "
            "zero (with motion capture: --gyro-bias mocap)")
    if gkind == "given":
        gb, gsrc, grs = gvec, "given", "--gyro-bias given on the command line"
    elif gkind == "zero":
        gb, gsrc, grs = np.zeros(3), "zero", "--gyro-bias zero"
    elif segment is not None:
        gb, gsrc, grs = np.asarray(segment.gyro_mean), "static", f"mean gyro over the {where}"
    else:
        gb, gsrc, grs = np.zeros(3), "zero", none
    if akind == "given":
        ab, asrc, ars = avec, "given", "--accel-bias given on the command line"
    elif akind == "zero":
        ab, asrc, ars = np.zeros(3), "zero", "--accel-bias zero"
    elif segment is not None:  # static, and the starting point of single
        ab = accel_bias_along_gravity(segment.accel_mean, gravity)
        excess = float(np.linalg.norm(segment.accel_mean)) - gravity
        asrc, ars = "static", f"component along gravity (|mean f| - g = {excess:+.4f} m/s^2) over the {where}"
    else:
        ab, asrc, ars = np.zeros(3), "zero", none
    return BiasChoice(tuple(float(x) for x in gb), gsrc, grs,  # type: ignore[arg-type]
                      tuple(float(x) for x in ab), asrc, ars, segment)  # type: ignore[arg-type]


MIN_SINGLE_ESTIMATES = 3


def accel_bias_from_single(start_bias: ArrayLike, estimates: ArrayLike, windows: int) -> tuple[Array | None, str]:
    """``--accel-bias single``: the bias the windows subtracted plus the per-axis median of the residual
    accelerometer biases the single-agent ``ml`` method estimated in ``windows`` windows (``estimates``
    (K, 3) in B, from the windows whose solution is ``ok``). None (and why) with fewer than
    ``MIN_SINGLE_ESTIMATES``."""
    est = np.asarray(estimates, dtype=float).reshape(-1, 3)
    est = est[np.all(np.isfinite(est), axis=1)]
    if len(est) < MIN_SINGLE_ESTIMATES:
        return None, (f"only {len(est)} of {windows} single-agent windows gave an accelerometer bias "
                      f"(need {MIN_SINGLE_ESTIMATES})")
    med = np.median(est, axis=0)
    spread = np.median(np.abs(est - med), axis=0) * 1.4826  # robust standard deviation per axis
    total = np.asarray(start_bias, dtype=float).reshape(3) + med
    return total, (f"median of {len(est)} single-agent ml estimates over {windows} windows (landmarks; "
                   f"robust spread {np.array2string(spread, precision=3)} m/s^2) added to the static one")


def gyro_bias_from_mocap(imu_t_ns: ArrayLike, gyro: ArrayLike, mocap_t_ns: ArrayLike, quat_w_m_xyzw: ArrayLike,
                         rot_b_m: ArrayLike, interval_s: float = 0.5, iterations: int = 6) -> tuple[Array, int, Array]:
    """``--gyro-bias mocap``: the gyro bias that makes the integrated gyro agree with the mocap rotations.

    Over intervals ``[t_a, t_b]`` of about ``interval_s`` (consecutive, non-overlapping mocap samples, inside
    the IMU span; times on one clock), the body rotation from the mocap is
    ``dR_m = R_W_B(t_a)^T R_W_B(t_b)`` with ``R_W_B = R_W_M R_B_M^T``, and the gyro's is ``dR_g(b)``
    (exact per-sample exponentials, :func:`vifuse_cli.imu.preintegration.integrate_flight`, bias ``b``
    subtracted). Fixed point: ``b <- b - median_i Log(dR_g(b)^T dR_m) / (t_b - t_a)`` (per axis; the
    median ignores mocap glitches). Mocap orientation noise of 1e-3 rad gives ~3e-3 rad/s per interval.
    Pure; returns (bias (3,) rad/s, intervals used, robust per-axis spread of the last residuals).
    """
    from vifuse_cli.geometry import quat_to_matrix, so3_log
    from vifuse_cli.imu.preintegration import integrate_flight

    t = np.asarray(imu_t_ns, dtype=np.int64)
    w = np.asarray(gyro, dtype=float)
    mt = np.asarray(mocap_t_ns, dtype=np.int64)
    order = np.argsort(mt, kind="stable")
    mt = mt[order]
    r_w_b = quat_to_matrix(np.asarray(quat_w_m_xyzw, dtype=float)[order]).reshape(-1, 3, 3) @ np.asarray(rot_b_m).T
    inside = (mt >= t[0]) & (mt <= t[-1])
    mt, r_w_b = mt[inside], r_w_b[inside]
    if len(mt) < 2:
        return np.zeros(3), 0, np.full(3, np.nan)
    step = max(1, int(round(interval_s / (float(np.median(np.diff(mt))) * NS))))
    ia = np.arange(0, len(mt) - step, step)
    ib = ia + step
    if len(ia) == 0:
        return np.zeros(3), 0, np.full(3, np.nan)
    dr_m = np.einsum("nji,njk->nik", r_w_b[ia], r_w_b[ib])
    dt = (mt[ib] - mt[ia]) * NS
    bias = np.zeros(3)
    rates = np.zeros((len(ia), 3))
    zeros = np.zeros_like(w)
    for _ in range(iterations):
        flight = integrate_flight(t, w, zeros, bias, None)
        q_a, *_ = flight.evaluate(mt[ia])
        q_b, *_ = flight.evaluate(mt[ib])
        dr_g = np.einsum("nji,njk->nik", quat_to_matrix(q_a).reshape(-1, 3, 3), quat_to_matrix(q_b).reshape(-1, 3, 3))
        residual = so3_log(np.einsum("nji,njk->nik", dr_g, dr_m))
        rates = residual / dt[:, None]
        update = np.median(rates, axis=0)
        bias = bias - update
        if np.abs(update).max() < 1e-7:
            break
    spread = 1.4826 * np.median(np.abs(rates - np.median(rates, axis=0)), axis=0)
    return bias, int(len(ia)), spread
