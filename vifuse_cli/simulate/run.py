"""``vifuse simulate``: put the pieces together and write one simulated recording atomically."""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from vifuse_cli.errors import OutputError, UsageError
from vifuse_cli.geometry import invert_transform, matrix_to_quat
from vifuse_cli.io.rig import ImuNoise, RigError, load_kalibr_imu
from vifuse_cli.io.store import atomic_path, write_table
from vifuse_cli.log import Progress, logger
from vifuse_cli.simulate import files, recorder
from vifuse_cli.simulate.imu_model import ImuSamples, simulate_imu
from vifuse_cli.simulate.options import (
    AGENT_NAMES,
    FORMATS,
    MARKER_FILE,
    VARIANT_FIELDS,
    SimulationOptions,
    _per_agent,
    check_arguments,
)
from vifuse_cli.simulate.sensors import (
    BODY_SIZE,
    EPOCH_NS,
    LANDMARK_DIAMETER,
    LATENCY_CAMERA,
    LATENCY_IMU,
    LATENCY_MOCAP,
    NS,
    TAG_DIAMETER,
    TAGS_B,
    AgentSetup,
    camera_calibration,
    mocap_offset,
    mocap_poses,
    place_landmarks,
    room_around,
    sample_times_ns,
)
from vifuse_cli.simulate.trajectory import Flight, KinematicState, random_flight
from vifuse_cli.simulate.vibration import (
    jittered_stamps_ns,
    motor_envelope,
    propeller_vibration,
    real_turn_on_biases,
)

# independent random streams (so e.g. turning frames off does not change the IMU noise)
(_STREAM_FLIGHT, _STREAM_SETUP, _STREAM_IMU, _STREAM_MOCAP, _STREAM_FRAMES, _STREAM_LANDMARKS,
 _STREAM_BEARINGS, _STREAM_TURN_ON, _STREAM_VIBRATION, _STREAM_JITTER) = range(10)


def _rng(seed: int, *stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, *stream]))


def _imu_noise(options: SimulationOptions) -> ImuNoise:
    if options.imu_yaml is None:
        return ImuNoise(update_rate=options.imu_rate, source=None)
    try:
        noise = load_kalibr_imu(Path(options.imu_yaml))
    except RigError as exc:
        raise UsageError(f"--imu-yaml: {exc}") from exc
    return replace(noise, update_rate=options.imu_rate, source=None)


