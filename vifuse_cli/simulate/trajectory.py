"""Exact kinematics of quadrotors flying in a motion-capture room (the simulator's truth).

Each drone's position is an analytic function of time (horizontal loops, figure eights, or a
near-constant-velocity drift for the degenerate ``hover`` case), blended in from a static
ground position by a C3 smoothstep so real-flight features (a static segment before take-off)
are present. The attitude is what a quadrotor needs: its thrust axis ``z_B`` is parallel to
``a_W - g_W``, and its yaw is fixed, slowly turning, or facing the next drone so it stays in
the camera's view. Body rates are ``vee(R^T dR/dt)`` with dR/dt from a 4th-order central
difference of the analytic attitude (error ~1e-12 rad/s), so gyro and attitude agree.

Frames and units follow DESIGN.md: W is z up with ``g_W = [0, 0, -g]``; ``R_W_B`` maps body to
world; SI units; times in seconds here (the recorder converts to int64 ns).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from vifuse_cli.geometry import vee

Array = NDArray[np.float64]
SCENARIOS = ("loops", "figure8", "hover", "line", "spin")
YAW_MODES = ("face", "fixed", "turn")


@dataclass(frozen=True)
class DroneMotion:
    """Parameters of one drone's analytic flight (see :func:`random_flight` for the ranges)."""

    name: str
    scenario: str = "loops"
    centre: tuple[float, float, float] = (0.0, 0.0, 1.0)
    radius: float = 1.0  # m (loops, figure8); hover: drift amplitude unused
    angular_rate: float = 1.0  # rad/s of the loop (centripetal acceleration radius * rate^2)
    phase: float = 0.0
    direction: float = 1.0  # +1 counter-clockwise, -1 clockwise seen from above
    altitude_amplitude: float = 0.1  # m
    altitude_rate: float = 0.7  # rad/s
    drift_velocity: tuple[float, float, float] = (0.1, 0.05, 0.0)  # m/s (hover)
    yaw_mode: str = "face"  # face the next drone, fixed, or turn slowly
    yaw0: float = 0.0
    yaw_rate: float = 0.05  # rad/s (turn)
    t_static: float = 1.5  # s on the ground before take-off
    t_takeoff: float = 2.0  # s of smooth blend from the ground into the flight pattern
    ground_height: float = 0.12  # m: body origin of a drone standing on its legs (tags clear of the floor)
    parked: bool = False  # stays on the ground the whole flight (motors off), yaw fixed at its start value
    spin_rate: float = 0.0  # rad/s of the yaw spin (scenario spin: pure rotation in place)


@dataclass
class KinematicState:
    """Truth of one drone at ``times``: p, v, a in W; ``R_W_B``; body rates ``omega_b``."""

    times: Array
    position: Array
    velocity: Array
    acceleration: Array
    rotation: Array
    omega_b: Array

    def specific_force_b(self, gravity: float) -> Array:
        """Ideal accelerometer reading ``f_B = R_B_W (a_W - g_W)``."""
        g_w = np.array([0.0, 0.0, -gravity])
        return np.einsum("nji,nj->ni", self.rotation, self.acceleration - g_w)


def _smoothstep(x: Array) -> tuple[Array, Array, Array]:
    """C3 septic smoothstep s(x) on [0, 1] and its first two derivatives (in x)."""
    x = np.clip(x, 0.0, 1.0)
    s = x**4 * (35 - 84 * x + 70 * x**2 - 20 * x**3)
    ds = 140 * x**3 * (1 - x) ** 3
    d2s = 420 * x**2 * (1 - x) ** 2 * (1 - 2 * x)
    return s, ds, d2s


def _pattern(m: DroneMotion, t: Array) -> tuple[Array, Array, Array]:
    """Flight pattern position, velocity, acceleration (before the take-off blend)."""
    n = t.shape[0]
    p, v, a = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
    c = np.asarray(m.centre, dtype=float)
    w, r = m.direction * m.angular_rate, m.radius
    th = w * t + m.phase
    if m.scenario == "loops":
        p[:, 0], p[:, 1] = r * np.cos(th), r * np.sin(th)
        v[:, 0], v[:, 1] = -r * w * np.sin(th), r * w * np.cos(th)
        a[:, 0], a[:, 1] = -r * w * w * np.cos(th), -r * w * w * np.sin(th)
    elif m.scenario == "figure8":
        p[:, 0], p[:, 1] = r * np.sin(th), 0.5 * r * np.sin(2 * th)
        v[:, 0], v[:, 1] = r * w * np.cos(th), r * w * np.cos(2 * th)
        a[:, 0], a[:, 1] = -r * w * w * np.sin(th), -2 * r * w * w * np.sin(2 * th)
    elif m.scenario in ("hover", "line"):
        vd = np.asarray(m.drift_velocity, dtype=float)
        p[:] = np.outer(t, vd)
        v[:] = vd
    elif m.scenario == "spin":
        pass  # hovers at the centre; the yaw turns (Flight._rotations)
    else:
        raise ValueError(f"unknown scenario {m.scenario!r}; expected one of {', '.join(SCENARIOS)}")
    wz, az = m.altitude_rate, m.altitude_amplitude
    if m.scenario in ("hover", "line", "spin"):
        az = 0.0  # truly constant velocity: the degenerate case (no scale, Property 1 / 8)
    p[:, 2] = az * np.sin(wz * t)
    v[:, 2] = az * wz * np.cos(wz * t)
    a[:, 2] = -az * wz * wz * np.sin(wz * t)
    return p + c, v, a


