"""Windows from in-memory arrays (pure, no I/O): IMU preintegration + bearings -> CoopWindow / SingleWindow.

``build_windows`` (build.py) reads the tables and calls these; tests and benchmarks call them
directly. Each window costs O(its bearings + a fixed number of diagnostic times), independent of
the IMU rate (every IMU-derived quantity comes from :class:`FlightPreintegration` lookups).

Diagnostics (the facts that say whether a window can be trusted; column names of windows.parquet):

- ``n_bearings_1`` / ``n_bearings_2`` / ``n_sync_pairs``.
- ``accel_1_mean`` / ``accel_1_min`` (and ``_2``): the vehicle's kinematic acceleration magnitude
  ``|a_W|`` over the window (Property 8 of the single-agent paper: at constant velocity the scale is
  not observable). ``a_W`` needs gravity in the integration frame: ``Q f = R_N0_W (a_W - g_W)``, so
  ``R_N0_W (-g_W)`` is the time average of ``Q f`` over a long span (the average of ``a_W`` over
  ``T`` seconds is ``dv / T``, a few cm/s^2 over ``GRAVITY_SPAN_S``) taken from the cumulative ``S1`` in
  O(1), rescaled to ``|g|``. Evaluated at ``DIAG_STEP_S`` steps over the window.
- ``rel_accel_mean_lower`` / ``_upper`` / ``rel_accel_min`` (coop, Property 1 of the cooperative
  paper: without relative acceleration ``a_2 - a_1`` the scale is not observable). From IMU data alone
  each agent's acceleration is known in its own gravity-levelled frame, but the relative heading (yaw
  of ``R_A``) is not: the relative acceleration is ``|(v_2 - v_1) e_z + Rz(psi) h_2 - h_1|`` with
  ``v_i`` vertical and ``h_i`` horizontal parts and one unknown ``psi`` for the whole window. The
  lower / upper values are the min / max over ``psi`` of its window mean (the truth lies between);
  ``rel_accel_min`` is its minimum over the window at the minimizing ``psi``.
- ``bearing_spread_1_deg`` / ``_2_deg`` (Property 2: collinear relative motion leaves the relative
  rotation unobservable): the bearings rotated into the window frame, ``mu_j = C_1(t_j) b_j``, and
  their RMS angle from their principal direction, ``asin(sqrt(1 - lambda_max))`` with ``lambda_max`` the
  largest eigenvalue of ``mean(mu mu^T)``. Single agent: the largest such spread over the features
  (the parallax).
- ``imu_max_gap_s``: the largest IMU sample interval in the window.
- ``measured_gyro_noise_density_1`` / ``measured_accel_noise_density_1`` (and ``_2``): the white-noise level the
  window stage measured in the agent's flight (:mod:`vifuse_cli.window.imu_noise`, the flight median), None when it
  measured none (IMU below 25 Hz, flight shorter than a block); the window's ``noise`` already uses it where it is
  more than ``INFLATE_RATIO`` x the rig's, and the solvers know from these that it was measured.

The acceleration diagnostics are low-passed (a 0.2 s triangle, :func:`kinematic_acceleration_n0`):
propeller vibration of metres per second squared is not excitation. Single agent: the part of the
acceleration a constant accelerometer bias in B explains does not count either
(:func:`bias_robust_excitation`; the single-agent methods estimate that bias); coop: the relative
acceleration bound is also taken on what constant biases of the two agents cannot explain.

Status (first that applies, with the number behind it in ``status_detail`` / ``status_value``):
``no_imu``, ``gap_in_imu``, ``too_few_bearings``, ``no_excitation``, ``collinear`` (coop) or
``no_parallax`` (single), else ``ok``. Thresholds are :class:`Thresholds`.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from vifuse_cli.geometry import quat_to_matrix
from vifuse_cli.imu.preintegration import FlightPreintegration, quat_rotate
from vifuse_cli.solvers.problem import CameraObservations, CoopWindow, ImuNoiseParams, Preintegrated, SingleWindow

Array = NDArray[np.float64]
NS = 1e-9
GRAVITY_SPAN_S = 30.0  # half-span of the average that gives gravity in N0 (diagnostics only)
DIAG_STEP_S = 0.1  # spacing of the diagnostic evaluation times
SMOOTHING_S = 0.2  # half-width of the triangle that low-passes the acceleration diagnostics (vibration)
HEADINGS = 72  # relative-heading grid (5 deg) for the relative-acceleration bounds


@dataclass(frozen=True)
class Thresholds:
    """When a window is marked as failing (module docstring)."""

    min_coop_bearings: int = 8  # cam1 + cam2: 15 unknowns of the linear system (xi, eta, R), 2 equations each
    min_excitation: float = 0.1  # m/s^2, mean (relative) acceleration magnitude
    collinear_sigma: float = 3.0  # spread below this many bearing sigmas (median) is collinear
    min_spread_deg: float = 0.05  # floor of the collinearity threshold
    gap_factor: float = 5.0  # an IMU interval longer than this many nominal intervals is a gap
    min_gap_s: float = 0.02  # ... and at least this long


@dataclass(frozen=True)
class BearingSeries:
    """One camera's bearings of one target over the flight, sorted by time (common clock).

    ``tag_bearings`` (n, K, 3) per-tag rays, NaN-padded, or None; ``feature_ids`` (n,) landmark ids
    (single agent) or None.
    """

    t_ns: NDArray[np.int64]
    bearings: Array
    sigma_rad: Array
    tag_bearings: Array | None = None
    feature_ids: NDArray[np.str_] | None = None

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    def between(self, t0_ns: int, t1_ns: int) -> BearingSeries:
        """The bearings with ``t0 <= t <= t1`` (binary search: O(log n + result))."""
        i0 = int(np.searchsorted(self.t_ns, t0_ns, side="left"))
        i1 = int(np.searchsorted(self.t_ns, t1_ns, side="right"))
        s = slice(i0, i1)
        return BearingSeries(self.t_ns[s], self.bearings[s], self.sigma_rad[s],
                             None if self.tag_bearings is None else self.tag_bearings[s],
                             None if self.feature_ids is None else self.feature_ids[s])

    @staticmethod
    def empty() -> BearingSeries:
        return BearingSeries(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0))


@dataclass(frozen=True)
class AgentImu:
    """One agent's preintegrated flight and what the windows need from the rig."""

    name: str
    flight: FlightPreintegration
    noise: ImuNoiseParams = field(default_factory=ImuNoiseParams)
    camera_centre: Array = field(default_factory=lambda: np.zeros(3))
    tags_b: Array = field(default_factory=lambda: np.zeros((0, 3)))
    gravity_span_s: float = GRAVITY_SPAN_S
    #: (gyro, accel) white-noise densities measured in the flight (imu_noise.MeasuredNoise.level), None: not measured
    measured_noise: tuple[float, float] | None = None

    def measured_noise_diagnostics(self, i: str) -> dict[str, float | None]:
        """The ``measured_*_noise_density_<i>`` diagnostics of this agent's windows (module docstring)."""
        gyro, accel = self.measured_noise if self.measured_noise is not None else (None, None)
        return {f"measured_gyro_noise_density_{i}": None if gyro is None else float(gyro),
                f"measured_accel_noise_density_{i}": None if accel is None else float(accel)}

    @property
    def nominal_dt_s(self) -> float:
        return float(np.median(np.diff(self.flight.t_ns[: min(len(self.flight), 10001)]))) * NS

    def gaps(self, thresholds: Thresholds) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Start and end times of the IMU intervals longer than the gap threshold."""
        limit = max(thresholds.gap_factor * self.nominal_dt_s, thresholds.min_gap_s) / NS
        dt = np.diff(self.flight.t_ns)
        k = np.nonzero(dt > limit)[0]
        return self.flight.t_ns[k], self.flight.t_ns[k + 1]


@dataclass
class _AgentContext:
    """Per-agent lookups prepared once per flight (gap list, nominal interval)."""

    agent: AgentImu
    gap_start: NDArray[np.int64]
    gap_end: NDArray[np.int64]
    nominal_dt_s: float

    @classmethod
    def make(cls, agent: AgentImu, thresholds: Thresholds) -> _AgentContext:
        gs, ge = agent.gaps(thresholds)
        return cls(agent, gs, ge, agent.nominal_dt_s)

    def coverage(self, t0: int, t1: int) -> float:
        f = self.agent.flight
        return max(0.0, (min(t1, f.t_end_ns) - max(t0, f.t0_ns)) * NS)

    def max_gap(self, t0: int, t1: int) -> float:
        """Largest IMU interval overlapping [t0, t1] (the nominal one if no gap)."""
        i0 = int(np.searchsorted(self.gap_end, t0, side="right"))
        i1 = int(np.searchsorted(self.gap_start, t1, side="left"))
        if i1 > i0:
            return float(((self.gap_end[i0:i1] - self.gap_start[i0:i1]) * NS).max())
        return self.nominal_dt_s


# ----------------------------------------------------------------------------- preintegrated lookups
def _preint(flight: FlightPreintegration, t_start_ns: int, t_ns: NDArray[np.int64]) -> tuple[Array, Array, Array]:
    if t_ns.size == 0:
        return np.zeros((0, 4)), np.zeros((0, 3)), np.zeros((0, 3))
    return flight.window(t_start_ns, t_ns)


def preintegrated_many(agent1: AgentImu, agent2: AgentImu | None, t_start_ns: int,
                       time_sets: list[NDArray[np.int64]]) -> list[tuple[Preintegrated, dict[str, Array]]]:
    """:class:`Preintegrated` at each set of times (one lookup per agent for all sets) and the
    quaternions the rotations were converted from (what windows.parquet stores)."""
    sizes = [len(t) for t in time_sets]
    all_t = np.concatenate([np.asarray(t, dtype=np.int64) for t in time_sets]) if time_sets else np.zeros(0, np.int64)
    per_agent = [_preint(a.flight, t_start_ns, all_t) for a in (agent1, agent2) if a is not None]
    jac = None
    if agent2 is None and agent1.flight.iq is not None and all_t.size:
        jac = agent1.flight.bias_jacobians(t_start_ns, all_t)  # H, G (single agent)
    out = []
    lo = 0
    for n, t_ns in zip(sizes, time_sets, strict=True):
        hi = lo + n
        times = (np.asarray(t_ns, dtype=np.int64) - np.int64(t_start_ns)) * NS
        stored: dict[str, Array] = {}
        fields: list[Array] = []
        for i, (q, v, b) in enumerate(per_agent, start=1):
            stored.update({f"rot_{i}": q[lo:hi], f"vel_{i}": v[lo:hi], f"beta_{i}": b[lo:hi]})
            fields += [quat_to_matrix(q[lo:hi]).reshape(-1, 3, 3), v[lo:hi], b[lo:hi]]
        if jac is not None:
            stored.update(rot_int_1=jac[0][lo:hi], rot_dint_1=jac[1][lo:hi])
            fields += [None, None, None, jac[0][lo:hi], jac[1][lo:hi]]
        out.append((Preintegrated(times, *fields), stored))
        lo = hi
    return out


def preintegrated_at(agent1: AgentImu, agent2: AgentImu | None, t_start_ns: int,
                     t_ns: NDArray[np.int64]) -> tuple[Preintegrated, dict[str, Array]]:
    """:class:`Preintegrated` at ``t_ns`` (rotations from xyzw quaternions) and the quaternions used."""
    return preintegrated_many(agent1, agent2, t_start_ns, [t_ns])[0]


# ----------------------------------------------------------------------------- diagnostics
def kinematic_acceleration_n0(agent: AgentImu, t_start_ns: int, t_end_ns: int, t_ns: NDArray[np.int64],
                              gravity: float, smoothing_s: float = SMOOTHING_S) -> tuple[Array, Array]:
    """Kinematic acceleration ``R_N0_W a_W`` at ``t_ns`` (n, 3), low-passed, and the unit up vector in N0 (3,).

    The IMU acceleration is averaged with a triangle of half-width ``smoothing_s`` (the second difference
    of the cumulative double integral ``S2``, exact for the piecewise-linear interpolant): propeller
    vibration (80-200 Hz or its aliases) is zero-mean and drops out (``sinc^2``: 3 m/s^2 at 55 Hz leaves
    2.5e-3 m/s^2), the flight's own accelerations (below ~2 Hz) pass unchanged. ``t_ns`` must lie at
    least ``smoothing_s`` inside the IMU span (:func:`_diag_times` keeps them inside the window).
    """
    f = agent.flight
    mid = (t_start_ns + t_end_ns) // 2
    span = round(agent.gravity_span_s / NS)
    lo, hi = max(f.t0_ns, mid - span), min(f.t_end_ns, mid + span)
    up = f.mean_specific_force_n0(lo, hi)
    up = up / np.linalg.norm(up)
    t_ns = np.asarray(t_ns, dtype=np.int64)
    if smoothing_s > 0:
        d = np.int64(round(smoothing_s / NS))
        _, _, s2, _ = f.evaluate(np.concatenate([t_ns - d, t_ns, t_ns + d]))
        n = t_ns.shape[0]
        a = (s2[:n] - 2.0 * s2[n:2 * n] + s2[2 * n:]) / (d * NS) ** 2
    else:
        _, _, _, a = f.evaluate(t_ns)
    return a + f.offset - gravity * up, up


def bias_free_acceleration(agent: AgentImu, t_ns: NDArray[np.int64], acc_n0: Array) -> Array:
    """``acc_n0`` minus ``Q(t) b`` with the least-squares constant ``b`` (what no accelerometer bias in B explains)."""
    q, _, _, _ = agent.flight.evaluate(np.asarray(t_ns, dtype=np.int64))
    rot = quat_to_matrix(q).reshape(-1, 3, 3)
    b, *_ = np.linalg.lstsq(rot.reshape(-1, 3), acc_n0.reshape(-1), rcond=None)
    return acc_n0 - np.einsum("nij,j->ni", rot, b)


def bias_robust_excitation(agent: AgentImu, t_ns: NDArray[np.int64], acc_n0: Array) -> float:
    """Mean |acceleration| (m/s^2) that a constant accelerometer bias in B cannot explain.

    A bias error ``b`` shows up in the N0 frame as ``Q(t) b``; the least-squares ``b`` over the window
    is taken out and the mean norm of what is left returned. Single-agent windows estimate the bias
    with the scale (the ``bias`` and ``ml`` methods), so only this part makes the scale observable:
    a hovering drone whose uncorrected 0.2 m/s^2 horizontal bias looks like acceleration is still
    degenerate (Property 8 with an unknown bias).
    """
    return float(np.linalg.norm(bias_free_acceleration(agent, t_ns, acc_n0), axis=1).mean())


def _level_components(acc: Array, up: Array) -> tuple[Array, Array]:
    """Vertical part (n,) and horizontal part as complex numbers (n,) in a basis orthogonal to ``up``."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(up, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    return acc @ up, acc @ e1 + 1j * (acc @ e2)


