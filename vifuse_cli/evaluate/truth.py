"""Ground truth from motion capture at a solution's reference time (pure functions, no I/O).

Pipeline, per agent:

1. Body poses from the rigid-body poses: ``T_W_B = T_W_M inv(T_B_M)`` (``T_B_M`` from the rig), so
   ``R_W_B = R_W_M R_B_M^T`` and ``p_W_B = p_W_M - R_W_B t_B_M``. Samples with non-finite values or
   a zero quaternion (what trackers write while occluded) are dropped first; of samples sharing a time
   stamp, a repeat of the same pose is kept once, and different poses at one stamp are all dropped
   (counted in ``BodyTrack.conflicting_duplicates``: which one is the pose at that time cannot be told).
   Then outliers - marker swaps, rigid-body flips, glitches - are dropped (:func:`pose_outliers`, a
   Hampel-type test against the midpoints of the neighbour pairs; counted in the report's mocap table).
   Quaternion sign flips between samples are harmless (everything works on rotation matrices).
2. At a query time ``t`` (the window's ``t_ref``):

   - rotation, **gyro-aided** (opt-in: ``TruthConfig.gyro_aided``, ``vifuse evaluate --gyro-aided``, used
     where the agent has gyro samples; :func:`gyro_aided_rotation`. Not the default because the truth then
     shares the gyro with the estimators it judges and depends on the IMU-mocap sync; the issue's truth is
     the mocap's): ``R_W_B(t) = E(t) R_G(t)``
     with ``R_G`` the integrated gyro and ``E = R_mocap R_G^T`` its world-frame offset, which moves only
     by the gyro's bias (fitted and removed) and angle random walk, so it is averaged over seconds by a
     cubic smoothing spline (white-acceleration fixed-interval smoother, one banded solve) with its
     smoothing chosen by maximum marginal likelihood - from the data, no tuning. Why: the mocap alone
     cannot get there. On the simulator's loops the attitude has spectral content above the noise up to
     2-3 Hz (yaw facing the other drone, tilt harmonics), so the best linear smoother of 120 Hz mocap at
     1 mrad (the Wiener limit of that spectrum) reaches 0.15-0.19 sigma per axis - the mocap-only
     smoother below is already there (0.163 sigma) - while the gyro-aided floor is set by the gyro's angle
     random walk: ``sqrt(sqrt(q sigma^2 / f) / 2)`` ~ 9e-5 rad per axis for ``q = (1.7e-4 rad/sqrt(s))^2``
     (EuRoC-like), ``sigma`` 1 mrad, ``f`` 120 Hz (random walk observed in white noise, smoothed).
     Measured on 16 simulator flights (loops, loops at 6 m, figure8, line, spin, hover; 200 reference
     times each in 3.5-11.7 s; default mocap and IMU noise; ``|P|`` 2-7 m): coop P error median / p90 /
     max 0.45 / 0.95 / 1.96 mm, R 0.012 / 0.021 / 0.032 deg, V 0.22 / 0.37 / 0.57 cm/s (mocap-only
     0.73 / 1.66 / 7.3 mm, 0.022 / 0.038 / 0.103 deg, the same V); with a 0.03 rad/s gyro bias the
     same; errors / predicted 1-sigma RMS 1.01. R within 0.05 deg and V within 1 cm/s everywhere (issue 8);
     P within 1 mm only where ``|P|`` < ~3 m: its error is ``|P|`` times B1's orientation error.
     Also measured: 360 Hz mocap with 10 % of the samples dropped and a 1 kHz gyro, or 120 Hz with 30 %
     dropped (irregular), work unchanged (P 0.30 / 0.68 / 1.16 and 0.49 / 1.11 / 1.56 mm, mocap-only
     0.54 / 1.18 / 2.63 and 1.00 / 2.12 / 3.13). Caveat for real data: the gyro must be on the mocap
     clock (the window stage's clock offset is applied; ``clock: common`` assumes it); a residual sync
     error ``dt`` enters as ``omega dt``: with the gyro 2 / 5 / 20 ms off, P median / max 0.60 / 1.94,
     0.74 / 2.24, 1.10 / 3.21 mm on a flight where the mocap-only rotation gives 0.86 / 2.76 - so beyond
     ~5 ms of sync error use ``--mocap-only``. Queries outside the gyro's span, and agents without gyro
     samples, use the mocap-only rotation:
   - rotation, mocap-only (the default): SLERP between the two samples that bracket ``t``
     (``R_s = R_0 exp(s log(R_0^T R_1))``, ``s = (t - t_0) / (t_1 - t_0)``), then (default
     ``rotation="adaptive"``) a local polynomial fit of the rotation vectors ``c_i = log(R_s^T R_i)`` (the
     tangent space at the local reference ``R_s``), degree ``rotation_degree`` (6), evaluated at ``t``:
     ``R = R_s exp(c(t))``. Mocap orientation noise is what limits the relative truth: an error d_theta of
     R_W_B1 moves P by |P| d_theta (0.06 deg per sample is 3-6 mm at 3-6 m). The fit averages it down to
     ``sigma ||w||`` per axis, ``w`` the fit's weights at ``t`` (for N samples uniformly spread,
     ``||w||^2 ~ K_d / N`` with K_6 ~ 4.8). Its half-width is chosen per query by the **intersection of
     confidence intervals** rule (ICI; Goldenshluger & Nemirovski 1997, Katkovnik 1999): on the grid
     ``h_k = h_0 1.2^k`` (``h_0``: the shortest window holding ``degree + 2`` samples) up to
     ``rotation_half_width`` (0.75 s), keep growing ``h`` while the intervals ``c_k(t) +- gamma sigma ||w_k||``
     (``gamma`` = 3, per axis) of all windows so far intersect, and (the relative ICI of Lerga, Vrankic &
     Sucic 2011) while the intersection stays wider than ``ici_rc`` (0.5) times the newest interval; the
     last such window is used. Where the attitude is smooth over a second (loops) that is the full
     +-0.75 s (``||w|| = 0.163``); near a manoeuvre (the end of a take-off, a fast turn) the bias of a wide
     window shows up as a jump outside the intervals and the window stays short; with noise-free data
     (``sigma`` ~ 1e-8) it stays at a few samples, so fast rotations are not biased (10 rad/s spin + 2 Hz
     wobble: < 1e-5 deg). Windows also stop growing where a sample is more than ``max_chart_angle``
     (2 rad) from ``R_s`` (the chart stays far from the log's cut at pi). ``sigma`` is the track's per-axis
     orientation noise, estimated once by :func:`rotation_noise` (robust, difference-based).
     ``rotation="smoothed"`` uses the fixed window ``+-rotation_half_width``, ``"slerp"`` no smoothing.

     Measured on 6 coop-loops flights (|P| 3-6 m) at the simulator's mocap noise (120 Hz, 0.3 mm and
     1e-3 rad = 0.057 deg per axis), 600 reference times in 4-10.5 s: P error median / p90 / max
     0.73 / 1.44 / 5.3 mm, R 0.021 / 0.033 / 0.075 deg (the previous fixed +-300 ms degree-4 fit:
     0.96 / 1.91 / 3.4 mm and 0.027 / 0.045 / 0.067 deg; plain SLERP 3.2 / 6.9 / 13.8 mm); with the
     reference times from 3 s (the end of the take-off): 0.79 / 1.81 / 6.0 mm and 0.024 / 0.042 / 0.108 deg
     (fixed fit 0.97 / 2.00 / 4.4 mm, 0.029 / 0.047 / 0.102 deg). The errors match the predicted
     ``sigma ||w||`` (RMS of error / prediction 1.01), i.e. they are the averaging limit of the window,
     not a bias. That limit: per axis ``sigma sqrt(K_d / N)``, N samples in the window, K_6 ~ 4.8, so
     ``|P| 0.163 sigma`` per axis perpendicular to P (0.5 mm at 3 m, 1 mm at 6 m, and Rayleigh tails 3x
     that). Longer windows do not help (the attitude is not a low-degree polynomial over seconds: fixed
     degree 4-12 fits over +-0.5-4 s are no better in the median, and worse in the tails), nor does a
     global maximum-likelihood smoothing spline of the attitude (white jerk or snap: P median 0.88-0.94 mm
     on the flights above) - the Wiener limit above is why; the gyro-aided rotation is the way past it;
   - position and velocity: a **local polynomial fit** (the Savitzky-Golay smoothing differentiator
     generalised to irregular sampling): a least-squares polynomial of degree ``degree`` (4) in
     ``t_i - t`` over the samples within ``+- half_width`` (200 ms); position = its value at ``t``,
     velocity = its slope at ``t``. Measured on coop-loops flights with the simulator's mocap noise
     (120 Hz, 0.3 mm and 0.06 deg per axis), relative velocity error median / max: 0.21 / 0.48 cm/s;
     a local quadratic over +-50 ms gives 0.61 / 1.3 cm/s (its noise ~ sigma / sqrt(sum (t_i - t)^2)),
     one over +-100 ms is biased by the jerk (bias p_ddd h^2 / 10: 0.35 cm/s noise-free). Raw finite
     differences would have a noise of ``sqrt(2) sigma / dt`` (5 cm/s);
   - acceleration (excitation diagnostic only): the curvature of a wider local quadratic fit
     (``+- accel_half_width``, 150 ms).

3. Validity: ``t`` must lie inside the agent's mocap time range, the bracketing samples must be at
   most ``max_gap`` (50 ms) apart, the symmetric fit window must hold 4 samples, and the velocity's
   predicted 1-sigma (the track's position noise through the fit's slope weights) must be at most
   ``max_velocity_sigma`` (0.5 cm/s per axis: 2 sigma within the issue's 1 cm/s): next to a gap or the
   end of the data the window shrinks to the samples on both sides (+-10 ms at 360 Hz gave 4.6 cm/s
   velocity errors at 0.1 mm noise before this check); noise-free mocap keeps its short windows. The full
   +-200 ms window has 0.30 / 0.18 cm/s per mm of position noise at 120 / 360 Hz, so mocap noisier than
   ~1.6 mm at 120 Hz needs a wider ``half_width`` (``--truth-window``). Otherwise the
   query gets a reason string (e.g. ``"mocap gap of 83 ms around t_ref for agent alpha (max 50 ms)"``)
   and NaN values - never a silent zero.

Relative (cooperative) truth, DESIGN.md: ``P = R_W_B1^T (p2 - p1)``, ``V = R_W_B1^T (v2 - v1)``,
``R = R_W_B1^T R_W_B2``. Single-agent truth: ``V = R_W_B^T v``, ``chi = R_W_B^T g_W`` with
``g_W = [0, 0, -g]``, roll and pitch from ``chi``, and feature positions ``F_k = R_W_B^T (L_k - p)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vifuse_cli.geometry import matrix_to_quat, quat_to_matrix, roll_pitch_from_gravity, so3_exp, so3_log

Array = NDArray[np.float64]
NS = 1e-9


@dataclass(frozen=True)
class TruthConfig:
    """How mocap is turned into truth at a query time (see the module docstring)."""

    half_width: float = 0.2  # s, local fit window for position and velocity (+-)
    degree: int = 4  # local polynomial degree (position and velocity)
    max_gap: float = 0.05  # s, largest allowed spacing of the samples bracketing t_ref
    max_velocity_sigma: float = 0.005  # m/s, largest predicted 1-sigma (per axis) of the velocity truth
    accel_half_width: float = 0.15  # s, wider fit for the acceleration (excitation diagnostic)
    rotation: str = "adaptive"  # "adaptive" (ICI window), "smoothed" (fixed window) or "slerp"
    rotation_half_width: float = 0.75  # s, largest local fit window for the rotation smoothing (+-)
    rotation_degree: int = 6  # polynomial degree of the rotation smoothing
    ici_gamma: float = 3.0  # ICI interval half-width in standard deviations
    ici_rc: float = 0.5  # relative ICI: stop once the intersection is narrower than rc x the newest interval
    ici_growth: float = 1.2  # ratio of successive ICI half-widths
    max_chart_angle: float = 2.0  # rad, largest |log(R_s^T R_i)| in a rotation fit window
    gyro_aided: bool = False  # rotation from the integrated gyro, anchored to the mocap (where the track has a gyro)
    mocap_offset: str | float = "estimate"  # mocap clock vs the solutions' clock: "estimate", "none" or seconds

    def describe(self) -> dict:
        if self.rotation == "slerp":
            rotation = "SLERP between the bracketing mocap samples"
        elif self.rotation == "smoothed":
            rotation = (f"SLERP between the bracketing samples, then a degree-{self.rotation_degree} local fit of "
                        f"log(R_slerp^T R_i) over +-{self.rotation_half_width * 1e3:g} ms (noise smoothing)")
        else:
            rotation = (f"SLERP between the bracketing samples, then a degree-{self.rotation_degree} local fit of "
                        f"log(R_slerp^T R_i) over a window chosen per t_ref by the relative ICI rule (gamma "
                        f"{self.ici_gamma:g}, rc {self.ici_rc:g}, at most +-{self.rotation_half_width * 1e3:g} ms) "
                        f"from the track's orientation noise")
        if self.gyro_aided:
            rotation = ("gyro-aided: integrated gyro R_G(t), times its world-frame offset E = R_mocap R_G^T smoothed "
                        "by a cubic smoothing spline (white-acceleration state-space smoother) with the smoothing "
                        f"chosen by maximum likelihood (agents without gyro samples: {rotation})")
        return {
            "rotation": rotation,
            "position": f"local polynomial fit, degree {self.degree}, window +-{self.half_width * 1e3:g} ms",
            "velocity": f"slope of the same local fit (Savitzky-Golay-type smoothing differentiator), "
                        f"window +-{self.half_width * 1e3:g} ms",
            "acceleration": f"curvature of a local quadratic fit, window +-{self.accel_half_width * 1e3:g} ms",
            "max_gap_ms": self.max_gap * 1e3,
            "max_velocity_sigma_cms": self.max_velocity_sigma * 1e2,
            "mocap_time_offset": ("estimated per agent from the gyro and the mocap rates and removed "
                                  "(t_mocap = t_imu + offset; see mocap.<agent>.clock_offset_ms)"
                                  if self.mocap_offset == "estimate" else
                                  "none (mocap stamps taken as on the solutions' clock)" if self.mocap_offset == "none"
                                  else f"given: {float(self.mocap_offset) * 1e3:g} ms (t_mocap = t_imu + offset)"),
        }


def parse_mocap_offset(text: str, name: str = "--mocap-offset") -> str | float:
    """``"estimate"``, ``"none"`` or a mocap latency in milliseconds (t_mocap = t_imu + offset) -> the
    :attr:`TruthConfig.mocap_offset` value (seconds for a number). Raises :class:`UsageError` otherwise."""
    from vifuse_cli.errors import UsageError

    word = str(text).strip().lower()
    if word in ("estimate", "none"):
        return word
    try:
        ms = float(word.removesuffix("ms"))
    except ValueError:
        ms = float("nan")
    if not np.isfinite(ms):
        raise UsageError(f"{name}: expected estimate, none or a latency in milliseconds, got {text!r}")
    return ms * 1e-3


def truth_config(truth_window_ms: float = 400.0, rotation_window_ms: float = 1500.0,
                 max_gap_ms: float = 50.0, rotation_adaptive: bool = True, gyro_aided: bool = False,
                 mocap_offset: str = "estimate") -> TruthConfig:
    """A :class:`TruthConfig` from full window widths in ms (the ``vifuse evaluate`` options).

    ``rotation_window_ms``: the largest rotation smoothing window (adaptive) or the window
    (``rotation_adaptive=False``) of the mocap-only rotation; 0 means plain SLERP (and no gyro aiding).
    ``gyro_aided``: the rotation from the integrated gyro anchored to the mocap where the agent has gyro
    samples (``--gyro-aided/--mocap-only``). ``mocap_offset``: see :func:`parse_mocap_offset`.
    Raises :class:`UsageError` for non-positive windows or an unreadable offset.
    """
    from vifuse_cli.errors import UsageError

    for name, value in (("--truth-window", truth_window_ms), ("--max-gap", max_gap_ms)):
        if not np.isfinite(value) or value <= 0:
            raise UsageError(f"{name}: expected a positive number of milliseconds, got {value:g}")
    if not np.isfinite(rotation_window_ms) or rotation_window_ms < 0:
        raise UsageError(f"--rotation-window: expected milliseconds >= 0, got {rotation_window_ms:g}")
    mode = "slerp" if rotation_window_ms == 0 else ("adaptive" if rotation_adaptive else "smoothed")
    return TruthConfig(half_width=truth_window_ms * 5e-4, max_gap=max_gap_ms * 1e-3, rotation=mode,
                       rotation_half_width=max(rotation_window_ms, 1.0) * 5e-4,
                       gyro_aided=gyro_aided and mode != "slerp", mocap_offset=parse_mocap_offset(mocap_offset))


@dataclass(frozen=True)
class BodyTrack:
    """One agent's body poses from mocap: times (s), ``p_W_B`` (n, 3), ``R_W_B`` (n, 3, 3)."""

    agent: str
    times: Array
    position: Array
    rotation: Array
    rotation_noise: float | None = None  # per-axis orientation noise (rad), see rotation_noise()
    position_noise: float | None = None  # per-axis position noise (m), see position_noise()
    gyro_times: Array | None = None  # (k,) s, on the mocap clock: the agent's gyro samples (for gyro_aided)
    gyro_rates: Array | None = None  # (k, 3) rad/s, w_B as recorded (bias included)
    outliers: int = 0  # samples dropped by pose_outliers (marker swaps, flips, glitches)
    invalid: int = 0  # samples dropped as non-finite or with a zero quaternion (occlusion markers)
    conflicting_duplicates: int = 0  # samples dropped because their time stamp carries different poses

    def __len__(self) -> int:
        return int(self.times.shape[0])