def _blended(m: DroneMotion, t: Array) -> tuple[Array, Array, Array]:
    """Static on the ground, then a C3 blend into the pattern: p = g + s (pattern - g)."""
    p, v, a = _pattern(m, t)
    if m.t_takeoff <= 0 and not m.parked:
        return p, v, a
    t_end = m.t_static + m.t_takeoff
    p_end, _, _ = _pattern(m, np.array([t_end]))
    ground = np.array([p_end[0, 0], p_end[0, 1], m.ground_height])
    if m.parked:
        zero = np.zeros((t.shape[0], 3))
        return np.broadcast_to(ground, (t.shape[0], 3)).copy(), zero, zero.copy()
    s, ds, d2s = _smoothstep((t - m.t_static) / m.t_takeoff)
    ds, d2s = ds / m.t_takeoff, d2s / m.t_takeoff**2
    d = p - ground
    pos = ground + s[:, None] * d
    vel = ds[:, None] * d + s[:, None] * v
    acc = d2s[:, None] * d + 2 * ds[:, None] * v + s[:, None] * a
    return pos, vel, acc


@dataclass(frozen=True)
class Flight:
    """Several drones flying together; ``state(t)`` gives each one's exact kinematics."""

    drones: tuple[DroneMotion, ...]
    gravity: float = 9.81
    duration: float = 12.0
    extra: dict = field(default_factory=dict, compare=False)

    @property
    def names(self) -> list[str]:
        return [d.name for d in self.drones]

    def _positions(self, t: Array) -> list[tuple[Array, Array, Array]]:
        return [_blended(d, t) for d in self.drones]

    def _rotations(self, t: Array, pva: list[tuple[Array, Array, Array]]) -> list[Array]:
        g_w = np.array([0.0, 0.0, -self.gravity])
        out = []
        for i, d in enumerate(self.drones):
            p, _, a = pva[i]
            thrust = a - g_w
            z_b = thrust / np.linalg.norm(thrust, axis=1, keepdims=True)
            if d.scenario == "spin" and not d.parked:
                # pure rotation in place: the yaw rate blends in with the take-off (quintic smoothstep), then stays
                x = (t - d.t_static) / max(d.t_takeoff, 1e-9)
                xc = np.clip(x, 0.0, 1.0)  # integral of the quintic smoothstep, then linear
                ramp = np.where(x >= 1, x - 0.5, xc**4 * (2.5 - 3.0 * xc + xc**2))
                yaw = d.yaw0 + d.spin_rate * d.t_takeoff * ramp
            elif d.parked:
                yaw = np.full_like(t, self._parked_yaw(i))
            elif d.yaw_mode == "face":
                other = pva[(i + 1) % len(self.drones)][0]
                rel = other - p
                yaw = np.arctan2(rel[:, 1], rel[:, 0])
            elif d.yaw_mode == "turn":
                yaw = d.yaw0 + d.yaw_rate * t
            elif d.yaw_mode == "fixed":
                yaw = np.full_like(t, d.yaw0)
            else:
                raise ValueError(f"unknown yaw mode {d.yaw_mode!r}; expected one of {', '.join(YAW_MODES)}")
            x_c = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=1)
            y_b = np.cross(z_b, x_c)
            y_b /= np.linalg.norm(y_b, axis=1, keepdims=True)
            x_b = np.cross(y_b, z_b)
            out.append(np.stack([x_b, y_b, z_b], axis=2))
        return out

    def _parked_yaw(self, i: int) -> float:
        """A parked drone keeps the yaw it had at t = 0 (facing the next drone in ``face`` mode)."""
        d = self.drones[i]
        if d.yaw_mode != "face":
            return float(d.yaw0)
        t0 = np.zeros(1)
        rel = _blended(self.drones[(i + 1) % len(self.drones)], t0)[0][0] - _blended(d, t0)[0][0]
        return float(np.arctan2(rel[1], rel[0]))

    def state(self, times: Array) -> dict[str, KinematicState]:
        """Exact state of every drone at ``times`` (s)."""
        t = np.atleast_1d(np.asarray(times, dtype=float))
        pva = self._positions(t)
        rots = self._rotations(t, pva)
        h = 1e-3  # 4th-order central difference of R: truncation ~h^4, roundoff ~eps/h
        shifted = [self._rotations(t + k * h, self._positions(t + k * h)) for k in (-2, -1, 1, 2)]
        result = {}
        for i, d in enumerate(self.drones):
            rm2, rm1, rp1, rp2 = (s[i] for s in shifted)
            r_dot = (rm2 - 8 * rm1 + 8 * rp1 - rp2) / (12 * h)
            omega = vee(np.swapaxes(rots[i], 1, 2) @ r_dot)
            p, v, a = pva[i]
            result[d.name] = KinematicState(t, p, v, a, rots[i], omega)
        return result


