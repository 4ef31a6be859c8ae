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