def relative_acceleration_bounds(acc1: Array, up1: Array, acc2: Array, up2: Array,
                                 headings: int = HEADINGS) -> tuple[float, float, float]:
    """(min over heading of mean |a_rel|, max over heading of mean |a_rel|, min over time at the
    minimizing heading) for two agents' kinematic accelerations in their own frames (module docstring)."""
    v1, h1 = _level_components(acc1, up1)
    v2, h2 = _level_components(acc2, up2)
    psi = np.linspace(0.0, 2 * np.pi, headings, endpoint=False)
    rel = np.sqrt((v2 - v1)[None, :] ** 2 + np.abs(np.exp(1j * psi)[:, None] * h2[None, :] - h1[None, :]) ** 2)
    means = rel.mean(axis=1)
    k = int(np.argmin(means))
    return float(means[k]), float(means.max()), float(rel[k].min())


def bearing_spread_deg(directions: Array) -> float:
    """RMS angle (deg) of unit vectors from their principal direction: ``asin(sqrt(1 - lambda_max))``."""
    if directions.shape[0] < 2:
        return 0.0
    scatter = directions.T @ directions / directions.shape[0]
    lam = float(np.linalg.eigvalsh(scatter)[-1])
    return float(np.degrees(np.arcsin(np.sqrt(np.clip(1.0 - lam, 0.0, 1.0)))))


