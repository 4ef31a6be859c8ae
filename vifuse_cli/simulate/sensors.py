"""The simulated lab: camera calibrations, mocap rigid bodies, sensor clocks, static landmarks.

Everything here is drawn once per simulation from the seeded generator, so a seed fixes the
whole setup. Conventions (DESIGN.md): ``T_A_B`` maps B coordinates to A; Kalibr's ``T_cam_imu``
is ``T_C_B``; ``timeshift_cam_imu`` is Kalibr's (``t_imu = t_cam + shift``).

Clocks. Each sensor samples the scene at *true* times ``t`` (the mocap/world clock, which starts
at :data:`EPOCH_NS`). Agent ``i``'s IMU stamps a sample ``t + offset_i``; its camera stamps a
frame ``t + offset_i - timeshift_i`` (so that adding Kalibr's shift gives the IMU clock back);
the mocap stamps ``t``. The recorder (one computer on the world clock) receives each message a
small fixed latency after ``t`` (MCAP ``log_time``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vifuse_cli.geometry import matrix_to_quat, so3_exp, transform
from vifuse_cli.io.rig import CameraCalibration
from vifuse_cli.simulate.options import DISTORTION_MODELS
from vifuse_cli.simulate.trajectory import KinematicState

Array = NDArray[np.float64]

EPOCH_NS = 1_700_000_000_000_000_000  # true time 0 of every simulation (UNIX ns, 2023-11-14)
NS = 1_000_000_000

#: Camera looks along body +x: optical z = B x, optical x = -B y, optical y = -B z.
R_C_B_FORWARD = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
CAMERA_CENTRE_B = np.array([0.05, 0.0, 0.01])  # m, optical centre ~5 cm ahead of the IMU
TAGS_B = np.array([[0.0, 0.10, 0.0], [0.0, -0.10, 0.0]])  # two tags either side of the body origin
TAG_DIAMETER = 0.04  # m
LANDMARK_DIAMETER = 0.08  # m, static floor / wall tags
BODY_SIZE = 0.12  # m, side of the rendered square central body (tags stick out at +-0.10 m)

# recorder receive latencies (s) after the true measurement time
LATENCY_IMU = 0.0008
LATENCY_CAMERA = 0.012
LATENCY_MOCAP = 0.004

MOCAP_POSITION_SIGMA = 3e-4  # m per axis (sub-millimetre)
MOCAP_ROTATION_SIGMA = 1e-3  # rad per axis (0.06 deg)



def sample_times_ns(rate_hz: float, duration: float, phase_ns: int = 0) -> NDArray[np.int64]:
    """True sample times (ns since :data:`EPOCH_NS`) on a fixed integer period, within [0, duration)."""
    period = int(round(NS / rate_hz))
    n = int(np.floor((duration * NS - phase_ns - 1) / period)) + 1
    return phase_ns + period * np.arange(max(n, 0), dtype=np.int64)


def camera_calibration(rng: np.random.Generator, distortion_model: str = "radtan",
                       width: int = 640, height: int = 480, focal: float = 450.0,
                       timeshift_cam_imu: float = 0.0) -> CameraCalibration:
    """A pinhole camera looking along body +x with small random principal-point offset and distortion."""
    if distortion_model not in DISTORTION_MODELS:
        raise ValueError(f"unknown distortion model {distortion_model!r}")
    pu = width / 2.0 + float(rng.uniform(-3.0, 3.0))
    pv = height / 2.0 + float(rng.uniform(-3.0, 3.0))
    if distortion_model == "radtan":
        coeffs = (float(rng.uniform(-0.06, -0.02)), float(rng.uniform(0.0, 0.02)),
                  float(rng.uniform(-5e-4, 5e-4)), float(rng.uniform(-5e-4, 5e-4)))
    elif distortion_model == "equidistant":
        coeffs = tuple(float(x) for x in rng.uniform(-0.01, 0.01, 4))
    else:
        coeffs = ()
    t_c_b = transform(R_C_B_FORWARD, -R_C_B_FORWARD @ CAMERA_CENTRE_B)
    return CameraCalibration(intrinsics=(focal, focal, round(pu, 3), round(pv, 3)),
                             distortion_model=distortion_model,
                             distortion=tuple(round(c, 6) for c in coeffs),
                             resolution=(width, height), T_cam_imu=t_c_b,
                             timeshift_cam_imu=float(timeshift_cam_imu))


def mocap_offset(rng: np.random.Generator) -> Array:
    """``T_B_M``: the mocap rigid body a few cm above the IMU, turned by a few degrees."""
    rotation = so3_exp(np.round(rng.normal(0.0, 0.05, 3), 4))
    translation = np.round([rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), rng.uniform(0.03, 0.06)], 4)
    return transform(rotation, translation)


@dataclass
class MocapPoses:
    """Mocap samples of one rigid body M: true times, measured ``T_W_M`` as position + quaternion."""

    t_ns: NDArray[np.int64]  # true = stamped time (the mocap clock is the world clock)
    position: Array  # (N, 3)
    quaternion_xyzw: Array  # (N, 4)


def mocap_poses(state: KinematicState, t_ns: NDArray[np.int64], t_b_m: Array,
                rng: np.random.Generator | None, noise_free: bool = False) -> MocapPoses:
    """``T_W_M = T_W_B T_B_M`` at the state's times, with small isotropic pose noise."""
    r_w_m = state.rotation @ t_b_m[:3, :3]
    p_w_m = state.position + state.rotation @ t_b_m[:3, 3]
    if not noise_free and rng is not None:
        n = len(t_ns)
        p_w_m = p_w_m + rng.normal(0.0, MOCAP_POSITION_SIGMA, (n, 3))
        r_w_m = r_w_m @ so3_exp(rng.normal(0.0, MOCAP_ROTATION_SIGMA, (n, 3)))
    return MocapPoses(np.asarray(t_ns, dtype=np.int64), p_w_m, matrix_to_quat(r_w_m))