@dataclass
class TruthAt:
    """Truth of one agent at query times; rows with a ``reason`` are NaN."""

    times: Array
    position: Array  # (m, 3) p_W_B
    velocity: Array  # (m, 3) v_W_B
    acceleration: Array  # (m, 3) a_W_B (diagnostic, NaN when the wide fit has too few samples)
    rotation: Array  # (m, 3, 3) R_W_B
    reasons: list[str | None]
    rotation_sigma: Array | None = None  # (m,) per-axis 1-sigma of the smoothed orientation (rad), predicted
    rotation_window: Array | None = None  # (m,) half-width (s) of the rotation fit used, 0 = SLERP only
    position_sigma: Array | None = None  # (m,) per-axis 1-sigma of the fitted position (m), predicted

    @property
    def valid(self) -> NDArray[np.bool_]:
        return np.array([r is None for r in self.reasons], dtype=bool)


def body_poses(p_w_m: ArrayLike, q_w_m: ArrayLike, t_b_m: ArrayLike) -> tuple[Array, Array]:
    """``T_W_B = T_W_M inv(T_B_M)``: body positions (n, 3) and rotations (n, 3, 3).

    ``p_w_m`` (n, 3), ``q_w_m`` (n, 4) xyzw: pose of the rigid body M in W; ``t_b_m`` (4, 4): pose of
    M in B. ``R_W_B = R_W_M R_B_M^T``, ``p_W_B = p_W_M - R_W_B t_B_M``.
    """
    p = np.asarray(p_w_m, dtype=float).reshape(-1, 3)
    r_w_m = quat_to_matrix(np.asarray(q_w_m, dtype=float).reshape(-1, 4))
    t = np.asarray(t_b_m, dtype=float)
    r_w_b = r_w_m @ t[:3, :3].T
    p_w_b = p - r_w_b @ t[:3, 3]
    return p_w_b, r_w_b


DUPLICATE_POSITION_TOL = 1e-6  # m: poses at one stamp closer than this (and ...
DUPLICATE_ANGLE_TOL = 1e-6  # rad: ... than this) are one pose sent twice