def sync_pairs(t1_ns: NDArray[np.int64], t2_ns: NDArray[np.int64], tolerance_ns: int) -> NDArray[np.int64]:
    """Index pairs (i, j), mutual nearest neighbours in time within ``tolerance_ns``; (m, 2)."""
    if t1_ns.size == 0 or t2_ns.size == 0:
        return np.zeros((0, 2), dtype=np.int64)

    def nearest(a: NDArray[np.int64], b: NDArray[np.int64]) -> NDArray[np.int64]:
        j = np.clip(np.searchsorted(b, a), 1, len(b) - 1) if len(b) > 1 else np.zeros(len(a), np.int64)
        if len(b) == 1:
            return j
        left_closer = np.abs(a - b[j - 1]) <= np.abs(b[j] - a)
        return np.where(left_closer, j - 1, j)

    j = nearest(t1_ns, t2_ns)
    i_back = nearest(t2_ns, t1_ns)
    i = np.arange(len(t1_ns))
    ok = (np.abs(t1_ns - t2_ns[j]) <= tolerance_ns) & (i_back[j] == i)
    return np.stack([i[ok], j[ok]], axis=1).astype(np.int64)


def _diag_times(t_start_ns: int, t_end_ns: int, margin_s: float = SMOOTHING_S) -> NDArray[np.int64]:
    """Evenly spaced times in integer arithmetic (float64 cannot hold epoch nanoseconds exactly), ``margin_s``
    inside the window ends (the smoothing of :func:`kinematic_acceleration_n0` stays inside the window)."""
    margin = min(round(margin_s / NS), (t_end_ns - t_start_ns) // 4)
    t0, t1 = t_start_ns + margin, t_end_ns - margin
    n = max(11, int(np.ceil((t1 - t0) * NS / DIAG_STEP_S)) + 1)
    return np.int64(t0) + (np.arange(n, dtype=np.int64) * np.int64(t1 - t0)) // np.int64(n - 1)


def _accel_stats(acc: Array) -> tuple[float, float]:
    mag = np.linalg.norm(acc, axis=1)
    return float(mag.mean()), float(mag.min())


def _rotated(rot_quat: Array, bearings: Array) -> Array:
    return quat_rotate(rot_quat, bearings) if len(bearings) else np.zeros((0, 3))


def _collinear_limit(sigmas: Array, thresholds: Thresholds) -> float:
    med = float(np.median(sigmas)) if len(sigmas) else 0.0
    return max(thresholds.collinear_sigma * np.degrees(med), thresholds.min_spread_deg)


def _imu_status(contexts: list[_AgentContext], t0: int, t1: int, diag: dict, th: Thresholds) -> bool:
    length = (t1 - t0) * NS
    worst_gap = 0.0
    for ctx in contexts:
        cov = ctx.coverage(t0, t1)
        if cov < length - 1e-9 or ctx.agent.flight.t0_ns > t0 or ctx.agent.flight.t_end_ns < t1:
            diag.update(status="no_imu", status_value=cov,
                        status_detail=f"IMU of {ctx.agent.name} covers {cov:.4f} of {length:.4f} s "
                                      f"({length - cov:.4f} s missing)")
            return False
        worst_gap = max(worst_gap, ctx.max_gap(t0, t1))
    diag["imu_max_gap_s"] = worst_gap
    for ctx in contexts:
        gap = ctx.max_gap(t0, t1)
        limit = max(th.gap_factor * ctx.nominal_dt_s, th.min_gap_s)
        if gap > limit:
            diag.update(status="gap_in_imu", status_value=gap,
                        status_detail=f"IMU gap of {gap:.3f} s in {ctx.agent.name} (> {limit:.3f} s)")
            return False
    return True


def _tags_padded(series: BearingSeries, slots: int) -> Array | None:
    if series.tag_bearings is None:
        return None
    tb = series.tag_bearings
    if tb.shape[1] == slots:
        return tb
    out = np.full((tb.shape[0], slots, 3), np.nan)
    k = min(slots, tb.shape[1])
    out[:, :k] = tb[:, :k]
    return out


# ----------------------------------------------------------------------------- one window
@dataclass
class AssembledWindow:
    """A window object, the quaternions it was built from (stored as such) and its diagnostics."""

    window: CoopWindow | SingleWindow
    quats: dict[str, dict[str, Array]]  # "cam1"/"cam2"/"ref" -> rot_1 / rot_2 xyzw quaternions
    diagnostics: dict


def coop_window(window_id: int, t_start_ns: int, t_end_ns: int, t_ref_ns: int, agent1: AgentImu, agent2: AgentImu,
                cam1: BearingSeries, cam2: BearingSeries | None, gravity: float, sync_tolerance_ns: int,
                thresholds: Thresholds | None = None, contexts: tuple[_AgentContext, _AgentContext] | None = None
                ) -> AssembledWindow:
    """One cooperative window: B1 = ``agent1`` observes B2 = ``agent2`` (``cam1``), ``cam2`` = B2's
    bearings of B1; bearings already restricted to ``[t_start, t_end]``."""
    th = thresholds or Thresholds()
    ctx = contexts or (_AgentContext.make(agent1, th), _AgentContext.make(agent2, th))
    diag: dict = {"status": "ok", "status_detail": "", "status_value": None,
                  "n_bearings_1": len(cam1), "n_bearings_2": 0 if cam2 is None else len(cam2), "n_sync_pairs": 0,
                  **agent1.measured_noise_diagnostics("1"), **agent2.measured_noise_diagnostics("2")}
    imu_ok = _imu_status(list(ctx), t_start_ns, t_end_ns, diag, th)
    if not imu_ok:  # no preintegration possible: keep the bearings, no IMU quantities
        cam_obs1 = CameraObservations(Preintegrated((cam1.t_ns - t_start_ns) * NS, np.zeros((0, 3, 3)),
                                                    np.zeros((0, 3)), np.zeros((0, 3))),
                                      cam1.bearings, cam1.sigma_rad, None, agent1.camera_centre, agent2.tags_b)
        empty_ref = Preintegrated(np.zeros(1), np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros((0, 3)))
        win = CoopWindow(window_id, agent1.name, agent2.name, t_start_ns, t_ref_ns, gravity, cam_obs1, None,
                         np.zeros((0, 2), np.int64), empty_ref, agent1.noise, agent2.noise)
        return AssembledWindow(with_status(win, diag), {}, diag)
    quats: dict[str, dict[str, Array]] = {}
    have2 = cam2 is not None and len(cam2) > 0
    t_ref = np.array([t_ref_ns], dtype=np.int64)
    sets = [cam1.t_ns, cam2.t_ns if have2 else np.zeros(0, np.int64), t_ref]
    (pre1, q1), (pre2, q2), (ref, qr) = preintegrated_many(agent1, agent2, t_start_ns, sets)
    quats["cam1"] = q1
    slots2 = max(len(agent2.tags_b), 0 if cam1.tag_bearings is None else cam1.tag_bearings.shape[1])
    obs1 = CameraObservations(pre1, cam1.bearings, cam1.sigma_rad, _tags_padded(cam1, slots2),
                              np.asarray(agent1.camera_centre, float), np.asarray(agent2.tags_b, float).reshape(-1, 3))
    obs2 = None
    pairs = np.zeros((0, 2), dtype=np.int64)
    if have2:
        assert cam2 is not None
        quats["cam2"] = q2
        slots1 = max(len(agent1.tags_b), 0 if cam2.tag_bearings is None else cam2.tag_bearings.shape[1])
        obs2 = CameraObservations(pre2, cam2.bearings, cam2.sigma_rad, _tags_padded(cam2, slots1),
                                  np.asarray(agent2.camera_centre, float),
                                  np.asarray(agent1.tags_b, float).reshape(-1, 3))
        pairs = sync_pairs(cam1.t_ns, cam2.t_ns, sync_tolerance_ns)
    quats["ref"] = qr
    win = CoopWindow(window_id, agent1.name, agent2.name, t_start_ns, t_ref_ns, gravity, obs1, obs2, pairs, ref,
                     agent1.noise, agent2.noise)
    diag["n_sync_pairs"] = int(len(pairs))
    # excitation (Properties 1 and 8)
    td = _diag_times(t_start_ns, t_end_ns)
    acc1, up1 = kinematic_acceleration_n0(agent1, t_start_ns, t_end_ns, td, gravity)
    acc2, up2 = kinematic_acceleration_n0(agent2, t_start_ns, t_end_ns, td, gravity)
    diag["accel_1_mean"], diag["accel_1_min"] = _accel_stats(acc1)
    diag["accel_2_mean"], diag["accel_2_min"] = _accel_stats(acc2)
    lower, upper, rmin = relative_acceleration_bounds(acc1, up1, acc2, up2)
    diag.update(rel_accel_mean_lower=lower, rel_accel_mean_upper=upper, rel_accel_min=rmin)
    # the same bound on what constant accelerometer bias errors cannot explain (real IMUs: residual biases
    # of a few 0.01 m/s^2 after the static or single-agent estimate make 0.1 m/s^2 of "excitation" doubtful)
    _, upper_free, _ = relative_acceleration_bounds(bias_free_acceleration(agent1, td, acc1), up1,
                                                    bias_free_acceleration(agent2, td, acc2), up2)
    # bearing spread in the window frames (Property 2)
    spread1 = bearing_spread_deg(_rotated(q1["rot_1"], cam1.bearings))
    spread2 = bearing_spread_deg(_rotated(quats["cam2"]["rot_2"], cam2.bearings)) if obs2 is not None else None
    diag["bearing_spread_1_deg"], diag["bearing_spread_2_deg"] = spread1, spread2
    n_total = diag["n_bearings_1"] + diag["n_bearings_2"]
    sig = np.concatenate([cam1.sigma_rad, cam2.sigma_rad if obs2 is not None else np.zeros(0)])
    limit = _collinear_limit(sig, th)
    best_spread = max(spread1, spread2 or 0.0)
    if n_total < th.min_coop_bearings:
        diag.update(status="too_few_bearings", status_value=float(n_total),
                    status_detail=f"{n_total} bearings (cam1 {diag['n_bearings_1']} + cam2 {diag['n_bearings_2']}) "
                                  f"< {th.min_coop_bearings}")
    elif upper < th.min_excitation:
        diag.update(status="no_excitation", status_value=upper,
                    status_detail=f"mean relative acceleration <= {upper:.3f} m/s^2 < {th.min_excitation} "
                                  "(scale not observable, Property 1)")
    elif upper_free < th.min_excitation:
        diag.update(status="no_excitation", status_value=upper_free,
                    status_detail=f"mean relative acceleration <= {upper:.3f} m/s^2, but <= {upper_free:.3f} < "
                                  f"{th.min_excitation} m/s^2 of it is not explainable by constant accelerometer "
                                  "biases (scale not observable, Property 1)")
    elif best_spread < limit:
        diag.update(status="collinear", status_value=best_spread,
                    status_detail=f"bearing spread {best_spread:.3f} deg < {limit:.3f} deg "
                                  "(relative rotation not observable, Property 2)")
    return AssembledWindow(with_status(win, diag), quats, diag)


def single_window(window_id: int, t_start_ns: int, t_end_ns: int, t_ref_ns: int, agent: AgentImu,
                  cam: BearingSeries, gravity: float, thresholds: Thresholds | None = None,
                  context: _AgentContext | None = None) -> AssembledWindow:
    """One single-agent window: ``cam`` holds the agent's landmark bearings in ``[t_start, t_end]``
    with ``feature_ids`` set."""
    th = thresholds or Thresholds()
    ctx = context or _AgentContext.make(agent, th)
    ids_all = cam.feature_ids if cam.feature_ids is not None else np.array(["0"] * len(cam))
    feature_ids, feature_index = np.unique(ids_all, return_inverse=True) if len(cam) else (np.zeros(0, str), np.zeros(0))
    feature_index = np.asarray(feature_index, dtype=np.int64).reshape(-1)
    diag: dict = {"status": "ok", "status_detail": "", "status_value": None, "n_bearings_1": len(cam),
                  "n_bearings_2": None, "n_sync_pairs": None, **agent.measured_noise_diagnostics("1")}
    ok = _imu_status([ctx], t_start_ns, t_end_ns, diag, th)
    times = (cam.t_ns - np.int64(t_start_ns)) * NS
    if not ok:
        empty = Preintegrated(times, np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros((0, 3)))
        win = SingleWindow(window_id, agent.name, t_start_ns, t_ref_ns, gravity, tuple(map(str, feature_ids)),
                           feature_index, cam.bearings, cam.sigma_rad, empty,
                           Preintegrated(np.zeros(1), np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros((0, 3))),
                           np.asarray(agent.camera_centre, float), agent.noise)
        return AssembledWindow(with_status(win, diag), {}, diag)
    (pre, q), (ref, qr) = preintegrated_many(agent, None, t_start_ns,
                                             [cam.t_ns, np.array([t_ref_ns], dtype=np.int64)])
    win = SingleWindow(window_id, agent.name, t_start_ns, t_ref_ns, gravity, tuple(map(str, feature_ids)),
                       feature_index, cam.bearings, cam.sigma_rad, pre, ref, np.asarray(agent.camera_centre, float),
                       agent.noise)
    td = _diag_times(t_start_ns, t_end_ns)
    acc, _ = kinematic_acceleration_n0(agent, t_start_ns, t_end_ns, td, gravity)
    diag["accel_1_mean"], diag["accel_1_min"] = _accel_stats(acc)
    unexplained = bias_robust_excitation(agent, td, acc)
    mu = _rotated(q["rot_1"], cam.bearings)
    spreads = [bearing_spread_deg(mu[feature_index == k]) for k in range(len(feature_ids))]
    spread = max(spreads) if spreads else 0.0
    diag["bearing_spread_1_deg"] = spread
    n_feat = len(feature_ids)
    needed = (6 + 3 * n_feat - 1 + 1) // 2  # 2 equations per bearing, V + chi + features, |g| known
    limit = _collinear_limit(cam.sigma_rad, th)
    if len(cam) < max(needed, 3):
        diag.update(status="too_few_bearings", status_value=float(len(cam)),
                    status_detail=f"{len(cam)} bearings of {n_feat} features < {max(needed, 3)}")
    elif diag["accel_1_mean"] < th.min_excitation:
        diag.update(status="no_excitation", status_value=diag["accel_1_mean"],
                    status_detail=f"mean acceleration {diag['accel_1_mean']:.3f} m/s^2 < {th.min_excitation} "
                                  "(constant velocity: scale not observable, Property 8)")
    elif unexplained < th.min_excitation:
        diag.update(status="no_excitation", status_value=unexplained,
                    status_detail=f"mean acceleration {diag['accel_1_mean']:.3f} m/s^2, but only {unexplained:.3f} "
                                  f"< {th.min_excitation} m/s^2 of it is not explainable by a constant accelerometer "
                                  "bias (scale not observable with the bias unknown, Property 8)")
    elif spread < limit:
        diag.update(status="no_parallax", status_value=spread,
                    status_detail=f"largest feature parallax {spread:.3f} deg < {limit:.3f} deg")
    return AssembledWindow(with_status(win, diag), {"cam1": q, "ref": qr}, diag)


# ----------------------------------------------------------------------------- whole flights
def window_starts(t_first_ns: int, t_last_ns: int, length_ns: int, stride_ns: int) -> NDArray[np.int64]:
    """Start times ``t_first + k stride`` of every window ending by ``t_last``."""
    if t_last_ns - t_first_ns < length_ns:
        return np.zeros(0, dtype=np.int64)
    count = (t_last_ns - t_first_ns - length_ns) // stride_ns + 1
    return t_first_ns + np.arange(count, dtype=np.int64) * stride_ns


def reference_time(t_start_ns: int, length_ns: int, at: str) -> int:
    return t_start_ns + length_ns if at == "end" else t_start_ns


def iter_coop_windows(agent1: AgentImu, agent2: AgentImu, cam1: BearingSeries, cam2: BearingSeries | None,
                      starts: NDArray[np.int64], length_ns: int, at: str, gravity: float, sync_tolerance_ns: int,
                      thresholds: Thresholds | None = None, first_id: int = 0) -> Iterator[AssembledWindow]:
    """Every cooperative window of one ordered pair over a flight (ids ``first_id + k``)."""
    th = thresholds or Thresholds()
    ctx = (_AgentContext.make(agent1, th), _AgentContext.make(agent2, th))
    for k, t0 in enumerate(starts.tolist()):
        t1 = t0 + length_ns
        c2 = cam2.between(t0, t1) if cam2 is not None else None
        yield coop_window(first_id + k, t0, t1, reference_time(t0, length_ns, at), agent1, agent2,
                          cam1.between(t0, t1), c2, gravity, sync_tolerance_ns, th, ctx)


def iter_single_windows(agent: AgentImu, cam: BearingSeries, starts: NDArray[np.int64], length_ns: int, at: str,
                        gravity: float, thresholds: Thresholds | None = None,
                        first_id: int = 0) -> Iterator[AssembledWindow]:
    """Every single-agent window of one agent over a flight."""
    th = thresholds or Thresholds()
    ctx = _AgentContext.make(agent, th)
    for k, t0 in enumerate(starts.tolist()):
        t1 = t0 + length_ns
        yield single_window(first_id + k, t0, t1, reference_time(t0, length_ns, at), agent, cam.between(t0, t1),
                            gravity, th, ctx)


def with_status(win: CoopWindow | SingleWindow, diagnostics: dict) -> CoopWindow | SingleWindow:
    """The window object with its status fields set (see solvers/problem.py)."""
    return replace(win, status=diagnostics["status"], diagnostics=diagnostics)


__all__ = [
    "AgentImu", "AssembledWindow", "BearingSeries", "Thresholds", "bearing_spread_deg", "coop_window",
    "bias_free_acceleration", "bias_robust_excitation", "iter_coop_windows", "iter_single_windows",
    "kinematic_acceleration_n0", "preintegrated_at",
    "preintegrated_many", "relative_acceleration_bounds", "single_window", "sync_pairs", "window_starts",
]
