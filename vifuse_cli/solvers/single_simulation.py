"""Single-agent simulation for tests and benchmarks (no I/O): exact bias Jacobians from the truth,
an IMU-sample preintegrator that also returns them, the paper's section VIII-A protocol, and the
single-room protocol with EuRoC-like IMU noise and unknown biases.

Until the IMU model (simulate/imu_model.py) and preintegration (imu/) land on main, the noisy windows
here are built by sampling the truth's gyro and specific force, adding white noise and biases
(IMU-consistent noise) and preintegrating the samples with :func:`preintegrate_samples`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from vifuse_cli.geometry import hat, so3_exp
from vifuse_cli.simulate.trajectory import Flight
from vifuse_cli.solvers.problem import ImuNoiseParams, Preintegrated, SingleWindow

Array = NDArray[np.float64]

_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)


def exact_rotation_integrals(flight: Flight, agent: str, t_start: float, times: Array) -> tuple[Array, Array]:
    """``H(t) = int_tA^t C`` and ``G(t) = int_tA^t H`` at absolute ``times`` from the analytic attitude
    (8-point Gauss-Legendre on every interval between sorted times: error ~1e-13)."""
    t = np.asarray(times, float)
    order = np.argsort(t)
    grid = np.concatenate([[t_start], t[order]])
    r_a = flight.state(np.array([t_start]))[agent].rotation[0]
    a, b = grid[:-1], grid[1:]
    half = 0.5 * (b - a)
    nodes = (a + half)[:, None] + half[:, None] * _GL_X[None, :]
    rots = flight.state(nodes.ravel())[agent].rotation.reshape(len(a), len(_GL_X), 3, 3)
    c = np.einsum("ji,nqjk->nqik", r_a, rots)
    wts = half[:, None] * _GL_W[None, :]
    int_c = np.einsum("nq,nqij->nij", wts, c)
    int_tc = np.einsum("nq,nqij->nij", wts * (b[:, None] - nodes), c)  # int (b - s) C(s) ds
    h = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(int_c, axis=0)])
    g = np.zeros_like(h)
    for i in range(len(a)):
        g[i + 1] = g[i] + (b[i] - a[i]) * h[i] + int_tc[i]
    out_h, out_g = np.empty((len(t), 3, 3)), np.empty((len(t), 3, 3))
    out_h[order], out_g[order] = h[1:], g[1:]
    return out_h, out_g


def with_exact_integrals(window: SingleWindow, flight: Flight, t_start: float) -> SingleWindow:
    """The same window with the exact ``rot_int_1`` / ``rot_dint_1`` from the truth."""
    h, g = exact_rotation_integrals(flight, window.agent, t_start, window.imu.times + t_start)
    hr, gr = exact_rotation_integrals(flight, window.agent, t_start, window.reference.times + t_start)
    return replace(window, imu=replace(window.imu, rot_int_1=h, rot_dint_1=g),
                   reference=replace(window.reference, rot_int_1=hr, rot_dint_1=gr))


def add_accel_bias(window: SingleWindow, bias: Array) -> SingleWindow:
    """What a biased accelerometer measures: ``vel + H b_a``, ``beta + G b_a`` (needs the H, G fields)."""
    b = np.asarray(bias, float)
    out = []
    for pre in (window.imu, window.reference):
        assert pre.rot_int_1 is not None and pre.rot_dint_1 is not None
        out.append(replace(pre, vel_1=pre.vel_1 + pre.rot_int_1 @ b, beta_1=pre.beta_1 + pre.rot_dint_1 @ b))
    return replace(window, imu=out[0], reference=out[1])


# --------------------------------------------------------------------------- sample preintegration


def _gamma(theta: Array) -> tuple[Array, Array, Array]:
    """Exp(theta), int_0^1 Exp(theta u) du, int_0^1 (1-u) Exp(theta u) du for (n, 3) rotation vectors."""
    n = theta.shape[0]
    ang = np.linalg.norm(theta, axis=1)
    k = hat(theta)
    k2 = k @ k
    small = ang < 1e-4
    a = np.where(small, 1.0, ang)
    s, c = np.sin(a), np.cos(a)
    f0 = np.where(small, 1 - ang**2 / 6, s / a)
    f1 = np.where(small, 0.5 - ang**2 / 24, (1 - c) / a**2)
    f2 = np.where(small, 1 / 6 - ang**2 / 120, (a - s) / a**3)
    f3 = np.where(small, 1 / 24 - ang**2 / 720, (a**2 / 2 + c - 1) / a**4)
    eye = np.broadcast_to(np.eye(3), (n, 3, 3))
    exp = eye + f0[:, None, None] * k + f1[:, None, None] * k2
    g1 = eye + f1[:, None, None] * k + f2[:, None, None] * k2
    g2 = 0.5 * eye + f2[:, None, None] * k + f3[:, None, None] * k2
    return exp, g1, g2


@dataclass
class SamplePreintegration:
    """Cumulative preintegration at every sample time (relative to the first), incl. bias Jacobians."""

    times: Array
    rot: Array
    vel: Array
    beta: Array
    rot_int: Array  # H
    rot_dint: Array  # G
    vel_gyro: Array  # d vel / d b_g (first order)
    beta_gyro: Array  # d beta / d b_g (first order)

    def at(self, query: Array) -> Preintegrated:
        """Values at sample times nearest to ``query`` (relative seconds; query times are sample times)."""
        idx = np.clip(np.searchsorted(self.times, np.asarray(query) - 1e-9), 0, len(self.times) - 1)
        return Preintegrated(np.asarray(query, float), self.rot[idx], self.vel[idx], self.beta[idx],
                             rot_int_1=self.rot_int[idx], rot_dint_1=self.rot_dint[idx])


def preintegrate_samples(dt: float, gyro: Array, accel: Array, midpoint: bool = True) -> SamplePreintegration:
    """Integrate gyro (rad/s) and specific force (m/s^2) samples from the first one.

    ``midpoint=False``: zero-order hold (sample k held on [t_k, t_k+1)), integrated exactly with the
    rotation inside each step (``Gamma_1``, ``Gamma_2``). ``midpoint=True``: the average of samples k and
    k+1 held, second order for smooth signals. Also returns ``H = int C``, ``G = int H`` (accelerometer bias
    Jacobians) and the first-order gyro-bias Jacobians ``d vel/d b_g = int [a]x H``, ``d beta/d b_g``
    (with ``C_true = (I - [H b_g]x) C`` to first order).
    """
    w = np.asarray(gyro, float)
    f = np.asarray(accel, float)
    if midpoint:
        w = 0.5 * (w[1:] + w[:-1])
        f = 0.5 * (f[1:] + f[:-1])
    else:
        w, f = w[:-1], f[:-1]
    n = len(w) + 1
    exp, g1, g2 = _gamma(w * dt)
    rot = np.empty((n, 3, 3))
    rot[0] = np.eye(3)
    for k in range(n - 1):
        rot[k + 1] = rot[k] @ exp[k]
    c_g1 = rot[:-1] @ g1  # C_k Gamma_1
    c_g2 = rot[:-1] @ g2
    dv = dt * np.einsum("nij,nj->ni", c_g1, f)
    vel = np.concatenate([np.zeros((1, 3)), np.cumsum(dv, axis=0)])
    db = dt * vel[:-1] + dt * dt * np.einsum("nij,nj->ni", c_g2, f)
    beta = np.concatenate([np.zeros((1, 3)), np.cumsum(db, axis=0)])
    dh = dt * c_g1
    h = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(dh, axis=0)])
    dg = dt * h[:-1] + dt * dt * c_g2
    g = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(dg, axis=0)])
    a_n = np.einsum("nij,nj->ni", rot[:-1], f)
    djv = dt * hat(a_n) @ (h[:-1] + 0.5 * dh)
    jv = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(djv, axis=0)])
    jb = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(dt * jv[:-1] + 0.5 * dt * djv, axis=0)])
    return SamplePreintegration(np.arange(n) * dt, rot, vel, beta, h, g, jv, jb)


# --------------------------------------------------------------------------- paper protocol (VIII-A)


@dataclass
class PaperTrial:
    window: SingleWindow
    features_b: Array  # truth at t_ref (window start), in B
    velocity_b: Array
    gravity_b: Array
    accel_bias: Array


def paper_trial(rng: np.random.Generator, n_features: int, n_obs: int, mu_a: float, sigma_gyro_deg: float,
                sigma_acc: float, sigma_bearing_deg: float = 1.0, accel_bias: Array | None = None,
                dt: float = 0.01, camera_period: float = 0.3, gravity: float = 9.81, rate_walk: bool = False,
                mean_rate_deg: float = 0.0) -> PaperTrial:
    """One trial of Martinelli 2012 section VIII-A (BENCHMARKS.md single-paper).

    100 Hz IMU; each step the world acceleration is N(mu_a, 1) per axis and the body rate N(0, (1 deg/s)^2)
    per axis (zero-order hold); start at the origin with velocity [0.3, 0.3, 0.3] m/s and a random attitude;
    a camera image every 0.3 s (n_obs images, the first at the window start) with 1 deg bearing noise;
    features uniform in a 5 m box around the origin. The IMU noise (per sample) is added to the samples and the
    noisy samples are preintegrated exactly (ZOH), so with zero noise the window is exact. The state is
    reported at the window start (t_ref = tA), as in the paper.

    ``rate_walk=True`` reads the protocol's angular speed as a random walk (N(0, 1 deg/s) increments per
    step), which rotates the body by degrees instead of ~0.2 deg in 3 s; ``mean_rate_deg`` adds a constant
    rate about a random axis (tests of the bias, which is not separable from gravity without rotation).
    """
    n_steps = int(round((n_obs - 1) * camera_period / dt)) + 1
    g_w = np.array([0.0, 0.0, -gravity])
    r0 = so3_exp(rng.normal(size=3) * 0.5)
    omega = rng.normal(0.0, np.radians(1.0), (n_steps, 3))
    if rate_walk:
        omega = np.cumsum(omega, axis=0)
    if mean_rate_deg:
        axis = rng.normal(size=3)
        omega = omega + np.radians(mean_rate_deg) * axis / np.linalg.norm(axis)
    acc_w = rng.normal(mu_a, 1.0, (n_steps, 3))
    # truth preintegration (ZOH) with specific force chosen so the world acceleration is acc_w at each step start
    exp, _, _ = _gamma(omega[:-1] * dt)
    rot = np.empty((n_steps, 3, 3))
    rot[0] = np.eye(3)
    for k in range(n_steps - 1):
        rot[k + 1] = rot[k] @ exp[k]
    f_true = np.einsum("nji,nj->ni", r0[None] @ rot, acc_w - g_w)  # f = R_B_W (a - g)
    b_a = np.zeros(3) if accel_bias is None else np.asarray(accel_bias, float)
    gyro_m = omega + rng.normal(0.0, np.radians(sigma_gyro_deg), omega.shape)
    acc_m = f_true + b_a + rng.normal(0.0, sigma_acc, f_true.shape)
    truth = preintegrate_samples(dt, omega, f_true, midpoint=False)
    meas = preintegrate_samples(dt, gyro_m, acc_m, midpoint=False)
    v0 = np.full(3, 0.3)
    box = rng.uniform(-2.5, 2.5, (n_features, 3))
    img_idx = np.round(np.arange(n_obs) * camera_period / dt).astype(int)
    t_img = truth.times[img_idx]
    # world positions and attitudes at the images
    p = np.outer(t_img, v0) + 0.5 * np.outer(t_img**2, g_w) + truth.beta[img_idx] @ r0.T
    r_wb = r0[None] @ truth.rot[img_idx]
    rays = np.einsum("nji,nkj->nki", r_wb, box[None] - p[:, None, :])
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    from vifuse_cli.simulate.windows import perturb_bearings

    rays = perturb_bearings(rays, np.radians(sigma_bearing_deg), rng)
    times = np.repeat(t_img, n_features)
    pre = meas.at(times)
    ref = meas.at(np.array([0.0]))
    noise = ImuNoiseParams(gyro_noise_density=np.radians(sigma_gyro_deg) * np.sqrt(dt),
                           accel_noise_density=sigma_acc * np.sqrt(dt), rate_hz=1.0 / dt)
    window = SingleWindow(0, "agent", 0, 0, gravity, tuple(str(i) for i in range(n_features)),
                          np.tile(np.arange(n_features), n_obs).astype(np.int64), rays.reshape(-1, 3),
                          np.full(n_obs * n_features, np.radians(sigma_bearing_deg)), pre, ref, np.zeros(3), noise)
    return PaperTrial(window, box @ r0, r0.T @ v0, r0.T @ g_w, b_a)


# --------------------------------------------------------------------------- single-room protocol


EUROC_NOISE = ImuNoiseParams(gyro_noise_density=1.7e-4, gyro_random_walk=2.0e-5, accel_noise_density=2.0e-3,
                             accel_random_walk=3.0e-3, rate_hz=200.0)


def room_tags(rng: np.random.Generator, n_tags: int, size: tuple[float, float, float] = (6.0, 6.0, 3.0)) -> Array:
    """Static tags on the floor and the four walls of a room centred on the origin (floor at z = 0)."""
    sx, sy, sz = size
    tags = np.empty((n_tags, 3))
    for i in range(n_tags):
        face = rng.integers(0, 5)
        x, y, z = rng.uniform(-sx / 2, sx / 2), rng.uniform(-sy / 2, sy / 2), rng.uniform(0.2, sz - 0.2)
        if face == 0:
            z = 0.0
        elif face == 1:
            x = -sx / 2
        elif face == 2:
            x = sx / 2
        elif face == 3:
            y = -sy / 2
        else:
            y = sy / 2
        tags[i] = (x, y, z)
    return tags


@dataclass
class RoomTrial:
    window: SingleWindow
    features_b: Array
    velocity_b: Array
    gravity_b: Array
    accel_bias: Array
    gyro_bias: Array
    gyro_bias_estimate: Array


def room_trial(rng: np.random.Generator, flight: Flight, agent: str, tags_w: Array, t_start: float, length: float,
               noise: ImuNoiseParams = EUROC_NOISE, sigma_bearing: float = 0.5 / 450.0, camera_rate: float = 30.0,
               gyro_bias_std: float = 0.005, accel_bias_std: float = 0.05, imu_noise: bool = True,
               static_end: float | None = None, camera_centre: Array | None = None) -> RoomTrial:
    """One single-room window (BENCHMARKS.md single-room): the flight's gyro and specific force sampled at
    ``noise.rate_hz`` with white noise, constant biases (per-axis std 0.005 rad/s, 0.05 m/s^2) plus their
    random walks; the gyro bias is estimated, as the window stage does, as the mean gyro over the static
    segment before take-off (0 .. ``static_end``); the accelerometer bias is left to the solver. Every tag is
    seen in every image (no field-of-view model) with ``sigma_bearing`` rad noise (0.5 px at f = 450 px).
    The state is reported at the window end.
    """
    dt = 1.0 / noise.rate_hz
    t_start = round(t_start / dt) * dt  # the window starts on an IMU sample
    static_end = flight.drones[0].t_static - 0.1 if static_end is None else static_end
    t_all = np.arange(0.0, t_start + length + dt / 2, dt)
    st = flight.state(t_all)[agent]
    f = st.specific_force_b(flight.gravity)
    bg = rng.normal(0.0, gyro_bias_std, 3)
    ba = rng.normal(0.0, accel_bias_std, 3)
    n = len(t_all)
    if imu_noise:
        walk_g = np.cumsum(rng.normal(0.0, noise.gyro_random_walk * np.sqrt(dt), (n, 3)), axis=0)
        walk_a = np.cumsum(rng.normal(0.0, noise.accel_random_walk * np.sqrt(dt), (n, 3)), axis=0)
        # the bias at the window start is the "constant" bias of the window
        i0 = int(round(t_start / dt))
        walk_g -= walk_g[i0]
        walk_a -= walk_a[i0]
        gyro = st.omega_b + bg + walk_g + rng.normal(0.0, noise.gyro_noise_density / np.sqrt(dt), (n, 3))
        acc = f + ba + walk_a + rng.normal(0.0, noise.accel_noise_density / np.sqrt(dt), (n, 3))
    else:
        gyro, acc = st.omega_b + bg, f + ba
    still = t_all < static_end
    bg_hat = gyro[still].mean(axis=0) if still.any() else np.zeros(3)
    i0 = int(round(t_start / dt))
    n_len = int(round(length / dt))
    pre = preintegrate_samples(dt, gyro[i0:i0 + n_len + 1] - bg_hat, acc[i0:i0 + n_len + 1], midpoint=True)
    t_img = np.arange(0.0, length + 1e-9, 1.0 / camera_rate)
    t_img = np.round(t_img / dt) * dt  # images on IMU samples
    st_img = flight.state(t_start + t_img)[agent]
    c = np.zeros(3) if camera_centre is None else np.asarray(camera_centre, float)
    cam_w = st_img.position + st_img.rotation @ c
    rays = np.einsum("nji,nkj->nki", st_img.rotation, tags_w[None] - cam_w[:, None, :])
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    from vifuse_cli.simulate.windows import perturb_bearings

    rays = perturb_bearings(rays, sigma_bearing, rng)
    k = len(tags_w)
    times = np.repeat(t_img, k)
    window = SingleWindow(0, agent, round(t_start * 1e9), round((t_start + length) * 1e9), flight.gravity,
                          tuple(str(i) for i in range(k)), np.tile(np.arange(k), len(t_img)).astype(np.int64),
                          rays.reshape(-1, 3), np.full(len(times), sigma_bearing), pre.at(times),
                          pre.at(np.array([t_img[-1]])), c, noise)
    end = flight.state(np.array([t_start + t_img[-1]]))[agent]
    r = end.rotation[0]
    g_w = np.array([0.0, 0.0, -flight.gravity])
    return RoomTrial(window, (tags_w - end.position[0]) @ r, r.T @ end.velocity[0], r.T @ g_w, ba, bg, bg_hat)


# --------------------------------------------------------------------------- single-room through the real path


@dataclass
class PipelineTrial:
    """One window built the way ``vifuse window`` builds it, with the truth at ``t_ref`` (the window end)."""

    window: SingleWindow
    window_status: str  # the window stage's status (ok, no_parallax, ...)
    features_b: Array
    velocity_b: Array
    gravity_b: Array
    accel_bias: Array  # true accelerometer bias at the window start (B)
    gyro_bias: Array  # true gyro bias at the window start
    gyro_bias_subtracted: Array  # what the window stage subtracted (static segment mean)
    accel_bias_subtracted: Array
    static_duration_s: float  # 0 when no static segment was found
    t_static_mid: float  # middle of the static segment (s), for the residual gyro-bias variance


def stage_bias_diagnostics(bias, suffix: str = "1") -> dict:
    """The window diagnostics ``vifuse solve`` gives a solver about one agent's biases (a ``window/bias.BiasChoice``):
    ``bias_source``, ``gyro_bias``, ``accel_bias`` (windows.parquet) and the static segment's mean specific force,
    duration and middle (``single_closed_form.STATIC_DIAGNOSTICS``, from the window manifest; None without one)."""
    seg = bias.static_segment
    return {f"bias_source_{suffix}": f"gyro={bias.gyro_source};accel={bias.accel_source}",
            f"gyro_bias_{suffix}": list(map(float, bias.gyro_bias)), f"accel_bias_{suffix}": list(map(float, bias.accel_bias)),
            f"static_accel_mean_{suffix}": None if seg is None else list(map(float, seg.accel_mean)),
            f"static_duration_s_{suffix}": None if seg is None else float(seg.duration_s),
            f"static_mid_ns_{suffix}": None if seg is None else (int(seg.start_ns) + int(seg.end_ns)) // 2}


def pipeline_room_trial(rng: np.random.Generator, flight: Flight, agent: str, tags_w: Array, t_start: float,
                        length: float, noise: ImuNoiseParams = EUROC_NOISE, sigma_bearing: float = 0.5 / 450.0,
                        camera_rate: float = 30.0, camera_centre: Array | None = None,
                        gyro_bias_option: str = "static", accel_bias_option: str = "static",
                        imu_profile: str = "default") -> PipelineTrial:
    """The single-room window through the real path: ``simulate/imu_model.simulate_imu`` (Kalibr noise model:
    white noise, initial biases N(0, 0.005 rad/s) / N(0, 0.05 m/s^2) per axis, random walks) on the flight's
    200 Hz samples -> ``window/bias`` (static segment, ``--gyro-bias`` / ``--accel-bias`` options, default
    ``static``) -> ``imu/preintegration.integrate_flight`` (with the bias Jacobians) -> ``window/assemble``
    ``single_window`` on camera times (``camera_rate`` Hz, not on IMU samples), every tag seen in every image
    with ``sigma_bearing`` rad noise. The truth is at the window end (``t_ref = t_end``, as ``vifuse window``).
    ``imu_profile="real"``: ADIS16448-like turn-on biases instead (``simulate/vibration.real_turn_on_biases``,
    0.1-0.3 m/s^2 and 0.01-0.03 rad/s per axis, as ``vifuse simulate --imu-profile real``). The window's
    diagnostics carry what ``vifuse solve`` gives the solvers: the bias source and subtracted biases
    (windows.parquet) and the static segment (the window manifest; ``single_closed_form.STATIC_DIAGNOSTICS``).
    """
    from vifuse_cli.imu.preintegration import integrate_flight
    from vifuse_cli.io.rig import ImuNoise
    from vifuse_cli.simulate.imu_model import simulate_imu
    from vifuse_cli.simulate.windows import perturb_bearings
    from vifuse_cli.window.assemble import AgentImu, BearingSeries, single_window
    from vifuse_cli.window.bias import choose_bias, detect_static_segment

    dt = 1.0 / noise.rate_hz
    t_imu = np.arange(0.0, t_start + length + 0.5, dt)
    t_ns = np.round(t_imu * 1e9).astype(np.int64)
    st = flight.state(t_imu)[agent]
    kalibr = ImuNoise(noise.gyro_noise_density, noise.gyro_random_walk, noise.accel_noise_density,
                      noise.accel_random_walk, noise.rate_hz)
    if imu_profile == "real":
        from vifuse_cli.simulate.vibration import real_turn_on_biases

        bg0, ba0 = real_turn_on_biases(rng)
        samples = simulate_imu(st, flight.gravity, kalibr, rng, rate=noise.rate_hz, initial_gyro_bias=bg0,
                               initial_accel_bias=ba0)
    elif imu_profile == "default":
        samples = simulate_imu(st, flight.gravity, kalibr, rng, rate=noise.rate_hz)
    else:
        raise ValueError(f"imu_profile {imu_profile!r}: expected default or real")
    seg = detect_static_segment(t_ns, samples.gyro, samples.accel, flight.gravity, noise.gyro_noise_density,
                                noise.accel_noise_density)
    bias = choose_bias(gyro_bias_option, accel_bias_option, seg, flight.gravity)
    pre = integrate_flight(t_ns, samples.gyro, samples.accel, bias.gyro_bias, bias.accel_bias, jacobians=True)
    c = np.zeros(3) if camera_centre is None else np.asarray(camera_centre, float)
    imu_agent = AgentImu(agent, pre, noise, c)
    phase = float(rng.uniform(0.0, 1.0 / camera_rate))  # camera clock independent of the IMU's
    t_img = t_start + phase + np.arange(0.0, length - phase + 1e-9, 1.0 / camera_rate)
    st_img = flight.state(t_img)[agent]
    cam_w = st_img.position + st_img.rotation @ c
    rays = np.einsum("nji,nkj->nki", st_img.rotation, tags_w[None] - cam_w[:, None, :])
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    rays = perturb_bearings(rays, sigma_bearing, rng)
    k = len(tags_w)
    cam = BearingSeries(np.repeat(np.round(t_img * 1e9).astype(np.int64), k), rays.reshape(-1, 3),
                        np.full(k * len(t_img), sigma_bearing), None,
                        np.tile(np.array([f"landmark:{i}" for i in range(k)]), len(t_img)))
    t0_ns, t1_ns = round(t_start * 1e9), round((t_start + length) * 1e9)
    aw = single_window(0, t0_ns, t1_ns, t1_ns, imu_agent, cam, flight.gravity)
    aw.window.diagnostics.update(stage_bias_diagnostics(bias))
    end = flight.state(np.array([t1_ns * 1e-9]))[agent]
    r = end.rotation[0]
    g_w = np.array([0.0, 0.0, -flight.gravity])
    i0 = int(np.searchsorted(t_imu, t_start))
    tag_of = [int(f.split(":")[1]) for f in aw.window.feature_ids]  # the window sorts the ids as strings
    feats_b = ((tags_w - end.position[0]) @ r)[tag_of]
    return PipelineTrial(aw.window, str(aw.diagnostics["status"]), feats_b, r.T @ end.velocity[0], r.T @ g_w,
                         samples.accel_bias[i0], samples.gyro_bias[i0], np.asarray(bias.gyro_bias),
                         np.asarray(bias.accel_bias), seg.duration_s if seg else 0.0,
                         0.5 * (seg.start_ns + seg.end_ns) * 1e-9 if seg else 0.0)
