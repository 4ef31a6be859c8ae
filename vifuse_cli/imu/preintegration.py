"""Whole-flight IMU preintegration (DESIGN.md, "Whole-flight preintegration"); pure numpy, no I/O.

One O(N) pass per agent and flight integrates, from the first sample ``t0``,

- ``Q(t)  = R_B(t0)_B(t)``                 rotation, ``dQ/dt = Q [w]x``
- ``S1(t) = integral_t0^t (Q f - c)``      single integral of the specific force in ``N0 = B(t0)``
- ``S2(t) = integral_t0^t S1``             double integral

where ``c`` is a constant vector (the flight mean of ``Q f``, about gravity in ``N0``) taken out so the
cumulative sums stay small: without it ``S2`` grows like ``g t^2 / 2`` (1.8e6 m after 10 minutes)
and rounding in the window differences would reach 1e-8 relative. It is added back exactly.

For a window starting at ``tA`` (the frame ``N`` of the body at ``tA``), at any times ``t``::

    C(t)     = Q(tA)^T Q(t)
    gamma(t) = Q(tA)^T [S1(t) - S1(tA) + c (t - tA)]
    beta(t)  = Q(tA)^T [S2(t) - S2(tA) - (t - tA) S1(tA) + c (t - tA)^2 / 2]

so every window costs O(its evaluation times), not O(its IMU samples).

Integration model (between samples ``k`` and ``k+1``, ``h = t_k+1 - t_k``, ``0 <= tau <= h``):

- the angular rate is linear in time; the rotation over ``[t_k, t_k + tau]`` is the exact
  exponential of the 4th-order Magnus vector
  ``phi(tau) = tau w_k + tau^2 / (2h) (w_k+1 - w_k) + tau^3 / (12h) (w_k x w_k+1)``
  (at ``tau = h``: ``h (w_k + w_k+1) / 2 + h^2 / 12 (w_k x w_k+1)``: the midpoint rate plus the
  commutator term; exact for a constant-axis rate);
- the specific force in ``N0``, ``a = Q f``, is linear between its sample values ``a_k = Q_k f_k``,
  and ``S1``, ``S2`` are the exact integrals of that interpolant (trapezoidal ``S1``; for ``S2`` the
  second-order-exact ``h S1_k + h^2 (2 a_k + a_k+1) / 6``); between samples they are evaluated by
  integrating the partial interval (cubic in ``tau``), never by interpolating ``S2`` linearly.

The prefix product of the per-interval rotations is a log-depth (Hillis-Steele) parallel scan over
quaternions in numpy: ceil(log2 N) vectorized Hamilton products instead of N Python steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vifuse_cli.geometry import hat, quat_to_matrix

Array = NDArray[np.float64]
NS = 1e-9


# ----------------------------------------------------------------------------- quaternion helpers
def quat_multiply(p: Array, q: Array) -> Array:
    """Hamilton product ``p q`` of xyzw quaternions, shape (..., 4)."""
    px, py, pz, pw = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qx, qy, qz, qw = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
        pw * qw - px * qx - py * qy - pz * qz,
    ], axis=-1)


def _cross(a: Array, b: Array) -> Array:
    """``np.cross`` for (..., 3) arrays without its axis bookkeeping (5x faster on small arrays)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    out[..., 0] = ay * bz - az * by
    out[..., 1] = az * bx - ax * bz
    out[..., 2] = ax * by - ay * bx
    return out


def quat_conjugate(q: Array) -> Array:
    """Inverse of unit xyzw quaternions."""
    out = np.array(q, dtype=float, copy=True)
    out[..., :3] *= -1.0
    return out


def quat_exp(rotation_vector: Array) -> Array:
    """Exact exponential map of rotation vectors (..., 3) to unit xyzw quaternions (..., 4)."""
    v = np.asarray(rotation_vector, dtype=float)
    theta2 = np.sum(v * v, axis=-1)
    theta = np.sqrt(theta2)
    small = theta < 1e-4
    safe = np.where(small, 1.0, theta)
    # sin(theta/2)/theta and cos(theta/2), Taylor series below 1e-4 rad (error < 1e-20)
    s = np.where(small, 0.5 - theta2 / 48.0 + theta2 * theta2 / 3840.0, np.sin(0.5 * safe) / safe)
    c = np.where(small, 1.0 - theta2 / 8.0 + theta2 * theta2 / 384.0, np.cos(0.5 * safe))
    return np.concatenate([v * s[..., None], c[..., None]], axis=-1)


def quat_rotate(q: Array, v: Array) -> Array:
    """Rotate vectors ``v`` (..., 3) by unit quaternions ``q`` (..., 4): ``R(q) v``."""
    u, w = q[..., :3], q[..., 3:4]
    t = 2.0 * _cross(u, v)
    return v + w * t + _cross(u, t)