def make_track(agent: str, t_ns: ArrayLike, p_w_m: ArrayLike, q_w_m: ArrayLike, t_b_m: ArrayLike) -> BodyTrack:
    """Clean (finite, non-zero quaternion, sorted, de-duplicated) body track of one agent: a pose repeated
    at its stamp is kept once; a stamp with different poses keeps none (``conflicting_duplicates``)."""
    t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
    p = np.asarray(p_w_m, dtype=float).reshape(-1, 3)
    q = np.asarray(q_w_m, dtype=float).reshape(-1, 4)
    norm = np.linalg.norm(q, axis=1)
    keep = np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(q), axis=1) & (norm > 1e-6)
    invalid = int((~keep).sum())
    t, p, q = t[keep], p[keep], q[keep]
    order = np.argsort(t, kind="stable")
    t, p, q = t[order], p[order], q[order]
    conflicting = 0
    if t.size:
        first = np.concatenate([[True], np.diff(t) > 0])
        if not first.all():
            group = np.cumsum(first) - 1
            lead = np.flatnonzero(first)[group]
            qn = q / np.linalg.norm(q, axis=1, keepdims=True)
            angle = 2.0 * np.arccos(np.clip(np.abs(np.sum(qn * qn[lead], axis=1)), 0.0, 1.0))
            differs = (np.linalg.norm(p - p[lead], axis=1) > DUPLICATE_POSITION_TOL) | (angle > DUPLICATE_ANGLE_TOL)
            bad_group = np.zeros(int(group[-1]) + 1, dtype=bool)
            bad_group[group[differs]] = True
            conflicting = int(bad_group[group].sum())
            first &= ~bad_group[group]
        t, p, q = t[first], p[first], q[first]
    pos, rot = body_poses(p, q, t_b_m)
    times = t.astype(float) * NS
    bad = pose_outliers(times, pos, rot)
    if bad.any():
        times, pos, rot = times[~bad], pos[~bad], rot[~bad]
    return BodyTrack(agent, times, pos, rot, rotation_noise(times, rot), position_noise(times, pos),
                     outliers=int(bad.sum()), invalid=invalid, conflicting_duplicates=conflicting)


OUTLIER_HALF_SPAN = 4  # samples either side in the running median of pose_outliers
OUTLIER_SIGMAS = 8.0  # an outlier is this many robust sigmas from the running median (and above the floors)
OUTLIER_FLOOR_M = 3e-3  # m: a single sample this far off moves a +-200 ms degree-4 fit by < 0.1 mm
OUTLIER_FLOOR_RAD = math.radians(1.0)  # rad: likewise for the rotation fits


def pose_outliers(times: Array, positions: Array, rotations: Array,
                  half_span: int = OUTLIER_HALF_SPAN) -> NDArray[np.bool_]:
    """Samples that are not the body's motion: marker swaps, rigid-body flips, tracking glitches.

    Vectorised, O(N half_span): each sample ``i`` is compared with the interpolation at ``t_i`` of its
    neighbour pairs ``(i - d, i + d)``, ``d = 1 .. half_span`` (linear in position, SLERP in rotation,
    at the fraction ``(t_i - t_{i-d}) / (t_{i+d} - t_{i-d})``, so jitter and single dropouts are no
    outliers; exact for a constant velocity / rotation rate, off by the curvature
    ``a (d dt)^2 / 2`` otherwise), and its distance is the second smallest over ``d`` (a bad neighbour
    spoils one pair, two bad neighbours two, a bad sample all of them). A sample is an outlier when its
    position or rotation distance is above ``OUTLIER_SIGMAS`` robust sigmas of that distance over the
    track (1.4826 x its median) and
    above the floors ``OUTLIER_FLOOR_M`` / ``OUTLIER_FLOOR_RAD`` (below them one sample cannot move the
    truth fits by 0.1 mm / 0.03 deg; and a smooth motion's own curvature stays below them). Samples whose
    neighbourhood spans a gap (over 1.5 x the median spacing per interval) and the first and last
    ``half_span`` samples are not judged. Bursts of more than two samples within ``half_span`` are not
    caught, and their neighbours may be dropped with them.
    """
    n = times.shape[0]
    bad = np.zeros(n, dtype=bool)
    k = half_span
    if n < 2 * k + 1:
        return bad
    centre = np.arange(k, n - k)
    span = times[centre + k] - times[centre - k]
    regular = span <= 1.5 * 2 * k * float(np.median(np.diff(times)))
    d = np.arange(1, k + 1)
    before, after = centre[:, None] - d, centre[:, None] + d  # (m, k)
    frac = (times[centre][:, None] - times[before]) / (times[after] - times[before])  # 1/2 when regular
    mid_p = positions[before] + frac[..., None] * (positions[after] - positions[before])
    pos_pairs = np.linalg.norm(positions[centre][:, None] - mid_p, axis=2)  # (m, k)
    r0 = rotations[before]
    mid_r = r0 @ so3_exp(frac[..., None] * so3_log(np.swapaxes(r0, -1, -2) @ rotations[after]))
    cos = (np.einsum("mij,mkij->mk", rotations[centre], mid_r) - 1.0) / 2.0  # trace(R_i^T mid) -> cos(angle)
    rot_pairs = np.arccos(np.clip(cos, -1.0, 1.0))
    flagged = np.zeros(centre.size, dtype=bool)
    for pairs, floor in ((pos_pairs, OUTLIER_FLOOR_M), (rot_pairs, OUTLIER_FLOOR_RAD)):
        dist = np.partition(pairs, 1, axis=1)[:, 1]  # the second-closest pair: two bad neighbours are ignored
        scale = 1.4826 * float(np.median(dist[regular])) if regular.any() else 0.0
        flagged |= regular & (dist > max(OUTLIER_SIGMAS * scale, floor))
    bad[centre] = flagged
    return bad


MOCAP_OFFSET_SEARCH_S = 0.25  # s, +- search range of the mocap latency (real systems: 5-50 ms)
MOCAP_OFFSET_MIN_CORRELATION = 0.9  # below this the estimate is reported but not applied


MOCAP_OFFSET_GRID_HZ = 200.0  # Hz, grid of the rate-magnitude cross-correlation
MOCAP_OFFSET_PEAK_EXCLUSION_S = 0.05  # s, a second correlation peak counts beyond this from the best


def _rate_magnitude_offset(track: BodyTrack) -> tuple[float, float, float | None]:
    """Coarse ``t_mocap = t_imu + offset`` from the angular-rate magnitudes (``|w_B|`` of the gyro, ``|w|``
    of the mocap rotations by central differences: frame-independent, so ``T_B_M`` does not matter), as
    :func:`vifuse_cli.window.clock.estimate_clock_offset` but with every lag at once (FFT, O(N log N))
    on a ``MOCAP_OFFSET_GRID_HZ`` grid, the peak refined by a parabola. Returns the offset (s), the peak's
    normalized correlation and the highest other local peak beyond ``MOCAP_OFFSET_PEAK_EXCLUSION_S``."""
    from vifuse_cli.window.clock import mocap_rate_magnitude

    m_t_ns, m_rate = mocap_rate_magnitude(np.round(track.times * 1e9).astype(np.int64), matrix_to_quat(track.rotation))
    m_t = m_t_ns.astype(float) * NS
    tg = track.gyro_times
    g_rate = np.linalg.norm(track.gyro_rates, axis=1)
    step = 1.0 / MOCAP_OFFSET_GRID_HZ
    lo, hi = max(m_t[0], tg[0]), min(m_t[-1], tg[-1])
    if hi - lo < 4 * MOCAP_OFFSET_SEARCH_S:
        raise ValueError(f"IMU and mocap overlap for only {max(hi - lo, 0.0):.2f} s")
    grid = np.arange(lo, hi, step)
    a = np.interp(grid, m_t, m_rate)
    b = np.interp(grid, tg, g_rate)
    a, b = a - a.mean(), b - b.mean()
    size = 1 << int(np.ceil(np.log2(2 * grid.size)))
    corr = np.fft.irfft(np.fft.rfft(a, size) * np.conj(np.fft.rfft(b, size)), size)
    max_lag = int(MOCAP_OFFSET_SEARCH_S * MOCAP_OFFSET_GRID_HZ)
    lags = np.arange(-max_lag, max_lag + 1)
    # corr[l] = sum_j a[j + l] b[j]: mocap at t + l step matches the gyro at t, so offset = l step
    overlap = grid.size - np.abs(lags)
    values = corr[lags % size] / np.maximum(overlap, 1) * grid.size / max(float(np.linalg.norm(a) * np.linalg.norm(b)),
                                                                           1e-300)
    best = int(np.argmax(values))
    shift = 0.0
    if 0 < best < values.size - 1:
        y0, y1, y2 = values[best - 1: best + 2]
        denom = y0 - 2 * y1 + y2
        shift = 0.5 * (y0 - y2) / denom if denom < 0 else 0.0
    inner = np.zeros(values.size, dtype=bool)
    inner[1:-1] = (values[1:-1] >= values[:-2]) & (values[1:-1] >= values[2:])
    others = inner & (np.abs(lags - lags[best]) * step > MOCAP_OFFSET_PEAK_EXCLUSION_S)
    second = float(values[others].max()) if others.any() else None
    return float((lags[best] + shift) * step), float(values[best]), second


def mocap_clock_offset(track: BodyTrack) -> dict:
    """Offset of the mocap clock to the clock of the track's gyro (the solutions' clock after ``window``):
    ``t_mocap = t_imu + offset``: coarse from the angular-rate magnitudes (:func:`_rate_magnitude_offset`),
    then refined by matching the mocap rotations to the integrated gyro (:func:`_refine_mocap_offset`).
    What a mocap latency of 5-50 ms does to the truth otherwise: it is taken ``offset`` late, ``|v| offset``
    in position (2 cm at 1 m/s, 20 ms). Returns ``{"offset_ms", "rate_offset_ms", "correlation",
    "second_peak", "usable"}`` (``usable``: correlation at least ``MOCAP_OFFSET_MIN_CORRELATION`` and the
    peak unambiguous, 0.05 above any other), or ``{"reason": ...}`` without a gyro.
    """
    if track.gyro_times is None or track.gyro_rates is None or len(track.gyro_times) < 10 or len(track) < 10:
        return {"reason": "no gyro samples for this agent: mocap clock offset not estimated"}
    try:
        coarse, correlation, second = _rate_magnitude_offset(track)
    except ValueError as exc:
        return {"reason": f"mocap clock offset not estimated: {exc}"}
    unambiguous = second is None or second < correlation - 0.05
    refined = _refine_mocap_offset(track, coarse)
    return {"offset_ms": refined * 1e3, "rate_offset_ms": coarse * 1e3, "correlation": correlation,
            "second_peak": second, "usable": bool(correlation >= MOCAP_OFFSET_MIN_CORRELATION and unambiguous)}


