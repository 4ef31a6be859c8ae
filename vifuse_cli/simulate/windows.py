"""Solver inputs built straight from the kinematic truth (no IMU, no camera): for exactness
tests and Monte Carlo benchmarks of the solvers.

Preintegrated quantities come from the exact trajectory (``Preintegrated`` in solvers/problem.py):
``C(t) = R_W_B(tA)^T R_W_B(t)``, ``gamma(t) = R_W_B(tA)^T (v(t) - v(tA) - g_W dt)``,
``beta(t) = R_W_B(tA)^T (p(t) - p(tA) - v(tA) dt - g_W dt^2 / 2)``; bearings are the true unit rays,
optionally perturbed by isotropic angular noise.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from vifuse_cli.simulate.trajectory import Flight, KinematicState
from vifuse_cli.solvers.problem import (
    CameraObservations,
    CoopWindow,
    ImuNoiseParams,
    Preintegrated,
    SingleWindow,
)

Array = NDArray[np.float64]


def perturb_bearings(bearings: Array, sigma_rad: float, rng: np.random.Generator | None) -> Array:
    """Add isotropic angular noise (``sigma_rad`` per tangent axis) to unit vectors (..., 3)."""
    b = np.asarray(bearings, dtype=float)
    if sigma_rad <= 0 or rng is None:
        return b
    helper = np.where(np.abs(b[..., :1]) < 0.9, np.array([1.0, 0, 0]), np.array([0, 1.0, 0]))
    e1 = np.cross(b, helper)
    e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
    e2 = np.cross(b, e1)
    noise = rng.normal(size=b.shape[:-1] + (2,)) * sigma_rad
    out = b + noise[..., :1] * e1 + noise[..., 1:] * e2
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def _preint(start: KinematicState, now: KinematicState, gravity: float) -> tuple[Array, Array, Array]:
    g_w = np.array([0.0, 0.0, -gravity])
    r_a = start.rotation[0]
    dt = now.times - start.times[0]
    rot = r_a.T @ now.rotation
    vel = (now.velocity - start.velocity[0] - np.outer(dt, g_w)) @ r_a
    beta = (now.position - start.position[0] - np.outer(dt, start.velocity[0])
            - 0.5 * np.outer(dt * dt, g_w)) @ r_a
    return rot, vel, beta


def preintegrated_truth(flight: Flight, agents: list[str], t_start: float, times: Array) -> Preintegrated:
    """Exact :class:`Preintegrated` for one or two agents at absolute ``times`` (s)."""
    start = flight.state(np.array([t_start]))
    now = flight.state(np.asarray(times, dtype=float))
    parts = [_preint(start[a], now[a], flight.gravity) for a in agents]
    rel = np.asarray(times, dtype=float) - t_start
    if len(parts) == 1:
        return Preintegrated(rel, *parts[0])
    return Preintegrated(rel, *parts[0], *parts[1])


def _observe(flight: Flight, observer: str, target: str, times: Array, camera_centre: Array,
             target_tags: Array, sigma_rad: float, rng: np.random.Generator | None
             ) -> tuple[Array, Array | None]:
    st = flight.state(times)
    o, t = st[observer], st[target]
    cam_w = o.position + o.rotation @ camera_centre
    if len(target_tags):
        tags_w = t.position[:, None, :] + np.einsum("nij,kj->nki", t.rotation, target_tags)
        mid_w = tags_w.mean(axis=1)
        rays_w = tags_w - cam_w[:, None, :]
        tag_b = np.einsum("nji,nkj->nki", o.rotation, rays_w)
        tag_b /= np.linalg.norm(tag_b, axis=-1, keepdims=True)
        tag_b = perturb_bearings(tag_b, sigma_rad, rng)
    else:
        mid_w, tag_b = t.position, None
    b = np.einsum("nji,nj->ni", o.rotation, mid_w - cam_w)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    return perturb_bearings(b, sigma_rad, rng), tag_b


def exact_coop_window(
    flight: Flight, observer: str, target: str, t_start: float, length: float,
    rate_1: float = 30.0, rate_2: float | None = 30.0, delay_2: float = 0.0, sigma_rad: float = 0.0,
    rng: np.random.Generator | None = None, camera_centre_1: Array | None = None,
    camera_centre_2: Array | None = None, tags_1: Array | None = None, tags_2: Array | None = None,
    at: str = "end", window_id: int = 0, sync_tolerance: float = 1e-6,
    noise: ImuNoiseParams | None = None,
) -> CoopWindow:
    """A :class:`CoopWindow` with exact preintegration and true (optionally noisy) bearings.

    ``tags_1`` / ``tags_2`` are the tag centres in B1 / B2 (lever arms); with none given the bearings
    point at the body origins. ``rate_2=None`` gives a one-camera window (only B1 sees B2).
    """
    c1 = np.zeros(3) if camera_centre_1 is None else np.asarray(camera_centre_1, float)
    c2 = np.zeros(3) if camera_centre_2 is None else np.asarray(camera_centre_2, float)
    s1 = np.zeros((0, 3)) if tags_1 is None else np.asarray(tags_1, float).reshape(-1, 3)
    s2 = np.zeros((0, 3)) if tags_2 is None else np.asarray(tags_2, float).reshape(-1, 3)
    pair = [observer, target]
    t1 = t_start + np.arange(0.0, length + 1e-9, 1.0 / rate_1)
    b1, tb1 = _observe(flight, observer, target, t1, c1, s2, sigma_rad, rng)
    sig = max(sigma_rad, 0.0)
    cam1 = CameraObservations(preintegrated_truth(flight, pair, t_start, t1), b1, np.full(len(t1), sig),
                              tb1, c1, s2)
    cam2 = None
    sync = np.zeros((0, 2), dtype=np.int64)
    if rate_2 is not None:
        t2 = t_start + delay_2 + np.arange(0.0, length - delay_2 + 1e-9, 1.0 / rate_2)
        b2, tb2 = _observe(flight, target, observer, t2, c2, s1, sigma_rad, rng)
        cam2 = CameraObservations(preintegrated_truth(flight, pair, t_start, t2), b2,
                                  np.full(len(t2), sig), tb2, c2, s1)
        diff = np.abs(t1[:, None] - t2[None, :])
        i, j = np.nonzero(diff <= sync_tolerance)
        sync = np.stack([i, j], axis=1).astype(np.int64)
    t_ref = t_start + (length if at == "end" else 0.0)
    ref = preintegrated_truth(flight, pair, t_start, np.array([t_ref]))
    nz = noise or ImuNoiseParams()
    return CoopWindow(window_id, observer, target, round(t_start * 1e9), round(t_ref * 1e9), flight.gravity,
                      cam1, cam2, sync, ref, nz, nz)


def coop_truth(flight: Flight, observer: str, target: str, t: float) -> tuple[Array, Array, Array]:
    """(P, V, R_B1_B2) at time ``t``: P = R_B1_W (p2 - p1), V = R_B1_W (v2 - v1)."""
    st = flight.state(np.array([t]))
    a, b = st[observer], st[target]
    r1 = a.rotation[0]
    return (r1.T @ (b.position[0] - a.position[0]), r1.T @ (b.velocity[0] - a.velocity[0]),
            r1.T @ b.rotation[0])


def exact_single_window(
    flight: Flight, agent: str, landmarks_w: Array, t_start: float, length: float, rate: float = 30.0,
    sigma_rad: float = 0.0, rng: np.random.Generator | None = None, camera_centre: Array | None = None,
    at: str = "end", window_id: int = 0, noise: ImuNoiseParams | None = None,
) -> SingleWindow:
    """A :class:`SingleWindow` seeing every landmark in every image (no visibility model)."""
    c = np.zeros(3) if camera_centre is None else np.asarray(camera_centre, float)
    lm = np.asarray(landmarks_w, float).reshape(-1, 3)
    t_img = t_start + np.arange(0.0, length + 1e-9, 1.0 / rate)
    st = flight.state(t_img)[agent]
    cam_w = st.position + st.rotation @ c
    rays = np.einsum("nji,nkj->nki", st.rotation, lm[None, :, :] - cam_w[:, None, :])
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    rays = perturb_bearings(rays, sigma_rad, rng)
    n, k = rays.shape[:2]
    times = np.repeat(t_img, k)
    t_ref = t_start + (length if at == "end" else 0.0)
    return SingleWindow(
        window_id, agent, round(t_start * 1e9), round(t_ref * 1e9), flight.gravity,
        tuple(str(i) for i in range(k)), np.tile(np.arange(k), n).astype(np.int64), rays.reshape(-1, 3),
        np.full(n * k, max(sigma_rad, 0.0)), preintegrated_truth(flight, [agent], t_start, times),
        preintegrated_truth(flight, [agent], t_start, np.array([t_ref])), c, noise or ImuNoiseParams(),
    )


def single_truth(flight: Flight, agent: str, landmarks_w: Array, t: float) -> tuple[Array, Array, Array]:
    """(features in B (K,3), V in B, chi in B) at time ``t``."""
    st = flight.state(np.array([t]))[agent]
    r = st.rotation[0]
    g_w = np.array([0.0, 0.0, -flight.gravity])
    return (np.asarray(landmarks_w) - st.position[0]) @ r, r.T @ st.velocity[0], r.T @ g_w
