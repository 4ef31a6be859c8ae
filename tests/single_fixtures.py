"""Shared helpers of the single-agent solver tests."""

from __future__ import annotations

from dataclasses import replace

import numpy as np


def drop_bearings(window, rng, fraction):
    """The window without a random ``fraction`` of its bearings (features keep >= 3): features then have different
    numbers of bearings, the lean core's padded (non-dense) layout."""
    keep = rng.random(len(window.bearings)) >= fraction
    for k in range(len(window.feature_ids)):
        rows = np.flatnonzero(window.feature_index == k)
        keep[rows[:3]] = True
    imu = window.imu
    sub = {f: (getattr(imu, f)[keep] if getattr(imu, f) is not None else None)
           for f in ("times", "rot_1", "vel_1", "beta_1", "rot_int_1", "rot_dint_1")}
    return replace(window, bearings=window.bearings[keep], sigma_rad=window.sigma_rad[keep],
                   feature_index=window.feature_index[keep], imu=replace(imu, **sub))


IMU_FIELDS = ("times", "rot_1", "vel_1", "beta_1", "rot_int_1", "rot_dint_1")


def select_bearings(window, keep, feature_index=None):
    """The window with the bearings where ``keep`` (bool per bearing) only, their ``feature_index`` replaced by
    ``feature_index`` (per kept bearing) when given; the feature ids stay."""
    imu = window.imu
    sub = {f: (getattr(imu, f)[keep] if getattr(imu, f) is not None else None) for f in IMU_FIELDS}
    index = window.feature_index[keep] if feature_index is None else np.asarray(feature_index, dtype=np.int64)
    return replace(window, bearings=window.bearings[keep], sigma_rad=window.sigma_rad[keep], feature_index=index,
                   imu=replace(imu, **sub))


def switched_track(window, k_from, k_to, t_switch):
    """An identity switch: feature ``k_from``'s track continues on feature ``k_to``'s landmark from ``t_switch``
    (s from the window start) on; ``k_to``'s own bearings are removed (its id stays, without bearings), so every
    bearing left belongs to one track and the switched one sees two landmarks."""
    t, index = window.imu.times, window.feature_index
    keep = ~((index == k_from) & (t >= t_switch)) & ~((index == k_to) & (t < t_switch))
    relabelled = np.where((index == k_to) & (t >= t_switch), k_from, index)
    return select_bearings(window, keep, relabelled[keep])


def with_random_walk_track(window, rng, step_rad, feature_id="spurious"):
    """The window plus one spurious track: one bearing per image, a random walk on the unit sphere (steps of
    ``step_rad`` per axis and image) from a random direction in front of the camera, at the window's sigma."""
    t = window.imu.times
    _, first = np.unique(t, return_index=True)
    n = len(first)
    start = np.array([1.0, 0.0, 0.0]) + rng.normal(0.0, 0.3, 3)
    steps = rng.normal(0.0, step_rad, (n, 3))
    steps[0] = 0.0
    walk = start / np.linalg.norm(start) + np.cumsum(steps, axis=0)
    walk /= np.linalg.norm(walk, axis=1, keepdims=True)
    imu = window.imu
    add = {f: (np.concatenate([getattr(imu, f), getattr(imu, f)[first]]) if getattr(imu, f) is not None else None)
           for f in IMU_FIELDS}
    k = len(window.feature_ids)
    return replace(window, feature_ids=(*window.feature_ids, feature_id),
                   feature_index=np.concatenate([window.feature_index, np.full(n, k, dtype=np.int64)]),
                   bearings=np.concatenate([window.bearings, walk]),
                   sigma_rad=np.concatenate([window.sigma_rad, window.sigma_rad[first]]), imu=replace(imu, **add))


def moving_point_tracks(window, flight, observer, target, offsets_b, sigma_rad, rng):
    """The window's bearings replaced by tracks of points fixed on another drone (``target``, at ``offsets_b`` in
    its body frame: its red tags, which a landmark detector may take for static tags), one bearing per point and
    image with ``sigma_rad`` noise: tracks that no static landmark explains."""
    from vifuse_cli.simulate.windows import perturb_bearings

    t_rel = np.unique(window.imu.times)
    t_abs = window.t_start_ns * 1e-9 + t_rel
    me, other = flight.state(t_abs)[observer], flight.state(t_abs)[target]
    cam = me.position + me.rotation @ np.asarray(window.camera_centre, float)
    points = other.position[:, None, :] + np.einsum("nij,kj->nki", other.rotation, np.asarray(offsets_b, float))
    rays = np.einsum("nji,nkj->nki", me.rotation, points - cam[:, None, :])
    rays = perturb_bearings(rays / np.linalg.norm(rays, axis=-1, keepdims=True), sigma_rad, rng)
    k = len(offsets_b)
    _, first = np.unique(window.imu.times, return_index=True)
    rows = np.repeat(first, k)
    imu = window.imu
    sub = {f: (getattr(imu, f)[rows] if getattr(imu, f) is not None else None) for f in IMU_FIELDS}
    return replace(window, feature_ids=tuple(f"moving{i}" for i in range(k)),
                   feature_index=np.tile(np.arange(k), len(t_rel)).astype(np.int64), bearings=rays.reshape(-1, 3),
                   sigma_rad=np.full(len(rows), sigma_rad), imu=replace(imu, **sub))