MOCAP_OFFSET_SEGMENT_S = 1.0  # s, segments with their own world-frame offset E and drift in _refine_mocap_offset
MOCAP_OFFSET_REFINE_S = 0.006  # s, +- search range around the rate-magnitude estimate


def _offset_cost(track: BodyTrack, gyro_orientation: Array, offset_s: float) -> float:
    """Mean squared misfit (rad^2) of the mocap rotations to the integrated gyro taken ``offset_s`` earlier:
    ``D_i = R_mocap(t_i) R_G(t_i - offset)^T`` is the gyro's world-frame offset, constant up to the gyro's
    drift, so per segment of ``MOCAP_OFFSET_SEGMENT_S`` the residual of ``log(E_s^T D_i)`` after a
    linear fit in time (``E_s``: the segment's chordal mean) is what a wrong offset leaves: ``w dt``."""
    tg = track.gyro_times
    tm = track.times - offset_s
    inside = (tm >= tg[0]) & (tm <= tg[-1])
    if inside.sum() < 10:
        return float("inf")
    tm = tm[inside]
    d = track.rotation[inside] @ np.swapaxes(gyro_orientation_at(tg, track.gyro_rates, gyro_orientation, tm), 1, 2)
    seg = ((tm - tm[0]) / MOCAP_OFFSET_SEGMENT_S).astype(np.intp)
    n_seg = int(seg[-1]) + 1
    total = np.zeros((n_seg, 3, 3))
    np.add.at(total, seg, d)
    u, _, vt = np.linalg.svd(total)
    e_ref = u @ vt
    e_ref[np.linalg.det(e_ref) < 0] *= -1.0
    rel = np.swapaxes(e_ref[seg], 1, 2) @ d  # within mrad of I: its skew part is log(rel) to O(angle^3)
    theta = 0.5 * np.stack([rel[:, 2, 1] - rel[:, 1, 2], rel[:, 0, 2] - rel[:, 2, 0], rel[:, 1, 0] - rel[:, 0, 1]], axis=1)
    count = np.bincount(seg, minlength=n_seg).astype(float)
    t_mean = np.bincount(seg, tm, n_seg) / np.maximum(count, 1.0)
    tc = tm - t_mean[seg]
    stt = np.bincount(seg, tc * tc, n_seg)
    cost = 0.0
    for axis in range(3):
        y = theta[:, axis]
        y_mean = np.bincount(seg, y, n_seg) / np.maximum(count, 1.0)
        yc = y - y_mean[seg]
        sty = np.bincount(seg, tc * yc, n_seg)
        cost += float(np.sum(yc * yc) - np.sum(np.where(stt > 0, sty * sty / np.where(stt > 0, stt, 1.0), 0.0)))
    return cost / tm.size


def _refine_mocap_offset(track: BodyTrack, offset_s: float) -> float:
    """The offset that best aligns the mocap rotations with the integrated gyro (:func:`_offset_cost`),
    searched within +-``MOCAP_OFFSET_REFINE_S`` of the rate-magnitude estimate ``offset_s``. Rotations,
    not rates: a rate from mocap differences has ``sqrt(2) sigma / dt`` of noise (0.17 rad/s at 1 mrad and
    120 Hz), the rotation only ``sigma``; measured on a 60 s simulator flight, window.clock's rate estimate was off by
    1.0 / -1.3 ms for the two drones, this one by -0.12 / 0.08 ms (relative truth P median 0.85 mm with a 20
    ms latency removed, 21 mm with it left in)."""
    from scipy.optimize import minimize_scalar

    gyro_orientation = integrate_gyro(track.gyro_times, track.gyro_rates)
    res = minimize_scalar(lambda o: _offset_cost(track, gyro_orientation, o),
                          bounds=(offset_s - MOCAP_OFFSET_REFINE_S, offset_s + MOCAP_OFFSET_REFINE_S),
                          method="bounded", options={"xatol": 1e-5})
    return float(res.x) if np.isfinite(res.fun) else offset_s


NOISE_DIFFERENCE_ORDER = 6  # order k of the noise differences in rotation_noise (Var = C(2k, k) sigma^2)


def rotation_noise(times: ArrayLike, rotations: ArrayLike, order: int = NOISE_DIFFERENCE_ORDER) -> float:
    """Per-axis orientation noise ``sigma`` (rad) of a rotation track: difference-based and robust.

    The increments ``d_i = log(R_i^T R_{i+1})`` are ``omega dt`` plus ``n_{i+1} - n_i`` (white noise ``n``
    of std ``sigma`` per axis); their ``(k - 1)``-th differences are ``k``-th differences of the noise, of
    variance ``C(2k, k) sigma^2`` (924 sigma^2 for k = 6), while a smooth motion contributes only its
    ``(k - 1)``-th derivative of ``omega`` times ``dt^k`` (difference-based variance estimation: Gasser,
    Sroka & Jennen-Steinmetz 1986; Hall, Kay & Titterington 1990). Only runs of regular spacing (within
    10 % of the median) are used and the scale is a MAD, so outliers and single manoeuvres do not
    inflate it. Noise-free data give the size of the motion's own k-th differences (1e-7 rad-ish).
    0.0 when fewer than ``k + 4`` samples.
    """
    t = np.asarray(times, dtype=float).reshape(-1)
    r = np.asarray(rotations, dtype=float).reshape(-1, 3, 3)
    if t.size < order + 4:
        return 0.0
    increments = so3_log(np.swapaxes(r[:-1], -1, -2) @ r[1:])
    return _difference_sigma(np.diff(t), np.diff(increments, n=order - 1, axis=0), order)


def position_noise(times: ArrayLike, positions: ArrayLike, order: int = NOISE_DIFFERENCE_ORDER) -> float:
    """Per-axis position noise ``sigma`` (m) of a track: the ``order``-th differences of the samples,
    as :func:`rotation_noise` (variance ``C(2k, k) sigma^2``, MAD, regular runs only)."""
    t = np.asarray(times, dtype=float).reshape(-1)
    p = np.asarray(positions, dtype=float).reshape(-1, 3)
    if t.size < order + 4:
        return 0.0
    return _difference_sigma(np.diff(t), np.diff(p, n=order, axis=0), order)


def _difference_sigma(dt: Array, differences: Array, order: int) -> float:
    """sigma from ``order``-th noise differences (one per run of ``order`` intervals), robust (MAD)."""
    irregular = (np.abs(dt - np.median(dt)) > 0.1 * np.median(dt)).astype(int)
    spans_irregular = np.convolve(irregular, np.ones(order, dtype=int), mode="valid") > 0
    e = differences[~spans_irregular]
    if e.shape[0] < 4:
        return 0.0
    mad = np.median(np.abs(e - np.median(e, axis=0)), axis=0)
    return float(1.4826 * np.median(mad) / np.sqrt(math.comb(2 * order, order)))


def slerp(rot_0: Array, rot_1: Array, fraction: ArrayLike) -> Array:
    """Geodesic interpolation ``R_0 exp(s log(R_0^T R_1))`` of stacked rotations (shortest arc)."""
    s = np.asarray(fraction, dtype=float)
    delta = so3_log(np.swapaxes(rot_0, -1, -2) @ rot_1)
    return rot_0 @ so3_exp(delta * s[..., None])


def symmetric_window(times: Array, t_query: float, half_width: float) -> tuple[int, int]:
    """Index range ``[lo, hi)`` of the samples within ``+-r`` of ``t_query``, where ``r <= half_width``
    is shrunk until the samples reach as far on both sides (near the end of the data or a gap, the fit
    interpolates over a narrower symmetric window instead of extrapolating a one-sided one)."""
    lo = int(np.searchsorted(times, t_query - half_width, side="left"))
    hi = int(np.searchsorted(times, t_query + half_width, side="right"))
    if hi <= lo:
        return lo, lo
    reach = min(half_width, t_query - times[lo], times[hi - 1] - t_query)
    if reach < 0:
        return lo, lo
    if reach < half_width:
        eps = 1e-9
        lo = int(np.searchsorted(times, t_query - reach - eps, side="left"))
        hi = int(np.searchsorted(times, t_query + reach + eps, side="right"))
    return lo, hi


MIN_DEGREE = 2  # a window too short for ``degree`` falls back to a lower degree, down to this


def local_polynomial(times: Array, values: Array, t_query: float, half_width: float,
                     degree: int) -> tuple[Array, int] | tuple[None, int]:
    """Least-squares polynomial fit of ``values`` (n, d) against ``times - t_query`` within ``+-half_width``
    (shrunk to a symmetric window by :func:`symmetric_window`).

    Returns the coefficients ``c`` (at least 3, d) of ``sum_k c_k (dt / half_width)^k`` and the number
    of samples used. A (shrunk) window with fewer than ``degree + 2`` samples is fitted with degree
    ``n - 2`` (its bias falls with the window); ``(None, n)`` when even a quadratic has fewer than 4.
    Value at ``t_query`` = ``c[0]``, first derivative = ``c[1] / half_width``, second = ``2 c[2] / half_width^2``.
    """
    lo, hi = symmetric_window(times, t_query, half_width)
    n = int(hi - lo)
    use = min(degree, n - 2)
    if use < MIN_DEGREE:
        return None, n
    u = (times[lo:hi] - t_query) / half_width
    vander = np.vander(u, use + 1, increasing=True)
    coeffs, *_ = np.linalg.lstsq(vander, values[lo:hi], rcond=None)
    return coeffs, n


