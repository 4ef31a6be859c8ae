"""``vifuse simulate``: N quadrotors in a motion-capture room, recorded the way a lab records them.

Scenarios (``--scenario``, BENCHMARKS.md coop-loops ranges; see :mod:`.trajectory`)
    ``loops``    horizontal circles, radius 0.8-1.5 m, centripetal acceleration 0.5-2 m/s^2, random
                 phase and direction, altitude 0.8-1.5 m with +-0.1 m oscillation, centres 2-4 m apart;
    ``figure8``  lemniscate-like eights with the same ranges;
    ``hover``    near-constant velocity drift (the degenerate case: no scale, no gravity direction).
    Every drone sits on the floor for ``--static`` s (default 1.5), then takes off with a C3 blend.
    Attitude is what a quadrotor needs (thrust axis along ``a_W - g_W``); yaw (``--yaw``) faces the next
    drone (``face``: it stays in the camera), stays ``fixed`` or ``turn``s slowly. Body rates agree with
    the attitude's derivative to ~1e-12 rad/s.

Sensors (:mod:`.sensors`, :mod:`.imu_model`)
    IMU at ``--imu-rate`` (200 Hz), Kalibr noise model: white noise ``sigma = density * sqrt(rate)``,
    bias random walks ``sigma = rw / sqrt(rate)`` per step, initial biases N(0, 0.005^2) rad/s and
    N(0, 0.05^2) m/s^2 per axis; EuRoC-like densities by default or taken from ``--imu-yaml``.
    Camera at ``--camera-rate`` (30 Hz), 640x480 pinhole f = 450 px, principal point within 3 px of the
    centre, radtan / equidistant / no distortion (``--distortion``), looking along body +x
    (``R_C_B = [[0,-1,0],[0,0,-1],[1,0,0]]``, centre [0.05, 0, 0.01] m in B). Frames from
    :mod:`.render` (room with clutter, the other drones' bodies and two red tags 0.1 m either side of
    the body origin, 4 cm, optional static landmark tags on the floor and walls, ``--distractors``,
    2 DN sensor noise, optional motion blur over a ``--blur`` s exposure), JPEG ``--jpeg-quality`` 90.
    Mocap of each rigid body M (``T_W_M = T_W_B T_B_M``, a few cm / degrees off B) at ``--mocap-rate``
    (120 Hz) with 0.3 mm and 0.06 deg noise per axis. ``--noise-free`` turns every noise and bias off.

Real-data variants (all off by default: the default recording keeps its bytes; see :mod:`.vibration`)
    ``--imu-profile real``: ADIS16448-like turn-on biases, 0.1-0.3 m/s^2 and 0.01-0.03 rad/s per axis.
    ``--vibration A`` (m/s^2): four rotors at 80-200 Hz (``--vibration-hz``) and their second harmonics,
    not anti-aliased (at 100-400 Hz they fold into the estimator's band); motors off on the ground unless
    ``--vibration-idle``. ``--imu-jitter S``: Gaussian IMU stamp jitter. ``--scenario line`` (constant
    velocity) and ``spin`` (pure rotation in place) join ``hover``; ``--parked N`` keeps the last N drones
    on the ground; ``--separation D`` puts the flight centres D m apart (40: tags below a pixel).
    Rendering: ``--brightness`` gain, ``--tag-hue`` shift (+ orange, - magenta), ``--specular`` white
    highlight on the tags, ``--image-noise`` DN, ``--focal`` (with ``--distortion equidistant``: fisheye).
    ``--topic-style mavros``: ``/<agent>/mavros/imu/data_raw``, ``/<agent>/camera/color/...``,
    ``/vrpn_client_node/<agent>/pose``. benchmarks/bench_robustness.py runs the pipeline on each.

Clocks
    True time 0 is UNIX 1 700 000 000 s. Agent i's IMU stamps true time + ``--clock-offsets[i]``
    (rig ``clock: per-agent`` when any is non-zero); its camera stamps true time + offset -
    ``--timeshift[i]`` (Kalibr ``timeshift_cam_imu``: t_imu = t_cam + shift); mocap stamps true
    time. Each IMU has its own random phase; the cameras are triggered together (BENCHMARKS.md
    coop-loops) unless ``--unsynced-cameras``, each ``--camera-delays[i]`` s after the trigger.
    MCAP ``log_time`` is the true time plus a fixed transport latency (IMU 0.8 ms, camera 12 ms,
    mocap 4 ms): when the recorder received it.

Outputs (OUT/, written next to OUT and renamed into place: nothing partial on error)
    ``flight.mcap``         ROS 2 MCAP, zstd chunks: ``/<agent>/imu/data`` (sensor_msgs/msg/Imu),
                            ``/<agent>/camera/image_raw/compressed`` (CompressedImage, JPEG),
                            ``/<agent>/camera/camera_info`` (CameraInfo, with every frame),
                            ``/mocap/<agent>/pose`` (geometry_msgs/msg/PoseStamped of M in W);
    or ``<agent>/mav0/``    EuRoC/ASL with ``--format asl`` (imu0, cam0 PNG frames, vicon0 = mocap);
    ``rig.yaml``            the vifuse rig (tags, T_B_M, landmarks, clock) naming
    ``<agent>-imu.yaml``, ``<agent>-camchain.yaml``  the Kalibr files;
    ``truth.parquet``       exact state (p, v, a, q, body rates, IMU biases) at every IMU sample;
    ``simulation.json``     every drawn parameter (motions, offsets, biases, room, landmarks);
    ``bearings.csv``        with ``--bearings``: true bearings to the other drones' body origins and
                            the landmarks in view, 0.5 px / f angular noise, ``t_ns`` on the observer's
                            IMU clock, named by the rig (``bearings:``) so window/solve need no detection.
    With ``--no-frames`` the rig names no camera (the camchain files are still written) and the
    bearings rays start at the body origin; with frames they start at the camera centre.

Same seed, same bytes: every random draw comes from ``SeedSequence([seed, stream, ...])`` with one
stream per purpose (flight, setup, IMU per agent, mocap, frames per agent, landmarks), nothing
reads the wall clock, and the MCAP, Parquet, JPEG and YAML writers run with fixed settings.
"""

from __future__ import annotations

from pathlib import Path

from vifuse_cli.simulate.options import SimulationOptions, check_arguments, parse_seconds_list


def run_simulation(out: Path | str, scenario: str = "loops", n_agents: int = 2, duration: float = 12.0,
                   seed: int = 0, fmt: str = "mcap", options: SimulationOptions | None = None) -> Path:
    """Simulate and write one recording (see :func:`vifuse_cli.simulate.run.run_simulation`).

    Arguments are checked before the heavy modules load, so a bad command fails at once.
    """
    options = options or SimulationOptions()
    check_arguments(Path(out).expanduser(), scenario, n_agents, duration, seed, fmt, options)
    from vifuse_cli.simulate.run import run_simulation as _run

    return _run(out, scenario, n_agents, duration, seed, fmt, options)


__all__ = ["SimulationOptions", "check_arguments", "parse_seconds_list", "run_simulation"]