def _camera_poses(state: KinematicState, t_c_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``R_W_C``, ``p_W_C`` of a camera with extrinsics ``T_C_B`` on a drone in ``state``."""
    t_b_c = invert_transform(t_c_b)
    r_w_c = state.rotation @ t_b_c[:3, :3]
    p_w_c = state.position + state.rotation @ t_b_c[:3, 3]
    return r_w_c, p_w_c


@dataclass
class _Plan:
    flight: Flight
    setups: list[AgentSetup]
    noise: ImuNoise
    imu_t: list[np.ndarray]  # true times ns since EPOCH
    cam_t: list[np.ndarray]
    mocap_t: np.ndarray
    landmarks_w: np.ndarray
    room: Any


def _plan(scenario: str, n_agents: int, duration: float, seed: int, options: SimulationOptions) -> _Plan:
    names = list(AGENT_NAMES[:n_agents])
    flight = random_flight(_rng(seed, _STREAM_FLIGHT), scenario=scenario, n_agents=n_agents,
                           duration=duration, yaw_mode=options.yaw, t_static=options.t_static, names=names,
                           separation=options.separation, parked=options.parked)
    setup_rng = _rng(seed, _STREAM_SETUP)
    offsets = _per_agent(options.clock_offsets, n_agents, "--clock-offsets")
    shifts = _per_agent(options.timeshifts, n_agents, "--timeshift")
    delays = _per_agent(options.camera_delays, n_agents, "--camera-delays")
    imu_period = int(round(NS / options.imu_rate))
    cam_period = int(round(NS / options.camera_rate))
    setups = []
    for i, name in enumerate(names):
        calib = camera_calibration(setup_rng, options.distortion, options.width, options.height,
                                   options.focal, shifts[i])
        t_b_m = mocap_offset(setup_rng)
        imu_phase = int(setup_rng.integers(0, imu_period))
        cam_phase = int(setup_rng.integers(0, cam_period))
        setups.append(AgentSetup(name, calib, t_b_m, offsets[i], imu_phase, cam_phase))
    if options.synced_cameras:  # one trigger for every camera (the first agent's phase), plus its delay
        trigger = setups[0].camera_phase_ns
        for i, s in enumerate(setups):
            s.camera_phase_ns = (trigger + int(round(delays[i] * NS))) % cam_period
    else:
        for i, s in enumerate(setups):
            s.camera_phase_ns = (s.camera_phase_ns + int(round(delays[i] * NS))) % cam_period
    imu_t = [sample_times_ns(options.imu_rate, duration, s.imu_phase_ns) for s in setups]
    cam_t = [sample_times_ns(options.camera_rate, duration, s.camera_phase_ns) for s in setups]
    mocap_t = sample_times_ns(options.mocap_rate, duration, 0)
    # a room around the flight and landmarks where the cameras look
    coarse = np.arange(0.0, duration, 0.05)
    states = flight.state(coarse)
    room = room_around([s.position for s in states.values()])
    cameras = [_camera_poses(states[s.name], s.calibration.T_cam_imu) for s in setups]
    landmarks = place_landmarks(options.landmarks, room, cameras, setups[0].calibration,
                                _rng(seed, _STREAM_LANDMARKS))
    return _Plan(flight, setups, _imu_noise(options), imu_t, cam_t, mocap_t, landmarks, room)


def _truth_table(name: str, t_ns: np.ndarray, state: KinematicState, imu: ImuSamples) -> pa.Table:
    q = matrix_to_quat(state.rotation)
    cols: dict[str, Any] = {"agent": [name] * len(t_ns), "t_ns": EPOCH_NS + t_ns}
    for k, axis in enumerate("xyz"):
        cols[f"p{axis}"] = state.position[:, k]
    for k, axis in enumerate("xyz"):
        cols[f"v{axis}"] = state.velocity[:, k]
    for k, axis in enumerate("xyz"):
        cols[f"a{axis}"] = state.acceleration[:, k]
    for k, axis in enumerate("xyzw"):
        cols[f"q{axis}"] = q[:, k]
    for k, axis in enumerate("xyz"):
        cols[f"w{axis}"] = state.omega_b[:, k]
    for k, axis in enumerate("xyz"):
        cols[f"bg{axis}"] = imu.gyro_bias[:, k]
    for k, axis in enumerate("xyz"):
        cols[f"ba{axis}"] = imu.accel_bias[:, k]
    return pa.table(cols)


def _encode(image: np.ndarray, fmt: str, quality: int) -> bytes:
    import cv2

    if fmt == "mcap":
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality), cv2.IMWRITE_JPEG_OPTIMIZE, 1])
    else:
        ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:  # pragma: no cover - OpenCV always encodes a uint8 BGR image
        raise RuntimeError("image encoding failed")
    return buf.tobytes()


class _Frames:
    """Render agent ``i``'s frame ``j`` on demand: the scene at the frame's true time (the middle
    of the exposure). Motion blur, when asked for, is a linear kernel along the image motion of the
    point 3 m ahead of the camera during the exposure."""

    def __init__(self, plan: _Plan, options: SimulationOptions, seed: int):
        self.plan, self.options = plan, options
        from vifuse_cli.simulate import render

        self.render = render
        self.states = [plan.flight.state(t / NS) for t in plan.cam_t]
        self.rngs = [_rng(seed, _STREAM_FRAMES, i) for i in range(len(plan.setups))]
        room = plan.room
        self.base_options = self.render.RenderOptions(
            room_seed=int(seed), room_min=(-room.half_x, -room.half_y, 0.0),
            room_max=(room.half_x, room.half_y, room.height), distractors=int(options.distractors),
            noise_sigma=0.0 if options.noise_free else float(options.image_noise),
            brightness=float(options.brightness), tag_hue_shift_deg=float(options.tag_hue),
            specular=float(options.specular))
        self.blur_px: list[np.ndarray] = []
        self.blur_deg: list[np.ndarray] = []
        if options.blur > 0:
            for i, s in enumerate(plan.setups):
                length, angle = self._image_motion(s, plan.cam_t[i] / NS, options.blur)
                self.blur_px.append(length)
                self.blur_deg.append(angle)

    def _image_motion(self, setup: AgentSetup, t: np.ndarray, exposure: float) -> tuple[np.ndarray, np.ndarray]:
        """Pixel displacement of the point 3 m along the optical axis over the exposure."""
        r0, p0 = _camera_poses(self.plan.flight.state(t - exposure / 2)[setup.name], setup.calibration.T_cam_imu)
        r1, p1 = _camera_poses(self.plan.flight.state(t + exposure / 2)[setup.name], setup.calibration.T_cam_imu)
        point_w = p0 + 3.0 * r0[:, :, 2]
        point_c1 = np.einsum("nji,nj->ni", r1, point_w - p1)
        fu, fv, _, _ = setup.calibration.intrinsics
        du = fu * point_c1[:, 0] / point_c1[:, 2]
        dv = fv * point_c1[:, 1] / point_c1[:, 2]
        return np.hypot(du, dv), np.degrees(np.arctan2(dv, du))

    def render_frame(self, i: int, j: int) -> np.ndarray:
        plan = self.plan
        me = plan.setups[i]
        states = self.states[i]
        st = states[me.name]
        r_w_c, p_w_c = _camera_poses(st, me.calibration.T_cam_imu)
        t_w_c = np.eye(4)
        t_w_c[:3, :3], t_w_c[:3, 3] = r_w_c[j], p_w_c[j]
        drones = []
        for other in plan.setups:
            if other.name == me.name:
                continue
            so = states[other.name]
            t_w_b = np.eye(4)
            t_w_b[:3, :3], t_w_b[:3, 3] = so.rotation[j], so.position[j]
            drones.append({"name": other.name, "T_W_B": t_w_b, "tags_b": TAGS_B,
                           "tag_diameter": TAG_DIAMETER, "body_size": BODY_SIZE})
        opts = self.base_options
        if self.blur_px:
            opts = replace(opts, motion_blur=True, blur_length_px=float(self.blur_px[i][j]),
                           blur_angle_deg=float(self.blur_deg[i][j]))
        image, _ = self.render.render_frame(me.calibration, t_w_c, drones, plan.landmarks_w,
                                            LANDMARK_DIAMETER, self.rngs[i], opts)
        return image


def _record(plan: _Plan, options: SimulationOptions, seed: int, fmt: str, tmp: Path,
            imu: list[ImuSamples]) -> None:
    setups = plan.setups
    n = len(setups)
    mocap_rng = _rng(seed, _STREAM_MOCAP)
    mocap_state = plan.flight.state(plan.mocap_t / NS)
    mocap = [mocap_poses(mocap_state[s.name], plan.mocap_t, s.T_B_M, mocap_rng, options.noise_free)
             for s in setups]
    frames = _Frames(plan, options, seed) if options.frames else None

    # every message: (log time, stream kind, agent, index); written in log-time order
    kinds, logs, agents, idx = [], [], [], []
    for i in range(n):
        for kind, times, latency in ((0, plan.imu_t[i], LATENCY_IMU), (1, plan.cam_t[i], LATENCY_CAMERA),
                                     (2, plan.mocap_t, LATENCY_MOCAP)):
            m = len(times)
            kinds.append(np.full(m, kind))
            logs.append(times + int(round(latency * NS)))
            agents.append(np.full(m, i))
            idx.append(np.arange(m))
    kind_a, log_a, agent_a, idx_a = (np.concatenate(x) for x in (kinds, logs, agents, idx))
    order = np.lexsort((idx_a, kind_a, agent_a, log_a))
    offset_ns = [int(round(s.clock_offset * NS)) for s in setups]
    shift_ns = [int(round(s.calibration.timeshift_cam_imu * NS)) for s in setups]
    imu_stamps = [jittered_stamps_ns(plan.imu_t[i], options.imu_jitter, _rng(seed, _STREAM_JITTER, i))
                  for i in range(n)] if options.imu_jitter > 0 else plan.imu_t

    if fmt == "mcap":
        fh = (tmp / "flight.mcap").open("wb")
        rec: Any = recorder.McapRecorder(fh, {s.name: plan.noise for s in setups}, options.topic_style)
    else:
        fh = None
        rec = recorder.AslRecorder(tmp, [s.name for s in setups])
    progress = Progress("simulate: frames", total=int(sum(len(t) for t in plan.cam_t)) if frames else None)
    try:
        for e in order:
            kind, i, j = int(kind_a[e]), int(agent_a[e]), int(idx_a[e])
            log_ns = EPOCH_NS + int(log_a[e])
            name = setups[i].name
            if kind == 0:
                stamp = EPOCH_NS + int(imu_stamps[i][j]) + offset_ns[i]
                rec.imu(name, stamp, log_ns, imu[i].gyro[j], imu[i].accel[j])
            elif kind == 1:
                stamp = EPOCH_NS + int(plan.cam_t[i][j]) + offset_ns[i] - shift_ns[i]
                if frames is not None:
                    image = frames.render_frame(i, j)
                    rec.image(name, stamp, log_ns, _encode(image, fmt, options.jpeg_quality))
                    progress.update()
                rec.camera_info(name, stamp, log_ns, setups[i].calibration)
            else:
                stamp = EPOCH_NS + int(plan.mocap_t[j])
                rec.pose(name, stamp, log_ns, mocap[i].position[j], mocap[i].quaternion_xyzw[j])
        if fmt == "asl":
            for s in setups:
                mav = rec.mav0(s.name)
                (mav / "imu0" / "sensor.yaml").write_text(files.euroc_imu_sensor_yaml(plan.noise), encoding="utf-8")
                (mav / "cam0" / "sensor.yaml").write_text(
                    files.euroc_camera_sensor_yaml(s.calibration, options.camera_rate), encoding="utf-8")
                (mav / "vicon0" / "sensor.yaml").write_text(files.euroc_pose_sensor_yaml(s.T_B_M, "vicon"),
                                                            encoding="utf-8")
    finally:
        rec.close()
        if fh is not None:
            fh.close()
    if frames is not None:
        progress.close()


BEARINGS_FILE = "bearings.csv"
BEARING_PIXEL_SIGMA = 0.5  # px: centroid noise of a detected tag (BENCHMARKS.md coop-loops)


def _bearings_csv(plan: _Plan, options: SimulationOptions, seed: int) -> str:
    from_camera = options.frames
    """External bearings (rig ``bearings``): ``t_ns,observer,target,bx,by,bz,sigma_rad``.

    One row per camera frame and visible target: the unit vector in the observer's body frame to
    the target drone's body origin (or to landmark ``k``, ``landmark:<k>``), with isotropic angular
    noise of ``0.5 px / f``. The ray starts at the camera centre when the rig names the camera
    (frames rendered: the camchain gives the lever arm), at the observer's body origin otherwise.
    ``t_ns`` is on the observer's IMU clock (the frame's camera stamp + ``timeshift_cam_imu``), as
    in the ``bearings`` table. A target is visible
    when it is 0.2 m or more in front of the camera and projects (pinhole) inside the image.
    """
    from vifuse_cli.simulate.windows import perturb_bearings

    lines = ["t_ns,observer,target,bx,by,bz,sigma_rad"]
    rows: list[tuple[int, int, int, str, np.ndarray, float]] = []
    for i, me in enumerate(plan.setups):
        cal = me.calibration
        fu, fv, pu, pv = cal.intrinsics
        width, height = cal.resolution
        sigma = BEARING_PIXEL_SIGMA / fu
        rng = _rng(seed, _STREAM_BEARINGS, i)
        t = plan.cam_t[i]
        states = plan.flight.state(t / NS)
        st = states[me.name]
        r_w_c, p_w_c = _camera_poses(st, cal.T_cam_imu)
        targets = [(o.name, states[o.name].position) for o in plan.setups if o.name != me.name]
        targets += [(f"landmark:{k}", np.broadcast_to(lm, (len(t), 3))) for k, lm in enumerate(plan.landmarks_w)]
        stamp = EPOCH_NS + t + int(round(me.clock_offset * NS))
        for order, (name, p_w) in enumerate(targets):
            p_c = np.einsum("nji,nj->ni", r_w_c, p_w - p_w_c)
            with np.errstate(divide="ignore", invalid="ignore"):
                u = fu * p_c[:, 0] / p_c[:, 2] + pu
                v = fv * p_c[:, 1] / p_c[:, 2] + pv
            seen = (p_c[:, 2] > 0.2) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
            origin = p_w_c if from_camera else st.position
            ray_b = np.einsum("nij,nj->ni", np.swapaxes(st.rotation, 1, 2), p_w - origin)
            ray_b /= np.linalg.norm(ray_b, axis=1, keepdims=True)
            noisy = ray_b if options.noise_free else perturb_bearings(ray_b, sigma, rng)
            for j in np.nonzero(seen)[0]:
                rows.append((int(stamp[j]), i, order, name, noisy[j], sigma))
    rows.sort(key=lambda r: (r[0], r[1], r[2]))
    for t_ns, i, _, name, b, sigma in rows:
        bx, by, bz = (float(c) for c in b)
        lines.append(f"{t_ns},{plan.setups[i].name},{name},{bx!r},{by!r},{bz!r},{float(sigma)!r}")
    return "\n".join(lines) + "\n"


def _rig_text(plan: _Plan, fmt: str, frames: bool = True, bearings: bool = False, style: str = "vifuse") -> str:
    """The rig; without frames it names no camera (the camchain files are still written)."""
    agents = []
    for s in plan.setups:
        if fmt == "mcap":
            entry = {
                "name": s.name, "source": "flight.mcap",
                "imu": {"topic": recorder.imu_topic(s.name, style), "kalibr": f"{s.name}-imu.yaml"},
                "camera": {"topic": recorder.image_topic(s.name, style), "camchain": f"{s.name}-camchain.yaml",
                           "camera_info_topic": recorder.camera_info_topic(s.name, style)},
                "mocap": {"topic": recorder.mocap_topic(s.name, style), "T_B_M": s.T_B_M},
            }
        else:
            entry = {
                "name": s.name, "source": f"{s.name}/mav0",
                "imu": {"kalibr": f"{s.name}-imu.yaml"},
                "camera": {"camchain": f"{s.name}-camchain.yaml"},
                "mocap": {"file": f"{s.name}/mav0/vicon0/data.csv", "format": "euroc", "T_B_M": s.T_B_M},
            }
        if not frames:
            entry["camera"] = None
        entry.update({"tags": TAGS_B, "tag_diameter": TAG_DIAMETER})
        agents.append(entry)
    clock = "per-agent" if any(s.clock_offset != 0 for s in plan.setups) else "common"
    return files.rig_yaml(agents, plan.flight.gravity, clock, plan.landmarks_w,
                          BEARINGS_FILE if bearings else None)


def _summary(plan: _Plan, scenario: str, n_agents: int, duration: float, seed: int, fmt: str,
             options: SimulationOptions, imu: list[ImuSamples],
             vibration_hz: list[float] | None = None) -> dict[str, Any]:
    opts = asdict(options)
    opts["imu_yaml"] = None if options.imu_yaml is None else str(options.imu_yaml)
    defaults = SimulationOptions()
    for key in VARIANT_FIELDS:  # only when used: the default simulation.json keeps its bytes
        if opts[key] == getattr(defaults, key):
            del opts[key]
    return {
        "vifuse_simulation": 1,
        "command": {"scenario": scenario, "agents": n_agents, "duration": duration, "seed": seed,
                    "format": fmt, **opts},
        "epoch_ns": EPOCH_NS,
        "gravity": plan.flight.gravity,
        "room": asdict(plan.room),
        "landmarks_w": plan.landmarks_w.tolist(),
        "landmark_diameter": LANDMARK_DIAMETER,
        "imu_noise": {k: v for k, v in asdict(plan.noise).items() if k != "source"},
        "agents": [
            {"name": s.name, "clock_offset": s.clock_offset,
             "timeshift_cam_imu": s.calibration.timeshift_cam_imu,
             "camera_phase_ns": s.camera_phase_ns, "imu_phase_ns": s.imu_phase_ns,
             "initial_gyro_bias": imu[i].gyro_bias[0].tolist(),
             "initial_accel_bias": imu[i].accel_bias[0].tolist(),
             "imu_samples": len(plan.imu_t[i]), "camera_frames": len(plan.cam_t[i]),
             "mocap_poses": len(plan.mocap_t), "T_B_M": s.T_B_M.tolist(),
             "tags_b": TAGS_B.tolist(), "tag_diameter": TAG_DIAMETER,
             "motion": _motion_dict(plan.flight.drones[i]),
             **({"vibration_hz": vibration_hz[i]} if vibration_hz else {})}
            for i, s in enumerate(plan.setups)
        ],
    }


def _motion_dict(motion: Any) -> dict[str, Any]:
    """The drone's motion parameters; the fields added for degenerate flights only when used."""
    d = asdict(motion)
    if not d["parked"]:
        del d["parked"]
    if d["spin_rate"] == 0.0:
        del d["spin_rate"]
    return d