def symmetric_windows(times: Array, t_query: ArrayLike, half_width: ArrayLike) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """:func:`symmetric_window` for many queries at once (``t_query`` and ``half_width`` broadcast):
    the index ranges ``[lo, hi)``, empty (``lo == hi``) where the single-query function returns one."""
    tq, h = np.broadcast_arrays(np.asarray(t_query, dtype=float), np.asarray(half_width, dtype=float))
    lo = np.searchsorted(times, tq - h, side="left")
    hi = np.searchsorted(times, tq + h, side="right")
    some = hi > lo
    if times.size == 0:
        return lo, lo.copy()
    first = times[np.minimum(lo, times.size - 1)]
    last = times[np.maximum(hi - 1, 0)]
    reach = np.minimum(h, np.minimum(tq - first, last - tq))
    empty = ~some | (reach < 0)
    shrink = ~empty & (reach < h)
    if shrink.any():
        eps = 1e-9
        lo = np.where(shrink, np.searchsorted(times, tq - reach - eps, side="left"), lo)
        hi = np.where(shrink, np.searchsorted(times, tq + reach + eps, side="right"), hi)
    hi = np.where(empty, lo, hi)
    return lo, hi


def _batched_fits(u: Array, mask: NDArray[np.bool_], values: Array, degrees: NDArray[np.intp],
                  n_coeffs: int, n_gains: int = 1) -> tuple[Array, Array]:
    """Least-squares polynomials, one per row: row ``k`` fits ``values[k, i]`` (``(k, L, d)``) against
    ``u[k, i]`` over the ``i`` with ``mask[k, i]``, with degree ``degrees[k]`` (rows with a degree below
    ``MIN_DEGREE`` are left NaN). Batched QR of the (masked) Vandermonde matrices, as accurate as ``lstsq``.

    Returns the first ``n_coeffs`` coefficients ``(k, n_coeffs, d)`` (NaN beyond a row's degree) and
    ``||w||`` ``(k,)``, the norm of the weights with ``c_0 = w @ y`` (``sqrt((V^T V)^-1)_00``); with
    ``n_gains`` > 1, ``(k, n_gains)``: the same for ``c_0 .. c_{n_gains - 1}``."""
    k, _, d = values.shape
    coeffs = np.full((k, n_coeffs, d), np.nan)
    wnorm = np.full((k, n_gains), np.nan)
    for deg in np.unique(degrees):
        if deg < MIN_DEGREE:
            continue
        rows = np.flatnonzero(degrees == deg)
        m = mask[rows]
        vander = np.where(m[..., None], u[rows][..., None] ** np.arange(deg + 1.0), 0.0)  # (g, L, p)
        q, r = np.linalg.qr(vander)
        qty = np.swapaxes(q, -1, -2) @ np.where(m[..., None], values[rows], 0.0)  # (g, p, d)
        c = np.linalg.solve(r, qty)
        take = min(n_coeffs, deg + 1)
        coeffs[rows, :take] = c[:, :take]
        e = np.zeros((rows.size, deg + 1, n_gains))
        e[:, np.arange(n_gains), np.arange(n_gains)] = 1.0
        wnorm[rows] = np.linalg.norm(np.linalg.solve(np.swapaxes(r, -1, -2), e), axis=1)
    return coeffs, (wnorm[:, 0] if n_gains == 1 else wnorm)


def local_polynomials(times: Array, values: Array, t_query: ArrayLike, half_width: float, degree: int,
                      n_coeffs: int = 3, n_gains: int = 1) -> tuple[Array, NDArray[np.intp], Array]:
    """:func:`local_polynomial` at many query times at once: ``(coeffs (m, n_coeffs, d), n (m,), ||w|| (m,))``,
    NaN coefficients where the single-query function returns None (fewer than 4 samples in the symmetric
    window); ``||w||`` is the norm of the weights giving ``c_0`` (the fit's noise gain), ``(m, n_gains)``
    for ``c_0 .. c_{n_gains - 1}`` when ``n_gains`` > 1 (``c_1``'s: the slope's noise gain, times half_width)."""
    tq = np.atleast_1d(np.asarray(t_query, dtype=float))
    vals = np.asarray(values, dtype=float).reshape(len(times), -1)
    lo, hi = symmetric_windows(times, tq, half_width)
    n = hi - lo
    degrees = np.minimum(degree, n - 2)
    width = int(n.max()) if n.size else 0
    if width == 0:
        gains = np.full(tq.size, np.nan) if n_gains == 1 else np.full((tq.size, n_gains), np.nan)
        return np.full((tq.size, n_coeffs, vals.shape[1]), np.nan), n, gains
    idx = lo[:, None] + np.arange(width)
    mask = idx < hi[:, None]
    idx = np.minimum(idx, len(times) - 1)
    u = (times[idx] - tq[:, None]) / half_width
    coeffs, wnorm = _batched_fits(u, mask, vals[idx], degrees, n_coeffs, n_gains)
    return coeffs, n, wnorm


def truth_at(track: BodyTrack, t_query_s: ArrayLike, config: TruthConfig = TruthConfig()) -> TruthAt:
    """Interpolated and smoothed body truth of one agent at ``t_query_s`` (s); see the module docstring."""
    tq = np.atleast_1d(np.asarray(t_query_s, dtype=float))
    m = tq.shape[0]
    pos = np.full((m, 3), np.nan)
    vel = np.full((m, 3), np.nan)
    acc = np.full((m, 3), np.nan)
    rot = np.full((m, 3, 3), np.nan)
    reasons: list[str | None] = [None] * m
    t = track.times
    name = track.agent
    if len(track) < 2:
        if len(track) == 0 and track.invalid:
            reason = (f"no valid mocap pose for agent {name} ({track.invalid} samples, all non-finite or with a "
                      "zero quaternion)")
        else:
            reason = f"no mocap samples for agent {name}" if len(track) == 0 else f"only one mocap sample for agent {name}"
        reasons = [reason] * m
        return TruthAt(tq, pos, vel, acc, rot, reasons)
    idx = np.clip(np.searchsorted(t, tq, side="right"), 1, len(t) - 1)
    t0, t1 = t[idx - 1], t[idx]
    inside = (tq >= t[0]) & (tq <= t[-1])
    gap = t1 - t0
    good = []
    pos_sigma = np.full(m, np.nan)
    p_noise = track.position_noise if track.position_noise is not None else position_noise(t, track.position)
    # the local fits of every query at once (batched QR; the same fits as local_polynomial, query by query)
    fit = inside & (gap <= config.max_gap)
    cand = np.flatnonzero(fit)
    coeffs, n_fit, gains = local_polynomials(t, track.position, tq[cand], config.half_width, config.degree,
                                             n_gains=2)
    w_norm, v_sigma = gains[:, 0], p_noise * gains[:, 1] / config.half_width  # predicted 1-sigma of p and v
    wide, _, _ = local_polynomials(t, track.position, tq[cand], config.accel_half_width, 2)
    fitted = dict(zip(cand.tolist(), range(cand.size), strict=True))
    for i in range(m):
        if not inside[i]:
            reasons[i] = (f"t_ref outside the mocap time range of agent {name} "
                          f"[{t[0]:.3f}, {t[-1]:.3f}] s (t_ref {tq[i]:.3f} s)")
        elif gap[i] > config.max_gap:
            reasons[i] = (f"mocap gap of {gap[i] * 1e3:.0f} ms around t_ref for agent {name} "
                          f"(max {config.max_gap * 1e3:.0f} ms)")
        else:
            j = fitted[i]
            if not np.isfinite(coeffs[j, 0, 0]):
                reasons[i] = (f"only {n_fit[j]} mocap samples in a symmetric window of at most "
                              f"+-{config.half_width * 1e3:.0f} ms around t_ref for agent {name} (need {MIN_DEGREE + 2})")
                continue
            if v_sigma[j] > config.max_velocity_sigma:
                lo_s, hi_s = symmetric_windows(t, tq[i], config.half_width)
                lo_s, hi_s = int(lo_s), max(int(hi_s), int(lo_s) + 1)
                reasons[i] = (f"mocap gap or end of data near t_ref for agent {name}: the symmetric fit window "
                              f"holds only {n_fit[j]} samples ({(t[lo_s] - tq[i]) * 1e3:.0f} to "
                              f"+{(t[hi_s - 1] - tq[i]) * 1e3:.0f} ms), velocity truth 1-sigma "
                              f"{v_sigma[j] * 1e2:.1f} cm/s (max {config.max_velocity_sigma * 1e2:g})")
                continue
            pos[i] = coeffs[j, 0]
            vel[i] = coeffs[j, 1] / config.half_width
            pos_sigma[i] = p_noise * float(w_norm[j])
            if np.isfinite(wide[j, 2, 0]):
                acc[i] = 2.0 * wide[j, 2] / config.accel_half_width**2
            good.append(i)
    sigma_rot = np.full(m, np.nan)
    window = np.full(m, np.nan)
    if config.rotation not in ("adaptive", "smoothed", "slerp"):
        raise ValueError(f"unknown rotation interpolation {config.rotation!r} (adaptive, smoothed or slerp)")
    noise = track.rotation_noise if track.rotation_noise is not None else rotation_noise(t, track.rotation)
    if good:
        g = np.asarray(good)
        frac = (tq[g] - t0[g]) / gap[g]
        rot[g] = slerp(track.rotation[idx[g] - 1], track.rotation[idx[g]], frac)
        sigma_rot[g] = noise  # SLERP between two samples: about sigma per axis
        window[g] = 0.0
        aided = np.zeros(g.shape[0], dtype=bool)
        if config.gyro_aided and track.gyro_times is not None and track.gyro_rates is not None:
            aided = (tq[g] >= track.gyro_times[0]) & (tq[g] <= track.gyro_times[-1]) if len(track.gyro_times) > 1 \
                else aided
            if aided.any():
                ga = gyro_aided_rotation(track, tq[g[aided]], config.max_gap)
                rot[g[aided]], sigma_rot[g[aided]], window[g[aided]] = ga.rotation, ga.sigma, ga.half_width
        if config.rotation != "slerp":
            for i in g[~aided]:
                rot[i], window[i], sigma_rot[i] = smooth_rotation(
                    t, track.rotation, tq[i], rot[i], noise, config,
                    adaptive=config.rotation == "adaptive")
    return TruthAt(tq, pos, vel, acc, rot, reasons, sigma_rot, window, pos_sigma)


