"""Synthetic motion capture from a simulated flight (for tests and benchmarks of the evaluation).

A mocap system reports the pose of a rigid body M (markers), not of the IMU frame B: with
``T_B_M`` (pose of M in B), ``T_W_M = T_W_B T_B_M``. Noise is white: isotropic position noise in W and a
rotation-vector perturbation on the right of ``R_W_M``.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike

from vifuse_cli.geometry import matrix_to_quat, so3_exp
from vifuse_cli.simulate.trajectory import Flight


def synthetic_mocap(flight: Flight, t_b_m: dict[str, ArrayLike] | ArrayLike, rate_hz: float = 120.0,
                    sigma_position: float = 0.0, sigma_rotation_rad: float = 0.0,
                    rng: np.random.Generator | None = None, t_start: float = 0.0,
                    t_end: float | None = None) -> pd.DataFrame:
    """A ``mocap`` table (schemas/mocap.schema.json) for every drone of ``flight``.

    ``t_b_m``: one 4x4 ``T_B_M`` for all agents or a dict per agent name. Times are
    ``t_start + k / rate_hz`` in int64 nanoseconds.
    """
    rng = rng or np.random.default_rng(0)
    t_end = flight.duration if t_end is None else t_end
    t_ns = np.round(np.arange(t_start, t_end, 1.0 / rate_hz) * 1e9).astype(np.int64)
    t = t_ns.astype(float) * 1e-9
    states = flight.state(t)
    frames = []
    for name, st in states.items():
        tbm = np.asarray(t_b_m[name] if isinstance(t_b_m, dict) else t_b_m, dtype=float)
        r_w_m = st.rotation @ tbm[:3, :3]
        p_w_m = st.position + st.rotation @ tbm[:3, 3]
        if sigma_rotation_rad > 0:
            r_w_m = r_w_m @ so3_exp(rng.normal(size=(len(t), 3)) * sigma_rotation_rad)
        if sigma_position > 0:
            p_w_m = p_w_m + rng.normal(size=(len(t), 3)) * sigma_position
        q = matrix_to_quat(r_w_m)
        frames.append(pd.DataFrame({
            "agent": name, "t_ns": t_ns, "px": p_w_m[:, 0], "py": p_w_m[:, 1], "pz": p_w_m[:, 2],
            "qx": q[:, 0], "qy": q[:, 1], "qz": q[:, 2], "qw": q[:, 3], "log_t_ns": t_ns,
        }))
    return pd.concat(frames, ignore_index=True)