def run_simulation(out: Path | str, scenario: str = "loops", n_agents: int = 2, duration: float = 12.0,
                   seed: int = 0, fmt: str = "mcap", options: SimulationOptions | None = None) -> Path:
    """Simulate ``n_agents`` quadrotors and write the recording, rig, Kalibr files and truth to ``out``.

    The whole folder is built next to ``out`` and renamed into place at the end: on any error
    nothing is left behind and an earlier simulation in ``out`` is untouched.

    Raises
    ------
    UsageError
        A bad argument (the message names it), or ``out`` cannot be written.
    """
    options = options or SimulationOptions()
    out = Path(out).expanduser()
    check_arguments(out, scenario, n_agents, duration, seed, fmt, options)
    plan = _plan(scenario, n_agents, duration, seed, options)
    imu_rng = [_rng(seed, _STREAM_IMU, i) for i in range(n_agents)]
    with atomic_path(out) as tmp:
        try:
            tmp.mkdir()
        except OSError as exc:
            raise OutputError(f"--out: cannot create {out}: {exc.strerror or exc}") from exc
        if not os.access(tmp, os.W_OK):
            raise OutputError(f"--out: cannot write into {out.parent}")
        imu, truth, vibration_hz = [], [], []
        for i, s in enumerate(plan.setups):
            st = plan.flight.state(plan.imu_t[i] / NS)[s.name]
            bg0 = ba0 = None
            if options.imu_profile == "real" and not options.noise_free:
                bg0, ba0 = real_turn_on_biases(_rng(seed, _STREAM_TURN_ON, i))
            samples = simulate_imu(st, plan.flight.gravity, plan.noise, imu_rng[i], bg0, ba0, rate=options.imu_rate,
                                   noise_free=options.noise_free)
            if options.vibration > 0:
                motion = plan.flight.drones[i]
                thrust = np.linalg.norm(st.acceleration - np.array([0.0, 0.0, -plan.flight.gravity]), axis=1)
                envelope = motor_envelope(st.times, motion.t_static, motion.parked, options.vibration_idle)
                acc_vib, gyro_vib, f0 = propeller_vibration(st.times, thrust / plan.flight.gravity, envelope,
                                                            options.vibration, _rng(seed, _STREAM_VIBRATION, i),
                                                            options.vibration_hz)
                samples = replace(samples, gyro=samples.gyro + gyro_vib, accel=samples.accel + acc_vib)
                vibration_hz.append(f0)
            imu.append(samples)
            truth.append(_truth_table(s.name, plan.imu_t[i], st, samples))
        _record(plan, options, seed, fmt, tmp, imu)
        # dictionary pages on every column, as when the recordings in users' hands were written: same bytes
        write_table(pa.concat_tables(truth), tmp, "truth", use_dictionary=True)
        for s in plan.setups:
            topic = recorder.imu_topic(s.name, options.topic_style) if fmt == "mcap" else None
            (tmp / f"{s.name}-imu.yaml").write_text(files.kalibr_imu_yaml(plan.noise, topic), encoding="utf-8")
            cam_topic = recorder.image_topic(s.name, options.topic_style) if fmt == "mcap" else None
            (tmp / f"{s.name}-camchain.yaml").write_text(files.kalibr_camchain_yaml(s.calibration, cam_topic),
                                                         encoding="utf-8")
        if options.bearings:
            (tmp / BEARINGS_FILE).write_text(_bearings_csv(plan, options, seed), encoding="utf-8")
        (tmp / "rig.yaml").write_text(_rig_text(plan, fmt, options.frames, options.bearings, options.topic_style),
                                      encoding="utf-8")
        summary = _summary(plan, scenario, n_agents, duration, seed, fmt, options, imu, vibration_hz)
        (tmp / MARKER_FILE).write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    logger.info("simulate: wrote %s (%s, %d agents, %.1f s, seed %d)", out, scenario, n_agents, duration, seed)
    return out


__all__ = ["FORMATS", "SimulationOptions", "check_arguments", "run_simulation"]