def _center_weights(u: Array, degree: int) -> Array:
    """Weights ``w`` with ``c_0 = w @ y`` for the least-squares polynomial fit of degree ``degree`` at ``u``."""
    vander = np.vander(u, degree + 1, increasing=True)
    return np.linalg.pinv(vander)[0]


def smooth_rotation(times: Array, rotations: Array, t_query: float, base: Array, sigma: float,
                    config: TruthConfig = TruthConfig(), adaptive: bool = True) -> tuple[Array, float, float]:
    """Smoothed ``R(t_query) = base exp(c(t_query))``, ``c`` a local polynomial fit of ``log(base^T R_i)``.

    ``times`` (n,) s and ``rotations`` (n, 3, 3) are the track, ``base`` the SLERP at ``t_query`` (the
    local reference of the tangent space), ``sigma`` the track's per-axis orientation noise (rad).
    ``adaptive``: the half-width is chosen by the ICI rule of the module docstring on
    ``h_k = h_0 growth^k <= rotation_half_width`` (``h_0``: the smallest window holding ``degree + 2``
    samples); else the fixed window ``+-rotation_half_width``. Windows are symmetric
    (:func:`symmetric_window`) and stop where a sample is over ``max_chart_angle`` from ``base``; a window
    with fewer than ``degree + 2`` samples is fitted with degree ``n - 2`` (at least 2).

    Returns the rotation, the half-width used (0.0: too few samples, ``base`` returned) and the
    predicted per-axis standard deviation ``sigma ||w||`` of the result (``sigma`` for ``base``).
    """
    h_max = config.rotation_half_width
    lo, hi = symmetric_window(times, t_query, h_max)
    if hi - lo < MIN_DEGREE + 2:
        return base, 0.0, sigma
    dt = times[lo:hi] - t_query
    chart = so3_log(base.T @ rotations[lo:hi])
    far = np.linalg.norm(chart, axis=1) > config.max_chart_angle
    if far.any():  # the symmetric reach stops before the first sample too far from base on either side
        reach = np.min(np.abs(dt[far])) - 1e-9
        if reach <= 0:
            return base, 0.0, sigma
        h_max = min(h_max, reach)
    if not adaptive:
        a, b = symmetric_window(dt, 0.0, h_max)
        use = min(config.rotation_degree, b - a - 2)
        if use < MIN_DEGREE:
            return base, 0.0, sigma
        w = _center_weights(dt[a:b] / h_max, use)
        return base @ so3_exp(w @ chart[a:b]), float(h_max), float(sigma * np.linalg.norm(w))
    degree = config.rotation_degree
    order = np.argsort(np.abs(dt))
    need = degree + 2
    h0 = float(np.abs(dt[order[min(need, len(dt)) - 1]])) if len(dt) else h_max
    grid = [h0]
    while grid[-1] * config.ici_growth < h_max:
        grid.append(grid[-1] * config.ici_growth)
    if grid[-1] < h_max:
        grid.append(h_max)
    noise = max(float(sigma), 1e-12)  # noise-free data: intervals of zero width, the shortest window wins
    # every grid window's fit at once (batched QR), then the ICI rule walks them in order
    hs = np.asarray(grid, dtype=float)
    a, b = symmetric_windows(dt, 0.0, np.minimum(hs, h_max))
    width = int((b - a).max())
    idx = a[:, None] + np.arange(width)
    mask = idx < b[:, None]
    idx = np.minimum(idx, len(dt) - 1)
    coeffs, w_norms = _batched_fits(dt[idx] / hs[:, None], mask, chart[idx], np.minimum(degree, b - a - 2), 1)
    best: tuple[Array, float, float] | None = None
    lower = np.full(3, -np.inf)
    upper = np.full(3, np.inf)
    for k, h in enumerate(grid):
        if not np.isfinite(w_norms[k]):  # fewer than MIN_DEGREE + 2 samples
            continue
        estimate = coeffs[k, 0]
        spread = config.ici_gamma * noise * float(w_norms[k])
        lower = np.maximum(lower, estimate - spread)
        upper = np.minimum(upper, estimate + spread)
        if best is not None and np.any(upper - lower < 2.0 * config.ici_rc * spread):
            break
        best = (estimate, float(h), float(sigma * w_norms[k]))
    if best is None:
        return base, 0.0, sigma
    return base @ so3_exp(best[0]), best[1], best[2]


# --- gyro-aided rotation ------------------------------------------------------------------------------------------