def _hamilton(p: tuple[Array, ...], q: tuple[Array, ...]) -> tuple[Array, Array, Array, Array]:
    """Hamilton product on component arrays (x, y, z, w)."""
    px, py, pz, pw = p
    qx, qy, qz, qw = q
    return (pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
            pw * qw - px * qx - py * qy - pz * qz)


def _scan_components(comps: list[Array], out: list[Array] | None = None) -> list[Array]:
    """Inclusive prefix product of quaternion component arrays (x, y, z, w), each (n,).

    ``out``: optional four contiguous (n,) arrays to write the result into (saves a copy).
    """
    n = comps[0].shape[0]
    if n <= 4096:  # Hillis-Steele: ceil(log2 n) vectorized passes
        comps = [c.copy() for c in comps]
        d = 1
        while d < n:
            new = _hamilton(tuple(c[:-d] for c in comps), tuple(c[d:] for c in comps))
            for c, v in zip(comps, new, strict=True):
                c[d:] = v
            d *= 2
        if out is not None:
            for o, c in zip(out, comps, strict=True):
                o[:] = c
            return out
        return comps
    # blocked: rows of BLOCK consecutive increments, scanned column by column for all rows at once
    block = 64
    rows = -(-n // block)
    full = n // block
    identity = (0.0, 0.0, 0.0, 1.0)
    grid = []
    for c, e in zip(comps, identity, strict=True):
        g = np.empty((block, rows))  # g[m, r] = element r * block + m
        g.T[:full] = c[:full * block].reshape(full, block)
        if full < rows:
            g.T[full, :n - full * block] = c[full * block:]
            g.T[full, n - full * block:] = e
        grid.append(g)
    for m in range(1, block):
        new = _hamilton(tuple(g[m - 1] for g in grid), tuple(g[m] for g in grid))
        for g, v in zip(grid, new, strict=True):
            g[m] = v
    totals = _scan_components([g[-1].copy() for g in grid])  # prefix over the block products
    prev = [np.concatenate([[e], t[:-1]]) for t, e in zip(totals, identity, strict=True)]
    result = _hamilton(tuple(p[None, :] for p in prev), tuple(grid))
    if out is None:
        return [r.T.reshape(-1)[:n] for r in result]
    for o, r in zip(out, result, strict=True):
        o[:full * block].reshape(full, block)[:] = r.T[:full]
        if full < rows:
            o[full * block:] = r.T[full, :n - full * block]
    return out


def _quat_exp_components(vx: Array, vy: Array, vz: Array) -> tuple[Array, Array, Array, Array]:
    """:func:`quat_exp` on component arrays.

    Below 0.1 rad (every IMU interval short of 40 rad/s at 400 Hz) ``sin(theta/2)/theta`` and
    ``cos(theta/2)`` are even polynomials in ``theta`` to machine precision (the first omitted terms
    are below 1e-17), which avoids the square root and both transcendental functions.
    """
    t2 = vx * vx + vy * vy + vz * vz
    s = 0.5 + t2 * (-1.0 / 48.0 + t2 * (1.0 / 3840.0 + t2 * (-1.0 / 645120.0)))
    c = 1.0 + t2 * (-1.0 / 8.0 + t2 * (1.0 / 384.0 + t2 * (-1.0 / 46080.0 + t2 * (1.0 / 10321920.0))))
    large = t2 > 0.01
    if large.any():
        theta = np.sqrt(t2[large])
        s[large] = np.sin(0.5 * theta) / theta
        c[large] = np.cos(0.5 * theta)
    return vx * s, vy * s, vz * s, c


def _rotate_components(q: tuple[Array, ...], v: tuple[Array, ...],
                       out: tuple[Array, Array, Array] | None = None) -> tuple[Array, Array, Array]:
    """:func:`quat_rotate` on component arrays: ``v + w t + u x t`` with ``t = 2 u x v``."""
    ux, uy, uz, w = q
    vx, vy, vz = v
    tx = 2.0 * (uy * vz - uz * vy)
    ty = 2.0 * (uz * vx - ux * vz)
    tz = 2.0 * (ux * vy - uy * vx)
    res = out if out is not None else (np.empty_like(vx), np.empty_like(vy), np.empty_like(vz))
    np.add(vx + w * tx, uy * tz - uz * ty, out=res[0])
    np.add(vy + w * ty, uz * tx - ux * tz, out=res[1])
    np.add(vz + w * tz, ux * ty - uy * tx, out=res[2])
    return res


def quat_prefix_product(increments: Array) -> Array:
    """Inclusive prefix products ``P_k = q_0 q_1 ... q_k`` of xyzw quaternions (N, 4).

    Two-level scan: blocks of 64 consecutive increments are multiplied out column by column for all
    blocks at once (64 vectorized Hamilton products), the block products are scanned recursively
    (Hillis-Steele below 4096 elements: ceil(log2 n) vectorized passes), then each block is
    left-multiplied by the product of all blocks before it. O(N) work in O(64 + log N) numpy passes;
    rounding grows like ``eps (64 + log2 N)``. The result is renormalized.
    """
    q = np.asarray(increments, dtype=float)
    out = np.stack(_scan_components([np.ascontiguousarray(q[:, i]) for i in range(4)]), axis=1)
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    return out


# ----------------------------------------------------------------------------- the interval model
def magnus_vector(w_start: Array, w_end: Array, h: Array, tau: Array) -> Array:
    """Rotation vector of the body over ``[t_k, t_k + tau]`` for a rate linear from ``w_start`` to
    ``w_end`` over ``h`` (4th-order Magnus expansion; see the module docstring). Shapes broadcast."""
    tau = np.asarray(tau, dtype=float)[..., None]
    h = np.asarray(h, dtype=float)[..., None]
    dw = w_end - w_start
    return (tau * w_start + tau * tau / (2.0 * h) * dw
            + tau ** 3 / (12.0 * h) * _cross(w_start, w_end))


@dataclass(frozen=True)
class FlightPreintegration:
    """The cumulative quantities of one agent over a whole flight (module docstring).

    Arrays are component-major (contiguous rows, the layout the pass computes in): ``t_ns`` (N,)
    sample times; ``quat`` (4, N) ``Q_k = R_B(t0)_B(t_k)`` xyzw; ``s1``/``s2`` (3, N);
    ``accel_n0`` (3, N) ``a_k - c`` with ``a_k = Q_k f_k``; ``gyro`` (3, N) the bias-corrected rates;
    ``offset`` (3,) the constant ``c``; ``gyro_bias``/``accel_bias`` what was subtracted.

    Bias Jacobians (``integrate_flight(..., jacobians=True)``, else None): ``iq``/``iiq`` (9, N) the
    single and double integrals of ``Q - M`` (row-major 3x3 entries, ``Q`` linear between samples)
    and ``iq_offset`` (9,) the constant ``M`` (flight mean of ``Q``) taken out, as for ``S1``/``S2``.
    """

    t_ns: NDArray[np.int64]
    quat: Array
    s1: Array
    s2: Array
    accel_n0: Array
    gyro: Array
    offset: Array
    gyro_bias: Array
    accel_bias: Array
    iq: Array | None = None
    iiq: Array | None = None
    iq_offset: Array | None = None
    rot_n0: Array | None = None  # (9, N) Q_k entries, kept with the Jacobians

    @property
    def t0_ns(self) -> int:
        return int(self.t_ns[0])

    @property
    def t_end_ns(self) -> int:
        return int(self.t_ns[-1])

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    def locate(self, t_ns: ArrayLike) -> tuple[NDArray[np.int64], Array, Array]:
        """Interval index ``k`` (t_k <= t <= t_k+1), offset ``tau`` (s) and length ``h`` (s) of each time.

        Times outside ``[t0, t_end]`` raise ValueError (callers check coverage first).
        """
        t = np.asarray(t_ns, dtype=np.int64)
        if t.size and (t.min() < self.t_ns[0] or t.max() > self.t_ns[-1]):
            raise ValueError(f"time outside the IMU span [{self.t_ns[0]}, {self.t_ns[-1]}] ns")
        k = np.clip(np.searchsorted(self.t_ns, t, side="right") - 1, 0, len(self) - 2)
        tau = (t - self.t_ns[k]) * NS
        h = (self.t_ns[k + 1] - self.t_ns[k]) * NS
        return k, tau, h

    def evaluate(self, t_ns: ArrayLike) -> tuple[Array, Array, Array, Array]:
        """``Q``, ``S1``, ``S2`` and ``a - c`` (the interpolant) at arbitrary times inside the flight."""
        k, tau, h = self.locate(t_ns)
        gyro, acc = self.gyro.T, self.accel_n0.T
        phi = magnus_vector(gyro[k], gyro[k + 1], h, tau)
        q = quat_multiply(self.quat.T[k], quat_exp(phi))
        a0, a1 = acc[k], acc[k + 1]
        s1k, s2k = self.s1.T[k], self.s2.T[k]
        slope = (a1 - a0) / h[:, None]
        tc = tau[:, None]
        s1 = s1k + a0 * tc + slope * (tc * tc / 2.0)
        s2 = s2k + s1k * tc + a0 * (tc * tc / 2.0) + slope * (tc ** 3 / 6.0)
        return q, s1, s2, a0 + slope * tc

    def window(self, t_start_ns: int, t_ns: ArrayLike) -> tuple[Array, Array, Array]:
        """``C`` as xyzw quaternions (n, 4), ``gamma`` (n, 3), ``beta`` (n, 3) at ``t_ns`` for a window
        starting at ``t_start_ns`` (all in the frame ``N`` of the body at ``t_start_ns``)."""
        t = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        q_all, s1_all, s2_all, _ = self.evaluate(np.concatenate([[np.int64(t_start_ns)], t]))
        qa, s1a, s2a = q_all[:1], s1_all[0], s2_all[0]
        q, s1, s2 = q_all[1:], s1_all[1:], s2_all[1:]
        qa_inv = quat_conjugate(qa[0])
        dt = ((t - np.int64(t_start_ns)) * NS)[:, None]
        rel = quat_multiply(np.broadcast_to(qa_inv, q.shape), q)
        gamma = quat_rotate(np.broadcast_to(qa_inv, s1.shape[:-1] + (4,)), s1 - s1a + self.offset * dt)
        beta = quat_rotate(np.broadcast_to(qa_inv, s2.shape[:-1] + (4,)),
                           s2 - s2a - dt * s1a + self.offset * (dt * dt / 2.0))
        return rel, gamma, beta

    def specific_force_window(self, t_start_ns: int, t_ns: ArrayLike) -> Array:
        """The interpolated specific force ``C(t) f(t)`` in the window frame ``N`` at ``t_ns`` (n, 3)."""
        t = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        qa, _, _, _ = self.evaluate(np.array([t_start_ns], dtype=np.int64))
        _, _, _, a = self.evaluate(t)
        qa_inv = np.broadcast_to(quat_conjugate(qa[0]), a.shape[:-1] + (4,))
        return quat_rotate(qa_inv, a + self.offset)

    def bias_jacobians(self, t_start_ns: int, t_ns: ArrayLike) -> tuple[Array, Array]:
        """``H(t) = integral_tA^t C`` and ``G(t) = integral_tA^t H`` (n, 3, 3) in the window frame:
        ``H = Q(tA)^T [IQ(t) - IQ(tA) + M dt]``, ``G = Q(tA)^T [IIQ(t) - IIQ(tA) - dt IQ(tA) + M dt^2 / 2]``.

        A constant accelerometer bias ``b_a`` adds ``H b_a`` to ``gamma`` and ``G b_a`` to ``beta``.
        """
        if self.iq is None or self.iiq is None or self.iq_offset is None or self.rot_n0 is None:
            raise ValueError("bias Jacobians were not integrated (integrate_flight(..., jacobians=True))")
        t = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        all_t = np.concatenate([[np.int64(t_start_ns)], t])
        k, tau, h = self.locate(all_t)
        r0, r1 = self.rot_n0.T[k] - self.iq_offset, self.rot_n0.T[k + 1] - self.iq_offset  # (n, 9), centred
        slope = (r1 - r0) / h[:, None]
        tc = tau[:, None]
        iq = self.iq.T[k] + r0 * tc + slope * (tc * tc / 2.0)
        iiq = self.iiq.T[k] + self.iq.T[k] * tc + r0 * (tc * tc / 2.0) + slope * (tc ** 3 / 6.0)
        dt = ((t - np.int64(t_start_ns)) * NS)[:, None]
        h_flat = iq[1:] - iq[0] + self.iq_offset * dt
        g_flat = iiq[1:] - iiq[0] - dt * iq[0] + self.iq_offset * (dt * dt / 2.0)
        qa = quat_to_matrix(self.evaluate(all_t[:1])[0][0])
        return qa.T @ h_flat.reshape(-1, 3, 3), qa.T @ g_flat.reshape(-1, 3, 3)

    def mean_specific_force_n0(self, t_from_ns: int, t_to_ns: int) -> Array:
        """Time average of ``Q f`` over ``[t_from, t_to]`` in ``N0``: ``(S1(t_to) - S1(t_from)) / T + c``."""
        _, s1, _, _ = self.evaluate(np.array([t_from_ns, t_to_ns], dtype=np.int64))
        span = (t_to_ns - t_from_ns) * NS
        return (s1[1] - s1[0]) / span + self.offset


def integrate_flight(t_ns: ArrayLike, gyro: ArrayLike, accel: ArrayLike, gyro_bias: ArrayLike | None = None,
                     accel_bias: ArrayLike | None = None, jacobians: bool = False) -> FlightPreintegration:
    """The whole-flight cumulative pass for one agent (module docstring).

    Parameters
    ----------
    t_ns : (N,) int64, strictly increasing sample times.
    gyro : (N, 3) angular rate in B (rad/s); ``gyro_bias`` (3,) is subtracted first.
    accel : (N, 3) specific force in B (m/s^2); ``accel_bias`` (3,) is subtracted first.
    jacobians : also integrate ``Q`` once and twice, for the accelerometer-bias Jacobians
        (:meth:`FlightPreintegration.bias_jacobians`; 9 more cumulative sums).
    """
    t = np.asarray(t_ns, dtype=np.int64)
    w = np.asarray(gyro, dtype=float)
    f = np.asarray(accel, dtype=float)
    n = t.shape[0]
    if n < 2:
        raise ValueError("integrate_flight needs at least two IMU samples")
    if w.shape != (n, 3) or f.shape != (n, 3):
        raise ValueError(f"gyro and accel must be ({n}, 3), got {w.shape} and {f.shape}")
    steps = np.diff(t)
    if np.any(steps <= 0):
        k = int(np.argmax(steps <= 0))
        raise ValueError(f"IMU times must strictly increase (sample {k + 1}: {t[k + 1]} after {t[k]})")
    bg = np.zeros(3) if gyro_bias is None else np.asarray(gyro_bias, dtype=float).reshape(3)
    ba = np.zeros(3) if accel_bias is None else np.asarray(accel_bias, dtype=float).reshape(3)
    h = steps * NS
    # structure of arrays from here on: contiguous per-component vectors (about 3x faster than (N, 3))
    gyro_rows = np.empty((3, n))  # kept in the result (partial-interval rotations)
    np.subtract(w.T, bg[:, None], out=gyro_rows)
    wx, wy, wz = gyro_rows
    fx, fy, fz = (f[:, i] - ba[i] for i in range(3))
    # per-interval Magnus vector h (w_k + w_k+1) / 2 + h^2 / 12 (w_k x w_k+1)
    half, c12 = 0.5 * h, h * h / 12.0
    phi = [half * (c[:-1] + c[1:]) for c in (wx, wy, wz)]
    phi[0] += c12 * (wy[:-1] * wz[1:] - wz[:-1] * wy[1:])
    phi[1] += c12 * (wz[:-1] * wx[1:] - wx[:-1] * wz[1:])
    phi[2] += c12 * (wx[:-1] * wy[1:] - wy[:-1] * wx[1:])
    inc = _quat_exp_components(*phi)
    quat = np.empty((4, n))  # component-major: quat[:, k] = Q_k (xyzw), Q_0 = identity
    quat[:, 0] = (0.0, 0.0, 0.0, 1.0)
    # products of exact unit quaternions stay unit to ~eps (64 + log2 N): no renormalization pass
    _scan_components(list(inc), out=[row[1:] for row in quat])
    accel = np.empty((3, n))
    _rotate_components(tuple(quat), (fx, fy, fz), out=tuple(accel))
    offset = accel.mean(axis=1)
    accel -= offset[:, None]
    s1 = np.zeros((3, n))
    s2 = np.zeros((3, n))
    c6 = h * h / 6.0
    for comp, r1, r2 in zip(accel, s1, s2, strict=True):
        np.cumsum(half * (comp[:-1] + comp[1:]), out=r1[1:])
        np.cumsum(h * r1[:-1] + c6 * (2.0 * comp[:-1] + comp[1:]), out=r2[1:])
    if not jacobians:
        return FlightPreintegration(t, quat, s1, s2, accel, gyro_rows, offset, bg, ba)
    rot = quat_to_matrix(quat.T).reshape(n, 9).T.copy()  # (9, N) row-major entries of Q_k
    iq_offset = rot.mean(axis=1)
    centred = rot - iq_offset[:, None]
    iq = np.zeros((9, n))
    iiq = np.zeros((9, n))
    for comp, r1, r2 in zip(centred, iq, iiq, strict=True):
        np.cumsum(half * (comp[:-1] + comp[1:]), out=r1[1:])
        np.cumsum(h * r1[:-1] + c6 * (2.0 * comp[:-1] + comp[1:]), out=r2[1:])
    return FlightPreintegration(t, quat, s1, s2, accel, gyro_rows, offset, bg, ba, iq, iiq, iq_offset, rot)


def integrate_window_direct(t_ns: ArrayLike, gyro: ArrayLike, accel: ArrayLike, t_start_ns: int,
                            t_eval_ns: ArrayLike, gyro_bias: ArrayLike | None = None,
                            accel_bias: ArrayLike | None = None) -> tuple[Array, Array, Array]:
    """Reference: integrate one window sequentially from ``t_start`` (same interval model, no
    cumulative sums, no prefix scan). Returns C matrices (n, 3, 3), gamma, beta at ``t_eval_ns``.

    O(window samples) with a Python loop: for tests and for measuring the cumulative scheme.
    """
    t = np.asarray(t_ns, dtype=np.int64)
    w = np.asarray(gyro, dtype=float) - (0.0 if gyro_bias is None else np.asarray(gyro_bias, float))
    f = np.asarray(accel, dtype=float) - (0.0 if accel_bias is None else np.asarray(accel_bias, float))
    te = np.asarray(t_eval_ns, dtype=np.int64)
    order = np.argsort(te)
    k0 = int(np.clip(np.searchsorted(t, t_start_ns, side="right") - 1, 0, len(t) - 2))
    t_last = int(te.max()) if te.size else t_start_ns
    k1 = int(np.clip(np.searchsorted(t, t_last, side="right") - 1, 0, len(t) - 2))
    # rotation C(t_k) for the knots k0 .. k1 + 1, from C(t_start) = I
    h0 = (t[k0 + 1] - t[k0]) * NS
    tau_a = (t_start_ns - t[k0]) * NS
    back = quat_conjugate(quat_exp(magnus_vector(w[k0], w[k0 + 1], h0, tau_a)))  # C(t_k0)
    knots_q = [back]
    for k in range(k0, k1 + 1):
        hk = (t[k + 1] - t[k]) * NS
        knots_q.append(quat_multiply(knots_q[-1], quat_exp(magnus_vector(w[k], w[k + 1], hk, hk))))
    knots_q = np.array(knots_q)  # index i <-> sample k0 + i
    a_knot = quat_rotate(knots_q, f[k0:k1 + 2])

    def a_at(time: int) -> tuple[int, float, float, Array, Array]:
        k = int(np.clip(np.searchsorted(t, time, side="right") - 1, 0, len(t) - 2))
        hk = (t[k + 1] - t[k]) * NS
        tau = (time - t[k]) * NS
        a0, a1 = a_knot[k - k0], a_knot[k - k0 + 1]
        return k, tau, hk, a0, a1

    rot_out = np.empty((te.size, 3, 3))
    vel_out = np.empty((te.size, 3))
    beta_out = np.empty((te.size, 3))
    # march along the knots, integrating the piecewise-linear a in N from t_start
    _, tau_s, h_s, a0s, a1s = a_at(t_start_ns)
    a_prev = a0s + (a1s - a0s) * (tau_s / h_s)
    t_prev = t_start_ns
    vel = np.zeros(3)
    pos = np.zeros(3)
    knot = k0 + 1
    for j in order:
        target = int(te[j])
        while knot <= k1 + 1 and t[knot] <= target:
            dt = (t[knot] - t_prev) * NS
            a_next = a_knot[knot - k0]
            pos = pos + dt * vel + dt * dt * (2.0 * a_prev + a_next) / 6.0
            vel = vel + dt * 0.5 * (a_prev + a_next)
            a_prev, t_prev = a_next, int(t[knot])
            knot += 1
        k, tau, hk, a0, a1 = a_at(target)
        a_t = a0 + (a1 - a0) * (tau / hk)
        dt = (target - t_prev) * NS
        beta_out[j] = pos + dt * vel + dt * dt * (2.0 * a_prev + a_t) / 6.0
        vel_out[j] = vel + dt * 0.5 * (a_prev + a_t)
        qk = knots_q[k - k0]
        rot_out[j] = quat_to_matrix(quat_multiply(qk, quat_exp(magnus_vector(w[k], w[k + 1], hk, tau))))
    return rot_out, vel_out, beta_out


# ----------------------------------------------------------------------------- first-order error propagation
#: Euler substeps per second of the error chain (:func:`error_propagation`): the step of the model the single-agent
#: covariance was measured with (``single_ml.preintegration_error_covariance``, robustness_findings F13)
ERROR_SUBSTEPS_PER_S = 200.0
ERROR_DIM = 15  # e = [phi, dvel, dbeta, db_g, db_a]
_NILPOTENT_ORDER = 4  # F^4 = 0: the longest chain is db_g -> phi -> dvel -> dbeta


@dataclass(frozen=True)
class ErrorPropagation:
    """First-order preintegration errors on a grid ``t_0 < ... < t_n-1`` (relative to tA) as a linear Gauss-Markov
    chain on ``e = [phi, dvel, dbeta, db_g, db_a]`` (15): ``e_j = A_j e_j-1 + w_j``, ``w_j ~ N(0, Q_j)``
    independent, ``e_-1 ~ N(0, initial)`` at tA (:func:`error_propagation`).

    ``transition`` (n, 15, 15) the ``A_j``, ``noise`` (n, 15, 15) the ``Q_j``, ``initial`` (15, 15)."""

    transition: Array
    noise: Array
    initial: Array

    def __len__(self) -> int:
        return int(self.transition.shape[0])

    def marginals(self) -> Array:
        """(n, 15, 15) ``P_j = Cov(e_j) = A_j P_j-1 A_j^T + Q_j`` (symmetrized)."""
        out = np.empty_like(self.noise)
        p = self.initial
        for j in range(len(self)):
            a = self.transition[j]
            p = a @ p @ a.T + self.noise[j]
            p = 0.5 * (p + p.T)
            out[j] = p
        return out

    def covariance(self, dim: int = 9) -> Array:
        """Joint covariance (dim n, dim n) of the first ``dim`` error components (9: ``[phi, dvel, dbeta]``) at every
        grid time: ``Cov(e_j, e_i) = A_j ... A_i+1 P_i`` for ``j >= i``, one matrix product (the cumulative
        transitions ``Psi_j = A_j ... A_0`` are unipotent: ``Psi_j Psi_i^-1`` is well conditioned)."""
        n = len(self)
        if n == 0:
            return np.zeros((0, 0))
        marg = self.marginals()
        psi = np.empty_like(self.transition)
        acc = np.eye(ERROR_DIM)
        for j in range(n):
            acc = self.transition[j] @ acc
            psi[j] = acc
        left = psi[:, :dim, :].reshape(dim * n, ERROR_DIM)  # rows of Psi_j
        right = np.linalg.solve(psi, marg[:, :, :dim])  # Psi_i^-1 P_i, (n, 15, dim)
        lower = (left @ right.transpose(1, 0, 2).reshape(ERROR_DIM, dim * n)).reshape(n, dim, n, dim)
        below = np.tri(n, n, -1)[:, None, :, None]  # block (j, i) of ``lower`` is Cov(e_j, e_i) for j >= i
        cov = (lower * below).reshape(dim * n, dim * n)
        cov = cov + cov.T
        diag = np.arange(n)
        cov.reshape(n, dim, n, dim)[diag, :, diag, :] = marg[:, :dim, :dim]
        return cov

    def weighted(self, weights: Array, dim: int = 9) -> Array:
        """``W Sigma W^T`` for ``W`` (d, dim n) and ``Sigma`` = :meth:`covariance` without forming ``Sigma``:
        ``U_j = W_j S + U_j+1 A_j+1`` (``S`` the first ``dim`` rows of e, ``W_j`` the columns of grid time j),
        then ``sum_j U_j Q_j U_j^T + (U_0 A_0) initial (U_0 A_0)^T``. O(n) products of (d, 15) matrices."""
        w = np.asarray(weights, float)
        n = len(self)
        d = w.shape[0]
        if n == 0:
            return np.zeros((d, d))
        wb = w.reshape(d, n, dim)
        u = np.zeros((d, ERROR_DIM))
        us = np.empty((n, d, ERROR_DIM))
        for j in range(n - 1, -1, -1):
            if j < n - 1:
                u = u @ self.transition[j + 1]
            u[:, :dim] += wb[:, j, :]
            us[j] = u
        weighted_noise = us @ self.noise  # (n, d, 15)
        out = weighted_noise.transpose(1, 0, 2).reshape(d, -1) @ us.transpose(1, 0, 2).reshape(d, -1).T
        u0 = us[0] @ self.transition[0]
        out += u0 @ self.initial @ u0.T
        return 0.5 * (out + out.T)


def error_propagation(times: ArrayLike, rot: ArrayLike, accel_n: ArrayLike, gyro_noise_density: float,
                      accel_noise_density: float, gyro_random_walk: float, accel_random_walk: float,
                      gyro_bias_var: float = 0.0, substeps_per_s: float = ERROR_SUBSTEPS_PER_S) -> ErrorPropagation:
    """The preintegration error chain on the grid ``times`` (sorted, relative to tA, the first >= 0) with ``C_meas =
    Exp(phi) C``: white gyro / accelerometer noise (densities), both bias random walks, and a constant gyro-bias
    error of variance ``gyro_bias_var`` per axis at tA (what the static estimate leaves)::

        phi' = C db_g + n_g,   dvel' = -[a]x phi + C db_a + n_a,   dbeta' = dvel,   db_g' = w_g,   db_a' = w_a

    ``rot`` (n, 3, 3) = C and ``accel_n`` (n, 3) = a = C f at ``times``; interval j (``t_j-1 .. t_j``, ``t_-1 = 0``)
    holds ``C_j-1``, ``a_j-1`` (the first: I, ``a_0``). Each interval is ``m = ceil(span substeps_per_s)`` Euler steps
    of the discrete error state (Forster et al. 2017 style, ``A = I + F h``, noise input ``B = G``, ``Q_d = diag(q) h``),
    summed in closed form: ``F`` is nilpotent (``F^4 = 0``), so with ``N = F h``::

        A^m = sum_k binom(m, k) N^k,     sum_i<m A^i Q_d A^iT = sum_k,l S_kl N^k Q_d N^lT,
        S_kl = sum_i<m binom(i, k) binom(i, l)                                  (k, l = 0 .. 3)

    -- the same numbers as stepping the m substeps one by one, at a cost independent of m, vectorized over the
    intervals. ``substeps_per_s = inf``: the continuous chain exactly (``exp(F span)`` and the noise integral, the
    same sums with ``1 / k!`` and ``1 / (k! l! (k + l + 1))``); the Euler chain is first order in the substep: at
    200 / s the first images' ``dbeta`` sd is a few % under the exact one (0.05 s after tA: ~7 %), later ones less."""
    t = np.asarray(times, float).reshape(-1)
    n = len(t)
    rot = np.asarray(rot, float).reshape(n, 3, 3)
    acc = np.asarray(accel_n, float).reshape(n, 3)
    init = np.zeros((ERROR_DIM, ERROR_DIM))
    init[9:12, 9:12] = gyro_bias_var * np.eye(3)
    if n == 0:
        return ErrorPropagation(np.zeros((0, ERROR_DIM, ERROR_DIM)), np.zeros((0, ERROR_DIM, ERROR_DIM)), init)
    span = np.diff(t, prepend=0.0)
    moving = span > 0
    exact = not np.isfinite(substeps_per_s)
    if exact:  # the continuous chain: one "step" of the whole interval with the exponential's coefficients
        steps = moving.astype(float)
        h = np.where(moving, span, 0.0)
    else:
        steps = np.where(moving, np.maximum(1.0, np.ceil(span * substeps_per_s)), 0.0)
        h = np.where(moving, span / np.maximum(steps, 1.0), 0.0)
    c = np.concatenate([np.eye(3)[None], rot[:-1]])
    a = np.concatenate([acc[:1], acc[:-1]])
    hh = h[:, None, None]
    nmat = np.zeros((n, ERROR_DIM, ERROR_DIM))
    nmat[:, 0:3, 9:12] = c * hh
    nmat[:, 3:6, 0:3] = -hat(a) * hh
    nmat[:, 3:6, 12:15] = c * hh
    nmat[:, 6:9, 3:6] = np.eye(3) * hh
    powers = [np.broadcast_to(np.eye(ERROR_DIM), nmat.shape), nmat]
    for _ in range(2, _NILPOTENT_ORDER):
        powers.append(powers[-1] @ nmat)
    powers = np.stack(powers, axis=1)  # (n, 4, 15, 15): N^k
    fact = np.array([1.0, 1.0, 2.0, 6.0])
    if exact:  # exp(N) = sum N^k / k!, int_0^1 exp(N s) Q exp(N s)^T ds = sum N^k Q N^lT / (k! l! (k + l + 1))
        binom_m = np.where(moving[:, None], 1.0 / fact[None, :], 0.0)
        binom_m[~moving, 0] = 1.0
        k = np.arange(_NILPOTENT_ORDER)
        s_kl = np.where(moving[:, None, None],
                        (1.0 / (fact[:, None] * fact[None, :] * (k[:, None] + k[None, :] + 1)))[None], 0.0)
    else:
        # binom(m, k) and S_kl = sum_i<m binom(i, k) binom(i, l), by the sums over i (m is at most a few hundred)
        m_max = int(steps.max())
        i = np.arange(m_max, dtype=float)
        binom_i = np.stack([np.ones_like(i), i, i * (i - 1) / 2, i * (i - 1) * (i - 2) / 6])  # (4, m_max)
        prod = binom_i[:, None, :] * binom_i[None, :, :]  # (4, 4, m_max)
        cums = np.concatenate([np.zeros((4, 4, 1)), np.cumsum(prod, axis=2)], axis=2)
        s_kl = np.moveaxis(cums[:, :, steps.astype(int)], 2, 0)  # (n, 4, 4)
        mm = steps
        binom_m = np.stack([np.ones_like(mm), mm, mm * (mm - 1) / 2, mm * (mm - 1) * (mm - 2) / 6], axis=1)  # (n, 4)
    trans = np.einsum("nk,nkab->nab", binom_m, powers)
    q_diag = np.zeros((n, ERROR_DIM))
    q_diag[:, 0:3] = gyro_noise_density ** 2
    q_diag[:, 3:6] = accel_noise_density ** 2
    q_diag[:, 9:12] = gyro_random_walk ** 2
    q_diag[:, 12:15] = accel_random_walk ** 2
    q_diag *= h[:, None]
    scaled = powers * q_diag[:, None, None, :]  # N^k Q_d
    right = np.einsum("nkl,nlcb->nkbc", s_kl, powers)  # sum_l S_kl (N^l)^T
    noise = np.matmul(scaled, right).sum(axis=1)
    noise = 0.5 * (noise + noise.transpose(0, 2, 1))
    return ErrorPropagation(trans, noise, init)
