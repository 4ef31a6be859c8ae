"""What a solver gets for one window, and the kinematics every method shares (no I/O).

Notation (DESIGN.md, "The cooperative equations"): the window starts at ``tA``; ``N_i`` is the
frame of body ``B_i`` at ``tA``. Preintegrated quantities, all expressed in ``N_i``:

- ``rot_i(t)  = C_i(t) = R_Ni_Bi(t)``                       (gyro only, ``C_i(tA) = I``)
- ``vel_i(t)  = gamma_i(t) = integral_tA^t C_i f_i``        (single integral of specific force)
- ``beta_i(t) = integral_tA^t gamma_i``                     (double integral)

Cooperative (``B1`` observes ``B2``), with ``xi(t) = R_N1_W (p2 - p1)`` and ``R_A = R_B1_B2(tA)``::

    xi(t)   = xi_A + eta_A t + R_A beta_2(t) - beta_1(t)          (t relative to tA)
    P(t)    = C_1(t)^T xi(t),    V(t) = C_1(t)^T (eta_A + R_A gamma_2(t) - gamma_1(t)),
    R(t)    = C_1(t)^T R_A C_2(t)

A camera-1 ray to tag k (offset s_k in B2) from camera centre c_1 (in B1) is parallel, in N1, to
``xi(t) + R_A C_2(t) s_k - C_1(t) c_1``; a camera-2 ray to tag k of B1 (offset s_k in B1) from
c_2 (in B2), rotated into N1 by ``R_A``, is parallel to ``-xi(t) + C_1(t) s_k - R_A C_2(t) c_2``.
The midpoint bearings (``bearings``) point at the target's body origin when lever arms are zero.

Single agent, features F_k in ``N`` (the body frame at tA), ``V_A`` and ``chi_A = R_N_W g_W``::

    lambda C(t) b = F_k - V_A t - chi_A t^2/2 - beta(t) - C(t) c       (c = camera centre in B)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


@dataclass(frozen=True)
class ImuNoiseParams:
    """Continuous-time IMU noise (Kalibr units) of one agent, for weighting and bounds."""

    gyro_noise_density: float = 1.7e-4
    gyro_random_walk: float = 2.0e-5
    accel_noise_density: float = 2.0e-3
    accel_random_walk: float = 3.0e-3
    rate_hz: float = 200.0


@dataclass(frozen=True)
class Preintegrated:
    """Preintegrated quantities of both agents at a set of times (relative to tA, seconds).

    ``rot_1``/``rot_2`` (n, 3, 3), ``vel_*``/``beta_*`` (n, 3). For a single agent only the ``_1``
    fields are used and the ``_2`` ones may be None.

    Optional bias Jacobians (single agent; None when the preintegrator does not provide them):
    ``rot_int_1(t) = H(t) = integral_tA^t C_1`` and ``rot_dint_1(t) = G(t) = integral_tA^t H``
    (n, 3, 3). A constant accelerometer bias ``b_a`` adds ``H b_a`` to ``vel_1`` and ``G b_a`` to
    ``beta_1``; a gyro bias ``b_g`` rotates ``C_1`` by ``-H b_g`` to first order (left, in N).
    """

    times: Array
    rot_1: Array
    vel_1: Array
    beta_1: Array
    rot_2: Array | None = None
    vel_2: Array | None = None
    beta_2: Array | None = None
    rot_int_1: Array | None = None
    rot_dint_1: Array | None = None


@dataclass(frozen=True)
class CameraObservations:
    """One camera's bearings in a window.

    ``bearings`` (n, 3): unit vectors in the *observing* body frame (B1 for camera 1, B2 for camera 2)
    toward the other drone (midpoint of its tags). ``tag_bearings`` (n, K, 3): per-tag unit rays in the
    observing body frame, NaN where a tag was not found; the tag-to-ray assignment is not known
    (a solver modelling lever arms resolves it). ``camera_centre`` (3,): optical centre in the observing
    body frame. ``target_tags`` (K, 3): tag centres in the observed body frame.
    ``imu`` holds both agents' preintegrated quantities at each bearing time.
    """

    imu: Preintegrated
    bearings: Array
    sigma_rad: Array
    tag_bearings: Array | None = None
    camera_centre: Array = field(default_factory=lambda: np.zeros(3))
    target_tags: Array = field(default_factory=lambda: np.zeros((0, 3)))

    @property
    def times(self) -> Array:
        return self.imu.times

    def __len__(self) -> int:
        return int(self.bearings.shape[0])


@dataclass(frozen=True)
class CoopWindow:
    """Everything a cooperative solver needs for one window and one ordered pair (B1 observes B2).

    ``sync_pairs`` (m, 2): index pairs (i into cam1, j into cam2) taken as simultaneous.
    ``reference`` holds the preintegrated quantities at the single time ``t_ref`` (relative to tA)
    at which the solution is reported.
    """

    window_id: int
    observer: str
    target: str
    t_start_ns: int
    t_ref_ns: int
    gravity: float
    cam1: CameraObservations
    cam2: CameraObservations | None
    sync_pairs: NDArray[np.int64]
    reference: Preintegrated
    noise_1: ImuNoiseParams = field(default_factory=ImuNoiseParams)
    noise_2: ImuNoiseParams = field(default_factory=ImuNoiseParams)
    status: str = "ok"  # windows.parquet status: ok, too_few_bearings, no_excitation, collinear, ...
    diagnostics: dict = field(default_factory=dict)  # windows.parquet diagnostics (status_detail, ...)


@dataclass(frozen=True)
class SingleWindow:
    """One agent, one window: bearings to static features (landmark tracks).

    ``feature_index`` (n,): which feature each bearing sees, 0..K-1 into ``feature_ids``.
    ``imu`` holds the agent's preintegrated quantities at each bearing time (``_1`` fields).
    """

    window_id: int
    agent: str
    t_start_ns: int
    t_ref_ns: int
    gravity: float
    feature_ids: tuple[str, ...]
    feature_index: NDArray[np.int64]
    bearings: Array
    sigma_rad: Array
    imu: Preintegrated
    reference: Preintegrated
    camera_centre: Array = field(default_factory=lambda: np.zeros(3))
    noise: ImuNoiseParams = field(default_factory=ImuNoiseParams)
    status: str = "ok"  # windows.parquet status: ok, too_few_bearings, no_excitation, no_parallax, ...
    diagnostics: dict = field(default_factory=dict)  # windows.parquet diagnostics (status_detail, ...)


@dataclass
class Solution:
    """A solver's answer for one window and method, at the window's ``t_ref``.

    Cooperative: ``position`` = P, ``velocity`` = V (in B1), ``rotation`` = R_B1_B2.
    Single: ``velocity`` = V in B, ``gravity`` = chi in B, ``features`` (K, 3) in B,
    ``accel_bias`` when estimated. ``status`` is "ok" or a reason with the number behind it.
    ``covariance`` is over (P, V, rotation vector) for coop; the order used is documented per method.
    """

    status: str = "ok"
    position: Array | None = None
    velocity: Array | None = None
    rotation: Array | None = None
    gravity: Array | None = None
    features: Array | None = None
    accel_bias: Array | None = None
    gyro_bias: Array | None = None
    candidate_costs: list[float] = field(default_factory=list)
    residual_rms_rad: float | None = None
    covariance: Array | None = None
    condition_number: float | None = None
    extra: dict = field(default_factory=dict)


def relative_xi(imu: Preintegrated, xi_a: Array, eta_a: Array, rot_a: Array) -> Array:
    """``xi(t) = xi_A + eta_A t + R_A beta_2(t) - beta_1(t)`` at every time of ``imu``; (n, 3)."""
    assert imu.beta_2 is not None
    return xi_a + np.outer(imu.times, eta_a) + imu.beta_2 @ rot_a.T - imu.beta_1


def coop_state_at_reference(reference: Preintegrated, xi_a: Array, eta_a: Array,
                            rot_a: Array) -> tuple[Array, Array, Array]:
    """(P, V, R_B1_B2) at ``reference.times[0]`` from the window-start unknowns."""
    assert reference.rot_2 is not None and reference.vel_2 is not None and reference.beta_2 is not None
    c1, c2 = reference.rot_1[0], reference.rot_2[0]
    t = float(reference.times[0])
    xi = xi_a + eta_a * t + rot_a @ reference.beta_2[0] - reference.beta_1[0]
    eta = eta_a + rot_a @ reference.vel_2[0] - reference.vel_1[0]
    return c1.T @ xi, c1.T @ eta, c1.T @ rot_a @ c2


def single_state_at_reference(reference: Preintegrated, features_a: Array, velocity_a: Array,
                              gravity_a: Array) -> tuple[Array, Array, Array]:
    """(features (K,3), V, chi) in B at ``reference.times[0]`` from the window-start unknowns in N."""
    c = reference.rot_1[0]
    t = float(reference.times[0])
    displacement = velocity_a * t + 0.5 * gravity_a * t * t + reference.beta_1[0]
    velocity = velocity_a + gravity_a * t + reference.vel_1[0]
    return (features_a - displacement) @ c, c.T @ velocity, c.T @ gravity_a