@dataclass
class Room:
    """An axis-aligned room centred on the origin: floor z = 0, walls at +-half_x / +-half_y."""

    half_x: float = 3.0
    half_y: float = 3.0
    height: float = 3.0


def room_around(positions: list[Array], margin: float = 0.6) -> Room:
    """A 6 x 6 x 3 m room, enlarged if a drone would fly closer than ``margin`` to a wall."""
    xy = np.concatenate([np.abs(p[:, :2]) for p in positions])
    hx = max(3.0, float(xy[:, 0].max()) + margin)
    hy = max(3.0, float(xy[:, 1].max()) + margin)
    return Room(round(hx, 2), round(hy, 2), 3.0)


def _candidates(room: Room, rng: np.random.Generator, n: int) -> Array:
    """Random points on the floor and the four walls (kept off corners and the ceiling)."""
    pts = []
    surfaces = rng.integers(0, 5, n)
    for s in surfaces:
        if s == 0:  # floor
            pts.append([rng.uniform(-room.half_x + 0.3, room.half_x - 0.3),
                        rng.uniform(-room.half_y + 0.3, room.half_y - 0.3), 0.0])
        else:
            z = rng.uniform(0.3, room.height - 0.5)
            sign = 1.0 if s % 2 else -1.0
            if s <= 2:
                pts.append([sign * room.half_x, rng.uniform(-room.half_y + 0.3, room.half_y - 0.3), z])
            else:
                pts.append([rng.uniform(-room.half_x + 0.3, room.half_x - 0.3), sign * room.half_y, z])
    return np.round(np.asarray(pts, dtype=float), 3)


def visible_fraction(points_w: Array, cameras: list[tuple[Array, Array]], calib: CameraCalibration,
                     margin_px: float = 20.0) -> Array:
    """Fraction of camera poses (``R_W_C`` (N,3,3), ``p_W_C`` (N,3)) that see each point inside the
    image (pinhole, distortion ignored, ``margin_px`` from the border, 0.3 m or more in front)."""
    fu, fv, pu, pv = calib.intrinsics
    w, h = calib.resolution
    seen = np.zeros(len(points_w))
    total = 0
    for r_w_c, p_w_c in cameras:
        rel = points_w[None, :, :] - p_w_c[:, None, :]
        pc = np.einsum("nji,nkj->nki", r_w_c, rel)
        z = pc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = fu * pc[..., 0] / z + pu
            v = fv * pc[..., 1] / z + pv
        ok = (z > 0.3) & (u > margin_px) & (u < w - margin_px) & (v > margin_px) & (v < h - margin_px)
        seen += ok.sum(axis=0)
        total += r_w_c.shape[0]
    return seen / max(total, 1)


def place_landmarks(n: int, room: Room, cameras: list[tuple[Array, Array]], calib: CameraCalibration,
                    rng: np.random.Generator, min_spacing: float = 1.5) -> Array:
    """``n`` static tags on the floor and the walls where the cameras look.

    Tag ``k`` goes to camera ``k mod C`` (so every camera gets its share), alternately on the floor
    and on a wall, at the candidate spot that camera sees in the most frames, at least
    ``min_spacing`` from the tags already placed. (Spots seen by both cameras of two drones facing
    each other are rare, and never while they sit on the floor.)
    """
    if n <= 0:
        return np.zeros((0, 3))
    cand = _candidates(room, rng, 600)
    scores = [visible_fraction(cand, [cam], calib) for cam in cameras]
    on_floor = cand[:, 2] == 0.0
    chosen: list[Array] = []
    for k in range(n):
        camera = k % len(cameras)
        want_floor = (k // len(cameras)) % 2 == 0
        order = np.argsort(-scores[camera], kind="stable")
        pick = None
        for any_surface in (False, True):
            for i in order:
                if (any_surface or on_floor[i] == want_floor) and all(
                        np.linalg.norm(cand[i] - c) >= min_spacing for c in chosen):
                    pick = i
                    break
            if pick is not None:
                break
        if pick is None:
            break
        chosen.append(cand[pick])
    return np.asarray(chosen, dtype=float).reshape(-1, 3)


@dataclass
class AgentSetup:
    """Everything fixed about one simulated agent."""

    name: str
    calibration: CameraCalibration
    T_B_M: Array
    clock_offset: float  # s, the agent's clocks read true time + offset
    imu_phase_ns: int
    camera_phase_ns: int