def _quat_multiply(a: Array, b: Array) -> Array:
    """Hamilton product of stacked xyzw quaternions."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def integrate_gyro(times: ArrayLike, rates: ArrayLike) -> Array:
    """Orientation ``R_G(t_j)`` (k, 3, 3) of the integrated gyro, ``R_G(t_0) = I``, ``dR_G/dt = R_G [w]x``.

    Each step rotates by ``exp((w_j + w_{j+1}) / 2 dt)`` (trapezoid); the running product is a prefix
    product by recursive doubling (log2(k) vectorised quaternion products, no per-sample Python loop).
    """
    t = np.asarray(times, dtype=float).reshape(-1)
    w = np.asarray(rates, dtype=float).reshape(-1, 3)
    q = np.tile([0.0, 0.0, 0.0, 1.0], (t.size, 1))
    if t.size > 1:
        q[1:] = matrix_to_quat(so3_exp(0.5 * (w[1:] + w[:-1]) * np.diff(t)[:, None]))
    step = 1
    while step < t.size:
        q[step:] = _quat_multiply(q[:-step], q[step:])
        step *= 2
    return quat_to_matrix(q / np.linalg.norm(q, axis=1, keepdims=True))


def gyro_orientation_at(times: Array, rates: Array, orientation: Array, t_query: ArrayLike) -> Array:
    """``R_G`` at ``t_query`` from the integrated samples: the last sample before, rotated by the rate at
    the middle of the remaining interval (rate linear between samples)."""
    tq = np.atleast_1d(np.asarray(t_query, dtype=float))
    j = np.clip(np.searchsorted(times, tq, side="right") - 1, 0, times.size - 2)
    tau = tq - times[j]
    mid = rates[j] + (rates[j + 1] - rates[j]) * (0.5 * tau / (times[j + 1] - times[j]))[:, None]
    return orientation[j] @ so3_exp(mid * tau[:, None])


SPLINE_EPS = 1e-6  # precision of the diffuse prior on each segment's first state (value and slope)


def _spline_system(u: Array, starts: Array, lam: float) -> tuple[Array, float]:
    """Upper banded precision ``A`` (4, 2N) of the white-acceleration model x = (f, f') observed in unit
    noise, with process noise ``lam`` per unit time (``u`` in sample units) and its prior log-determinant.

    Transition ``F = [[1, h], [0, 1]]``, ``Q = lam [[h^3/3, h^2/2], [h^2/2, h]]``; no transition into a
    segment start (``starts``), whose state gets the diffuse prior ``SPLINE_EPS I`` instead.
    """
    n = u.shape[0]
    link = np.flatnonzero(~starts[1:])
    h = np.diff(u)[link]
    det = lam * lam * h**4 / 12.0  # det Q
    wi = np.stack([np.stack([lam * h, -lam * h**2 / 2], -1), np.stack([-lam * h**2 / 2, lam * h**3 / 3], -1)], 1)
    wi /= det[:, None, None]  # Q^-1
    f = np.zeros((h.size, 2, 2))
    f[:, 0, 0] = f[:, 1, 1] = 1.0
    f[:, 0, 1] = h
    ftw = np.swapaxes(f, 1, 2) @ wi  # J^T Q^-1 J with J = [-F, I] (x_{k+1} - F x_k = J [x_k; x_{k+1}])
    blocks = np.empty((h.size, 4, 4))
    blocks[:, :2, :2] = ftw @ f
    blocks[:, :2, 2:] = -ftw
    blocks[:, 2:, :2] = -np.swapaxes(ftw, 1, 2)
    blocks[:, 2:, 2:] = wi
    ab = np.zeros((4, 2 * n))
    for a in range(4):
        for b in range(a, 4):
            ab[3 + a - b, 2 * link + b] += blocks[:, a, b]
    ab[3, 0::2] += 1.0
    first = np.flatnonzero(starts)
    ab[3, 2 * first] += SPLINE_EPS
    ab[3, 2 * first + 1] += SPLINE_EPS
    log_det_prior = -float(np.sum(np.log(det))) + 2 * first.size * math.log(SPLINE_EPS)
    return ab, log_det_prior


def _spline_fit(u: Array, y: Array, starts: Array, lam: float) -> tuple[Array, float, float, Array] | None:
    """MAP states (N, 2, d) of the smoother, its negative log marginal likelihood with the noise variance
    profiled out, that variance, and the Cholesky factor; ``None`` if the system is not positive definite."""
    from scipy.linalg import cho_solve_banded, cholesky_banded

    n, d = y.shape
    ab, log_det_prior = _spline_system(u, starts, lam)
    try:
        factor = cholesky_banded(ab, lower=False)
    except np.linalg.LinAlgError:
        return None
    rhs = np.zeros((2 * n, d))
    rhs[0::2] = y
    x = cho_solve_banded((factor, False), rhs).reshape(n, 2, d)
    link = np.flatnonzero(~starts[1:])
    h = np.diff(u)[link]
    dx0 = x[link + 1, 0] - x[link, 0] - h[:, None] * x[link, 1]  # process residuals, in Q's eigen-free form:
    dx1 = x[link + 1, 1] - x[link, 1]
    # (dx0, dx1) Q^-1 (dx0, dx1)^T with Q^-1 = 12 / (lam h^4) [[h, -h^2/2], [-h^2/2, h^3/3]]
    energy = 12.0 / (lam * h[:, None] ** 4) * (h[:, None] * dx0**2 - h[:, None] ** 2 * dx0 * dx1
                                               + h[:, None] ** 3 / 3 * dx1**2)
    residual = y - x[:, 0]
    quad = float(np.sum(residual**2) + np.sum(energy) + SPLINE_EPS * np.sum(x[starts] ** 2))
    scale = quad / (n * d)
    if not scale > 0:
        return None
    nll = 0.5 * d * (n * math.log(scale) + 2.0 * float(np.sum(np.log(factor[3]))) - log_det_prior)
    return x, nll, scale, factor


def smoothing_spline_ml(u: Array, y: Array, starts: Array, log_lam_range: tuple[float, float] = (-40.0, 0.0)
                        ) -> tuple[float, Array, float, Array]:
    """Cubic smoothing spline (white-acceleration fixed-interval smoother) of ``y`` (N, d) at ``u`` (sample
    units), its process-noise intensity ``lam`` (relative to the measurement noise) maximising the marginal
    likelihood: a grid of log lam in steps of 4, then golden-section to 0.1. Returns lam, the states
    (N, 2, d), the ML noise variance and the Cholesky factor."""
    def nll(log_lam: float) -> float:
        fit = _spline_fit(u, y, starts, math.exp(log_lam))
        return math.inf if fit is None else fit[1]

    grid = np.arange(log_lam_range[0], log_lam_range[1] + 1e-9, 4.0)
    values = [nll(v) for v in grid]
    k = int(np.argmin(values))
    lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)]
    golden = (math.sqrt(5.0) - 1.0) / 2.0
    c1, c2 = hi - golden * (hi - lo), lo + golden * (hi - lo)
    f1, f2 = nll(c1), nll(c2)
    while hi - lo > 0.1:
        if f1 < f2:
            hi, c2, f2 = c2, c1, f1
            c1 = hi - golden * (hi - lo)
            f1 = nll(c1)
        else:
            lo, c1, f1 = c1, c2, f2
            c2 = lo + golden * (hi - lo)
            f2 = nll(c2)
    lam = math.exp(0.5 * (lo + hi))
    fit = _spline_fit(u, y, starts, lam)
    if fit is None:
        raise np.linalg.LinAlgError("smoothing spline: no positive-definite system in the lambda range")
    return lam, fit[0], fit[2], fit[3]


def _spline_at(u: Array, x: Array, starts: Array, lam: float, uq: Array) -> tuple[Array, Array, Array]:
    """Posterior mean (m, d) of the value at ``uq`` between the bracketing states (the cubic Hermite
    interpolant of value and slope, which is the smoothing spline there), and the interpolation weights on
    the two bracketing states: ``value = c0 @ x[k] + c1 @ x[k + 1]`` with ``c0, c1`` (m, 2), and ``k``."""
    k = np.clip(np.searchsorted(u, uq, side="right") - 1, 0, u.size - 2)
    h = u[k + 1] - u[k]
    s = np.clip((uq - u[k]) / h, 0.0, 1.0)
    h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
    c0 = np.stack([h00, h10 * h], -1)
    c1 = np.stack([h01, h11 * h], -1)
    value = np.einsum("mi,mid->md", c0, x[k]) + np.einsum("mi,mid->md", c1, x[k + 1])
    return value, np.concatenate([c0, c1], axis=1), k


def _spline_weight_norms(u: Array, starts: Array, lam: float, coeffs: Array, k: Array, uq: Array,
                         walk: float = 0.0) -> Array:
    """Variance factor of the spline's value at each query, in units of the per-sample noise variance:
    ``||w||^2 + walk sum_ij w_i w_j min(|u_i - u|, |u_j - u|) [same side]``, ``w = H A^-1 c`` the weights on
    the samples (``c``: the query's coefficients on the states ``k``, ``k + 1``). The second term is the
    variance a random walk of intensity ``walk`` (per sample unit, relative to the noise) adds: the
    gyro's angle random walk between the samples and the query. ``A^-1 c`` decays geometrically away from
    ``k`` (as ``exp(-d / (sqrt(2) lam^(-1/4)))``, d in samples), so each is solved on the principal block
    of the states within +-``8 lam^(-1/4) + 8`` samples of ``k`` (the weights beyond are below 0.4 % of the
    peak): O(block) per query, not O(N)."""
    from scipy.linalg import cho_solve_banded, cholesky_banded

    n = u.size
    reach = int(min(n, math.ceil(8.0 * lam ** -0.25) + 8))
    full, _ = _spline_system(u, starts, lam)
    norm2 = np.empty(k.size)
    for i, ki in enumerate(k):
        lo, hi = max(0, int(ki) - reach), min(n, int(ki) + 2 + reach)
        ab = full[:, 2 * lo: 2 * hi].copy()  # the principal block (the states outside held fixed)
        ab[0, :3] = 0.0  # upper-band entries that couple to states before the block
        ab[1, :2] = 0.0
        ab[2, :1] = 0.0
        rhs = np.zeros(2 * (hi - lo))
        rhs[2 * (int(ki) - lo): 2 * (int(ki) - lo) + 4] = coeffs[i]
        try:
            w = cho_solve_banded((cholesky_banded(ab, lower=False), False), rhs)[0::2]
        except np.linalg.LinAlgError:
            norm2[i] = np.nan
            continue
        total = float(np.sum(w * w))
        if walk > 0:
            lag = u[lo:hi] - uq[i]
            for side in (lag >= 0, lag < 0):  # sum_k (|lag_k| - |lag_k-1|) (sum of w beyond k)^2, outward
                order = np.argsort(np.abs(lag[side]))
                dist = np.abs(lag[side])[order]
                tail = np.cumsum(w[side][order][::-1])[::-1]
                total += walk * float(np.sum(np.diff(dist, prepend=0.0) * tail**2))
        norm2[i] = total
    return norm2


GYRO_BIAS_ITERATIONS = 2  # constant-bias fits before the spline (the second removes the first's linearisation error)


def _offset_drift_bias(times: Array, rotations: Array, offset: Array) -> Array:
    """Constant gyro bias ``b`` (3,) that explains the drift of ``E = R_mocap R_G^T``: ``dE/dt = -[R_W_B b]x E``,
    so ``log(E_i E_m^T) = c - M_i b`` with ``M_i = int_{t_m}^{t_i} R_W_B dt`` (trapezoid over the mocap
    rotations, ``m`` the middle sample): linear least squares in ``(c, b)`` over all samples (the mocap
    noise averages out over the flight; a slowly varying bias leaves a drift the spline follows)."""
    n = times.shape[0]
    if n < 10:
        return np.zeros(3)
    mid = n // 2
    theta = so3_log(offset @ offset[mid].T)
    steps = 0.5 * (rotations[1:] + rotations[:-1]) * np.diff(times)[:, None, None]
    integral = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(steps, axis=0)])
    integral -= integral[mid]
    design = np.concatenate([np.broadcast_to(np.eye(3), (n, 3, 3)), -integral], axis=2).reshape(3 * n, 6)
    solution, *_ = np.linalg.lstsq(design, theta.reshape(3 * n), rcond=None)
    return solution[3:]


@dataclass
class GyroAided:
    """Gyro-aided orientation at query times: rotation (m, 3, 3), predicted per-axis 1-sigma (m,) of its mocap
    noise part (rad), the spline's equivalent half-width (s, (m,)), and the ML smoothing intensity."""

    rotation: Array
    sigma: Array
    half_width: Array
    lam: float


@dataclass
class _GyroFit:
    """The per-track part of :func:`gyro_aided_rotation` (independent of the query times)."""

    source: tuple  # (times, rotation, gyro_times, gyro_rates) arrays it was computed from (identity = cache key)
    max_gap: float
    gyro_times: Array
    gyro_rates: Array  # bias-corrected
    gyro_orientation: Array
    t0: float
    unit: float
    u: Array
    states: Array
    starts: Array
    lam: float
    noise: float
    walk: float
    bias: Array


_GYRO_FITS: list[_GyroFit] = []  # the last few fits: evaluate asks the same track for windows, then for its report


def _gyro_fit(track: BodyTrack, max_gap: float) -> _GyroFit:
    for fit in _GYRO_FITS:
        if fit.max_gap == max_gap and all(x is y for x, y in zip(
                fit.source, (track.times, track.rotation, track.gyro_times, track.gyro_rates), strict=True)):
            return fit
    tg = np.asarray(track.gyro_times, dtype=float)
    raw = np.asarray(track.gyro_rates, dtype=float)
    t = track.times
    inside = (t >= tg[0]) & (t <= tg[-1])
    tm, rm = t[inside], track.rotation[inside]
    bias = np.zeros(3)
    for _ in range(GYRO_BIAS_ITERATIONS + 1):
        wg = raw - bias
        r_g = integrate_gyro(tg, wg)
        offset = rm @ np.swapaxes(gyro_orientation_at(tg, wg, r_g, tm), 1, 2)
        if _ < GYRO_BIAS_ITERATIONS:
            bias = bias + _offset_drift_bias(tm, rm, offset)
    q = matrix_to_quat(offset)
    flips = np.sign(np.sum(q[1:] * q[:-1], axis=1))
    flips[flips == 0] = 1.0
    q[1:] *= np.cumprod(flips)[:, None]
    unit = float(np.median(np.diff(tm)))
    u = (tm - tm[0]) / unit
    gyro_gap = np.diff(tg) > 5.0 * float(np.median(np.diff(tg)))
    crossed = np.zeros(tm.size, dtype=bool)  # a gyro gap between two mocap samples: E jumps there
    if gyro_gap.any():
        gap_index = np.searchsorted(tm, tg[1:][gyro_gap], side="left")
        crossed[gap_index[gap_index < tm.size]] = True
    starts = np.concatenate([[True], np.diff(tm) > max_gap]) | crossed
    lam, states, _, _ = smoothing_spline_ml(u, q, starts)
    noise = track.rotation_noise if track.rotation_noise is not None else rotation_noise(t, track.rotation)
    # the gyro's white rate noise (difference-based, per sample) -> angle random walk density^2 in rad^2/s
    walk_density2 = position_noise(tg, raw) ** 2 * float(np.median(np.diff(tg)))
    walk = walk_density2 * unit / max(noise, 1e-12) ** 2  # per sample unit, relative to the mocap noise
    fit = _GyroFit((track.times, track.rotation, track.gyro_times, track.gyro_rates), max_gap, tg, wg, r_g,
                   float(tm[0]), unit, u, states, starts, lam, float(noise), float(walk), bias)
    _GYRO_FITS.insert(0, fit)
    del _GYRO_FITS[8:]
    return fit


def gyro_aided_rotation(track: BodyTrack, t_query_s: ArrayLike, max_gap: float = 0.05) -> GyroAided:
    """``R_W_B(t) = E(t) R_G(t)``: the integrated gyro ``R_G`` carries the attitude's fast motion, the
    mocap only has to fix its slowly drifting world-frame offset ``E = R_W_B R_G^T``.

    ``E_i = R_mocap(t_i) R_G(t_i)^T`` moves only by the gyro's errors (``dE/dt = -[R_W_B b]x E`` for a
    bias ``b``, plus the angle random walk), so it can be averaged over seconds where the attitude itself
    cannot (its spectrum reaches 2-3 Hz on the simulator's loops: a mocap-only smoother is limited to
    ~0.15-0.19 sigma per axis, the Wiener limit of that spectrum). A constant bias is fitted first
    (:func:`_offset_drift_bias`, twice) and removed from the rates. The quaternion components of ``E``
    (sign made continuous) are then smoothed by a cubic smoothing spline - the fixed-interval smoother of
    a white-acceleration model, solved as one banded system - whose intensity is chosen by maximum
    marginal likelihood (no tuning; the measurement variance is profiled out), split at mocap gaps over
    ``max_gap`` and at gyro gaps over 5 median sample intervals. The 1-sigma (per axis) is that of the
    mocap noise through the spline's weights plus the gyro's angle random walk between the samples and
    ``t`` (its density from the rates' difference-based noise), see :func:`_spline_weight_norms`.
    """
    tq = np.atleast_1d(np.asarray(t_query_s, dtype=float))
    fit = _gyro_fit(track, max_gap)
    uq = (tq - fit.t0) / fit.unit
    value, coeffs, k = _spline_at(fit.u, fit.states, fit.starts, fit.lam, uq)
    value /= np.linalg.norm(value, axis=1, keepdims=True)
    rotation = quat_to_matrix(value) @ gyro_orientation_at(fit.gyro_times, fit.gyro_rates, fit.gyro_orientation, tq)
    norm2 = _spline_weight_norms(fit.u, fit.starts, fit.lam, coeffs, k, uq, fit.walk)
    half_width = 0.5 * fit.unit / np.maximum(norm2, 1e-12)  # a uniform window of the same variance, half, in s
    return GyroAided(rotation, fit.noise * np.sqrt(norm2), half_width, fit.lam)


def coop_truth(observer: TruthAt, target: TruthAt) -> tuple[Array, Array, Array, Array]:
    """Relative truth in B1 (DESIGN.md): P = R_W_B1^T (p2 - p1), V = R_W_B1^T (v2 - v1), R = R_W_B1^T R_W_B2.

    Also returns the relative acceleration ``R_W_B1^T (a2 - a1)`` (excitation diagnostic). Shapes
    (m, 3), (m, 3), (m, 3, 3), (m, 3).
    """
    r1t = np.swapaxes(observer.rotation, -1, -2)
    p = np.einsum("nij,nj->ni", r1t, target.position - observer.position)
    v = np.einsum("nij,nj->ni", r1t, target.velocity - observer.velocity)
    r = r1t @ target.rotation
    a = np.einsum("nij,nj->ni", r1t, target.acceleration - observer.acceleration)
    return p, v, r, a


@dataclass
class SingleTruth:
    """Single-agent truth in B at query times: V, chi, roll, pitch, landmark positions F (m, L, 3)."""

    velocity: Array
    gravity: Array
    roll: Array
    pitch: Array
    features: Array | None


def single_truth(state: TruthAt, gravity: float, landmarks_w: ArrayLike | None = None) -> SingleTruth:
    """``V = R_W_B^T v``, ``chi = R_W_B^T g_W`` (g_W = [0, 0, -g]), roll/pitch from chi,
    ``F_k = R_W_B^T (L_k - p)`` for each rig landmark."""
    rt = np.swapaxes(state.rotation, -1, -2)
    g_w = np.array([0.0, 0.0, -float(gravity)])
    v = np.einsum("nij,nj->ni", rt, state.velocity)
    chi = np.einsum("nij,j->ni", rt, g_w)
    with np.errstate(invalid="ignore"):
        roll, pitch = roll_pitch_from_gravity(chi)
    features = None
    if landmarks_w is not None and len(np.asarray(landmarks_w)):
        lm = np.asarray(landmarks_w, dtype=float).reshape(-1, 3)
        rel = lm[None, :, :] - state.position[:, None, :]
        features = np.einsum("nij,nkj->nki", rt, rel)
    return SingleTruth(v, chi, roll, pitch, features)


def sampled_truth_at(agent: str, t_ns: ArrayLike, position: ArrayLike, velocity: ArrayLike,
                     acceleration: ArrayLike, q_w_b: ArrayLike, t_query_s: ArrayLike) -> TruthAt:
    """Interpolate a densely sampled exact truth (the simulator's ``truth`` table) at ``t_query_s``.

    Position: cubic Hermite from (p, v); velocity: cubic Hermite from (v, a); rotation: SLERP. At
    200 Hz this is exact to well below a micrometre, so it can check the mocap-derived truth.
    Queries outside the sampled range get a reason.
    """
    t = np.asarray(t_ns, dtype=np.int64).astype(float) * NS
    p = np.asarray(position, dtype=float).reshape(-1, 3)
    v = np.asarray(velocity, dtype=float).reshape(-1, 3)
    a = np.asarray(acceleration, dtype=float).reshape(-1, 3)
    r = quat_to_matrix(np.asarray(q_w_b, dtype=float).reshape(-1, 4))
    tq = np.atleast_1d(np.asarray(t_query_s, dtype=float))
    m = tq.shape[0]
    out = TruthAt(tq, np.full((m, 3), np.nan), np.full((m, 3), np.nan), np.full((m, 3), np.nan),
                  np.full((m, 3, 3), np.nan), [None] * m)
    if t.size < 2:
        out.reasons = [f"no simulator truth for agent {agent}"] * m
        return out
    inside = (tq >= t[0]) & (tq <= t[-1])
    for i in np.flatnonzero(~inside):
        out.reasons[i] = f"t_ref outside the simulator truth of agent {agent}"
    g = np.flatnonzero(inside)
    k = np.clip(np.searchsorted(t, tq[g], side="right"), 1, t.size - 1)
    h = (t[k] - t[k - 1])[:, None]
    s = ((tq[g] - t[k - 1]) / h[:, 0])[:, None]
    h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
    out.position[g] = h00 * p[k - 1] + h10 * h * v[k - 1] + h01 * p[k] + h11 * h * v[k]
    out.velocity[g] = h00 * v[k - 1] + h10 * h * a[k - 1] + h01 * v[k] + h11 * h * a[k]
    out.acceleration[g] = (1 - s) * a[k - 1] + s * a[k]
    out.rotation[g] = slerp(r[k - 1], r[k], s[:, 0])
    return out


def mocap_quality(track: BodyTrack, config: TruthConfig = TruthConfig(), n_probe: int = 200,
                  truth: TruthAt | None = None) -> dict:
    """Rate, gaps, dropped outliers (:func:`pose_outliers`) and noise of one agent's mocap, for the report.

    Position noise is the RMS residual (per axis, degrees-of-freedom corrected) of the same local fits
    the truth uses, at up to ``n_probe`` evenly spread times, in mm; orientation noise is the
    difference-based estimate of :func:`rotation_noise` (the one the rotation smoothing uses), in deg.
    ``rotation_window_ms_median`` (full width) and ``rotation_sigma_deg_median`` (predicted per-axis
    1-sigma of the smoothed orientation, the truth's own uncertainty) are medians over up to 50 probes, or
    over the valid rows of ``truth`` when given (the truth the evaluation computed at the solutions' t_ref:
    the rotation smoothing is the costly part, so it is not run a second time for the report).
    """
    n = len(track)
    if n < 2:
        return {"samples": n, "outliers_dropped": track.outliers, "rate_hz": None, "gaps_over_max": 0,
                "longest_gap_ms": None,
                "position_noise_mm": None, "rotation_noise_deg": None, "rotation_window_ms_median": None,
                "rotation_sigma_deg_median": None}
    dt = np.diff(track.times)
    noise = track.rotation_noise if track.rotation_noise is not None else rotation_noise(track.times, track.rotation)
    probes = np.linspace(track.times[0] + config.half_width, track.times[-1] - config.half_width,
                         max(1, min(n_probe, n // 10)))
    pos_res: list[float] = []
    dof_p = 0
    # the same local fits as truth_at, at every probe at once; residuals over each probe's window
    coeffs, m_fit, _ = local_polynomials(track.times, track.position, probes, config.half_width, config.degree,
                                         n_coeffs=config.degree + 1)
    lo, hi = symmetric_windows(track.times, probes, config.half_width)
    for j, t in enumerate(probes):
        n_c = int(np.isfinite(coeffs[j, :, 0]).sum())
        if n_c and m_fit[j] > n_c:
            u = (track.times[lo[j]:hi[j]] - t) / config.half_width
            r = track.position[lo[j]:hi[j]] - np.vander(u, n_c, increasing=True) @ coeffs[j, :n_c]
            pos_res.append(float(np.sum(r * r)))
            dof_p += 3 * (int(m_fit[j]) - n_c)
    smoothed = truth if truth is not None and truth.rotation_window is not None and truth.valid.any() else \
        truth_at(track, probes[:: max(1, len(probes) // 50)], config)
    ok = smoothed.valid
    return {
        "samples": n,
        "outliers_dropped": track.outliers,
        "rate_hz": float(1.0 / np.median(dt)),
        "gaps_over_max": int(np.sum(dt > config.max_gap)),
        "longest_gap_ms": float(dt.max() * 1e3),
        "position_noise_mm": float(np.sqrt(sum(pos_res) / dof_p) * 1e3) if dof_p else None,
        "rotation_noise_deg": float(np.degrees(noise)) if noise is not None else None,
        "rotation_window_ms_median": float(np.median(smoothed.rotation_window[ok]) * 2e3) if ok.any() else None,
        "rotation_sigma_deg_median": float(np.degrees(np.median(smoothed.rotation_sigma[ok]))) if ok.any() else None,
    }