def random_flight(rng: np.random.Generator, scenario: str = "loops", n_agents: int = 2,
                  duration: float = 12.0, yaw_mode: str = "face", t_static: float = 1.5,
                  t_takeoff: float = 2.0, gravity: float = 9.81,
                  names: list[str] | None = None, separation: float | None = None,
                  parked: int = 0) -> Flight:
    """Random flight per BENCHMARKS.md coop-loops: radius 0.8-1.5 m, centripetal acceleration
    0.5-2 m/s^2, random phase and direction, altitude 0.8-1.5 m with +-0.1 m oscillation,
    loop centres 2-4 m apart (placed along a line for N > 2 drones).

    Degenerate flights: ``hover`` drifts at a constant 0-0.15 m/s, ``line`` flies a straight line
    at a constant 0.5-1.0 m/s (both after the take-off blend), ``spin`` hovers in place and turns
    its yaw at 0.6-1.2 rad/s (pure rotation). ``separation`` (m) replaces the drawn distance between
    neighbouring centres (e.g. 40 m: too far to see the tags); the last ``parked`` drones stay on the
    ground the whole flight. The draws of loops / figure8 / hover do not depend on these options."""
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; expected one of {', '.join(SCENARIOS)}")
    if yaw_mode not in YAW_MODES:
        raise ValueError(f"unknown yaw mode {yaw_mode!r}; expected one of {', '.join(YAW_MODES)}")
    names = names or [f"drone{i}" for i in range(n_agents)]
    heading = rng.uniform(0, 2 * np.pi)
    radii = rng.uniform(0.8, 1.5, n_agents)
    if scenario == "loops":
        # keep loops >= 1 m apart (no near misses spinning the facing yaw), 2-4 m spacing if possible
        for i in range(1, n_agents):
            limit = 4.0 - 1.0 - radii[i - 1]
            radii[i] = min(radii[i], max(0.8, limit))
    centres = []
    pos = np.zeros(2)
    for i in range(n_agents):
        if i:
            low = max(2.0, radii[i - 1] + radii[i] + 1.0) if scenario == "loops" else 2.0
            step = rng.uniform(low, max(low, 4.0))
            if separation is not None:
                step = float(separation)
            pos = pos + step * np.array([np.cos(heading), np.sin(heading)])
            heading += rng.uniform(-0.5, 0.5)
        centres.append(pos.copy())
    mid = np.mean(centres, axis=0)
    drones = []
    for i in range(n_agents):
        radius = float(radii[i])
        centripetal = rng.uniform(0.5, 2.0)
        if scenario == "figure8":
            radius *= 0.9
        cx, cy = centres[i] - mid
        extra: dict = {}
        if scenario == "line":
            direction = rng.uniform(0, 2 * np.pi)
            speed = rng.uniform(0.5, 1.0)
            extra["line_velocity"] = (float(speed * np.cos(direction)), float(speed * np.sin(direction)), 0.0)
        elif scenario == "spin":
            extra["spin_rate"] = float(rng.uniform(0.6, 1.2) * rng.choice([-1.0, 1.0]))
        motion = DroneMotion(
            name=names[i], scenario=scenario, centre=(float(cx), float(cy), float(rng.uniform(0.8, 1.5))),
            radius=radius, angular_rate=float(np.sqrt(centripetal / radius)),
            phase=float(rng.uniform(0, 2 * np.pi)), direction=float(rng.choice([-1.0, 1.0])),
            altitude_amplitude=0.1, altitude_rate=float(rng.uniform(0.5, 1.2)),
            drift_velocity=tuple(float(x) for x in rng.uniform(-0.15, 0.15, 3) * [1, 1, 0]),
            yaw_mode=yaw_mode, yaw0=float(rng.uniform(-np.pi, np.pi)),
            yaw_rate=float(rng.uniform(-0.1, 0.1)), t_static=t_static, t_takeoff=t_takeoff,
        )
        if "line_velocity" in extra:  # through its centre at mid-flight
            vel = np.asarray(extra["line_velocity"])
            c = np.asarray(motion.centre) - vel * (0.5 * duration)
            motion = replace(motion, drift_velocity=extra["line_velocity"], centre=tuple(float(x) for x in c))
        if "spin_rate" in extra:
            motion = replace(motion, spin_rate=extra["spin_rate"])
        if i >= n_agents - parked:
            motion = replace(motion, parked=True)
        drones.append(motion)
    return Flight(tuple(drones), gravity=gravity, duration=duration)
