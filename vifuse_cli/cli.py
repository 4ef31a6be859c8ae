"""The ``vifuse`` command line: one small function per subcommand, no logic.

Each subcommand parses its options and calls one library function. Exit codes (README):
0 success, 1 internal error (a bug: traceback shown), 2 bad usage or arguments,
3 bad input data (unreadable or invalid recording, rig or dataset), 4 output folder locked,
130 interrupted.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from vifuse_cli import __version__
from vifuse_cli.errors import EXIT_INTERRUPTED, EXIT_USAGE, VifuseError
from vifuse_cli.log import setup_logging

app = typer.Typer(
    name="vifuse",
    help="Closed-form visual-inertial estimation for recorded multi-drone flights.\n\n"
    "Stages: ingest -> detect -> window -> solve -> evaluate; `vifuse run` chains them.\n\n"
    "Exit codes: 0 ok, 1 internal error, 2 bad usage, 3 bad input data, 4 output locked, 130 interrupted.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"vifuse {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                          help="Print the version and exit.")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Only warnings and errors on stderr.")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Debug logging on stderr.")] = False,
) -> None:
    setup_logging(quiet=quiet, verbose=verbose)


@app.command()
def simulate(
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder (created; must not hold a different run).")],
    scenario: Annotated[str, typer.Option(help="loops, figure8 or hover (near-constant velocity: degenerate).")] = "loops",
    agents: Annotated[int, typer.Option(help="Number of drones (>= 2).")] = 2,
    duration: Annotated[float, typer.Option(help="Flight length in seconds, static part included.")] = 12.0,
    seed: Annotated[int, typer.Option(help="Random seed; same seed, same bytes.")] = 0,
    fmt: Annotated[str, typer.Option("--format", help="mcap (one ROS 2 MCAP) or asl (EuRoC mav0 folder per agent).")] = "mcap",
    imu_rate: Annotated[float, typer.Option(help="IMU rate in Hz.")] = 200.0,
    camera_rate: Annotated[float, typer.Option(help="Camera rate in Hz.")] = 30.0,
    mocap_rate: Annotated[float, typer.Option(help="Motion-capture rate in Hz.")] = 120.0,
    frames: Annotated[bool, typer.Option("--frames/--no-frames",
                                                 help="Render camera frames (--no-frames: CameraInfo only, fast).")] = True,
    bearings: Annotated[bool, typer.Option(
        "--bearings", help="Also write OUT/bearings.csv (true bearings with 0.5 px noise) and name it in the rig, "
                           "so window/solve run without detection (with --no-frames: no rendering at all).")] = False,
    landmarks: Annotated[int, typer.Option(help="Static red tags on the floor and walls, placed where the cameras look.")] = 0,
    distractors: Annotated[int, typer.Option(help="Red clutter objects in the room.")] = 0,
    clock_offsets: Annotated[str | None, typer.Option(
        help="Per-agent clock offsets in s, comma separated (agent clock = true time + offset; "
             "rig clock becomes per-agent).")] = None,
    timeshift: Annotated[str | None, typer.Option(
        help="Camera-IMU time shift in s (Kalibr timeshift_cam_imu, t_imu = t_cam + shift), "
             "one value or one per agent.")] = None,
    camera_delays: Annotated[str | None, typer.Option(
        help="Per-agent capture delay in s after the common camera trigger (true time; e.g. 0,0.015).")] = None,
    synced_cameras: Annotated[bool, typer.Option(
        "--synced-cameras/--unsynced-cameras",
        help="Trigger all cameras together (default) or give each its own random phase.")] = True,
    noise_free: Annotated[bool, typer.Option("--noise-free", help="No IMU, mocap or image noise; zero biases.")] = False,
    blur: Annotated[float, typer.Option(help="Exposure time in s for motion blur (0 = none).")] = 0.0,
    jpeg_quality: Annotated[int, typer.Option(help="JPEG quality of the MCAP frames (1-100).")] = 90,
    yaw: Annotated[str, typer.Option(help="face (keep the next drone in view), fixed or turn (slow).")] = "face",
    distortion: Annotated[str, typer.Option(help="Lens distortion: radtan, equidistant or none.")] = "radtan",
    static: Annotated[float, typer.Option(help="Seconds on the ground before take-off.")] = 1.5,
    imu_yaml: Annotated[Path | None, typer.Option(
        help="Kalibr imu.yaml to take the IMU noise densities and random walks from (default EuRoC-like).")] = None,
    imu_profile: Annotated[str, typer.Option(
        help="default, or real: ADIS16448-like turn-on biases (0.1-0.3 m/s^2, 0.01-0.03 rad/s per axis).")] = "default",
    vibration: Annotated[float, typer.Option(
        help="Propeller vibration amplitude at the accelerometer in m/s^2 (1-5 typical; 0 = none), not anti-aliased.")] = 0.0,
    vibration_hz: Annotated[float | None, typer.Option(
        help="Rotor fundamental in Hz (default: drawn per drone in 80-200 Hz).")] = None,
    vibration_idle: Annotated[float, typer.Option(
        help="Vibration factor while on the ground (motors idling before take-off; 0 = motors off).")] = 0.0,
    imu_jitter: Annotated[float, typer.Option(help="Standard deviation of the IMU time stamp jitter in s.")] = 0.0,
    separation: Annotated[float | None, typer.Option(
        help="Distance in m between the drones' flight centres (default drawn 2-4 m; e.g. 40: tags too small to see).")] = None,
    parked: Annotated[int, typer.Option(help="The last N drones stay on the ground the whole flight.")] = 0,
    brightness: Annotated[float, typer.Option(help="Image gain (0.4 dark, 1.8 over-exposed).")] = 1.0,
    tag_hue: Annotated[float, typer.Option(help="Degrees added to the tags' hue (+ orange, - magenta).")] = 0.0,
    specular: Annotated[float, typer.Option(
        help="Saturated white highlight on each tag, radius as a fraction of the tag radius (0 = none).")] = 0.0,
    image_noise: Annotated[float, typer.Option(help="Image sensor noise standard deviation in DN.")] = 2.0,
    topic_style: Annotated[str, typer.Option(
        help="MCAP topic names: vifuse (/<agent>/imu/data ...) or mavros (/<agent>/mavros/imu/data_raw, "
             "/<agent>/camera/color/..., /vrpn_client_node/<agent>/pose).")] = "vifuse",
    focal: Annotated[float, typer.Option(help="Focal length in px (e.g. 250 with --distortion equidistant: fisheye).")] = 450.0,
) -> None:
    """Simulate N quadrotors in a motion-capture room and write what a lab would have recorded.

    Writes OUT/flight.mcap (or OUT/<agent>/mav0/), OUT/rig.yaml with Kalibr camchain and imu YAMLs,
    OUT/truth.parquet with the exact state at every IMU sample, and OUT/simulation.json (every
    parameter drawn). Defaults follow BENCHMARKS.md coop-loops: IMU 200 Hz with EuRoC-like noise,
    cameras 30 Hz 640x480 f = 450 px, mocap 120 Hz with sub-millimetre noise.
    """
    from vifuse_cli.simulate import SimulationOptions, parse_seconds_list, run_simulation

    options = SimulationOptions(
        imu_rate=imu_rate, camera_rate=camera_rate, mocap_rate=mocap_rate, frames=frames, bearings=bearings,
        landmarks=landmarks,
        distractors=distractors, clock_offsets=parse_seconds_list(clock_offsets, "--clock-offsets"),
        timeshifts=parse_seconds_list(timeshift, "--timeshift"),
        camera_delays=parse_seconds_list(camera_delays, "--camera-delays"), synced_cameras=synced_cameras,
        noise_free=noise_free, blur=blur,
        jpeg_quality=jpeg_quality, yaw=yaw, distortion=distortion, t_static=static, imu_yaml=imu_yaml,
        imu_profile=imu_profile, vibration=vibration, vibration_hz=vibration_hz, vibration_idle=vibration_idle,
        imu_jitter=imu_jitter, separation=separation, parked=parked, brightness=brightness, tag_hue=tag_hue,
        specular=specular, image_noise=image_noise, topic_style=topic_style, focal=focal,
    )
    run_simulation(out=out, scenario=scenario, n_agents=agents, duration=duration, seed=seed, fmt=fmt,
                   options=options)


@app.command()
def ingest(
    rig: Annotated[Path, typer.Argument(help="Rig YAML naming each agent's recording and calibration.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Dataset folder to write (replaced atomically).")],
    on_corrupt: Annotated[str, typer.Option(help="A corrupt MCAP chunk: 'error' (stop, naming the offset) or "
                                                 "'skip' (leave it out and count its messages).")] = "error",
) -> None:
    """Read every recording the rig names into OUT/ (imu, frames, camera_info, mocap, bearings Parquet;
    rig.yaml; manifest.json)."""
    from vifuse_cli.errors import UsageError
    from vifuse_cli.io.ingest import ingest as run_ingest

    if on_corrupt not in ("error", "skip"):
        raise UsageError(f"--on-corrupt must be 'error' or 'skip', got {on_corrupt!r}")
    run_ingest(rig, out, on_corrupt=on_corrupt)


@app.command()
def detect(
    dataset: Annotated[Path, typer.Argument(help="Dataset folder written by `vifuse ingest`.")],
    workers: Annotated[int, typer.Option(help="Worker processes (0 = number of cores).")] = 0,
    overlay: Annotated[Path | None, typer.Option(help="Write PNG overlays of detections to this folder.")] = None,
    every: Annotated[int, typer.Option(help="With --overlay: every N-th frame.")] = 10,
    overlay_range: Annotated[str | None, typer.Option(
        help="With --overlay: only frames START:END (frame indices per camera, END exclusive).")] = None,
    force: Annotated[bool, typer.Option(
        help="Detect even when the rig gives external bearings (replaces the imported ones).")] = False,
    executor: Annotated[str, typer.Option(help="serial, process or dask.")] = "process",
    scheduler: Annotated[str, typer.Option(help="Dask scheduler address tcp://HOST:PORT (--executor dask).")] = "",
) -> None:
    """Find the red tags in every frame and write OUT/bearings.parquet (unit bearings in the body frame)."""
    from vifuse_cli.detect import detect_dataset
    from vifuse_cli.parallel import ExecutorConfig

    detect_dataset(dataset, workers=workers, overlay=overlay, every=every, force=force, overlay_range=overlay_range,
                   executor=ExecutorConfig(executor, workers, scheduler or None))


@app.command()
def window(
    dataset: Annotated[Path, typer.Argument(help="Dataset folder with imu and bearings tables.")],
    length: Annotated[float, typer.Option(help="Window length in seconds.")] = 3.0,
    stride: Annotated[float, typer.Option(help="Stride between window starts in seconds.")] = 1.0,
    mode: Annotated[str, typer.Option(help="coop (ordered agent pairs) or single (per agent).")] = "coop",
    sync_tolerance: Annotated[float, typer.Option(help="Max time difference (s) to pair the two cameras.")] = 0.005,
    gyro_bias: Annotated[str, typer.Option(help="static, zero, mocap (fit of the integrated gyro to the motion-capture "
                                                "rotations: flights without a static segment) or x,y,z in rad/s.")] = "static",
    at: Annotated[str, typer.Option(help="Reference time: end or start of the window.")] = "end",
    accel_bias: Annotated[str, typer.Option(help="static (component along gravity from the static segment), "
                                                 "single (coop: each drone's full bias from its own landmark "
                                                 "windows, single-agent ml; falls back to static), "
                                                 "zero or x,y,z in m/s^2.")] = "static",
) -> None:
    """Align clocks, preintegrate the IMU once per flight and write OUT/windows.parquet."""
    from vifuse_cli.window import build_windows

    build_windows(dataset, length=length, stride=stride, mode=mode, sync_tolerance=sync_tolerance,
                  gyro_bias=gyro_bias, at=at, accel_bias=accel_bias)


@app.command()
def solve(
    dataset: Annotated[Path, typer.Argument(help="Dataset folder with windows.parquet.")],
    solver: Annotated[str, typer.Option(help="coop or single.")] = "coop",
    method: Annotated[str, typer.Option(help="Comma-separated methods, or all. Default: the most accurate.")] = "default",
    workers: Annotated[int, typer.Option(help="Worker processes (0 = number of cores).")] = 0,
    executor: Annotated[str, typer.Option(help="serial, process or dask.")] = "process",
    scheduler: Annotated[str, typer.Option(help="Dask scheduler address tcp://HOST:PORT (--executor dask).")] = "",
) -> None:
    """Solve every window and write OUT/solutions.parquet; prints a one-line summary per method."""
    from vifuse_cli.parallel import ExecutorConfig
    from vifuse_cli.solvers import solve_dataset

    solve_dataset(dataset, solver=solver, methods=method, workers=workers,
                  executor=ExecutorConfig(executor, workers, scheduler or None))


@app.command()
def evaluate(
    dataset: Annotated[Path, typer.Argument(help="Dataset folder with solutions and mocap tables.")],
    methods: Annotated[str, typer.Option(help="Comma-separated methods to evaluate, or all.")] = "all",
    json_out: Annotated[bool, typer.Option("--json", help="Print summary.json to stdout.")] = False,
    plots: Annotated[bool, typer.Option("--plots/--no-plots", help="Write PNG plots (needs matplotlib).")] = True,
    truth_window: Annotated[float, typer.Option(help="Mocap position/velocity fit window in ms (full width).")] = 400.0,
    rotation_window: Annotated[float, typer.Option(
        help="Largest mocap rotation smoothing window in ms, full width (chosen per t_ref by the ICI rule; "
             "0 = plain SLERP).")] = 1500.0,
    max_gap: Annotated[float, typer.Option(help="Largest mocap gap around t_ref in ms; wider gaps give no_truth.")] = 50.0,
    gyro_aided: Annotated[bool, typer.Option(
        "--gyro-aided/--mocap-only",
        help="Rotation truth from the integrated gyro anchored to the mocap (where the dataset has an imu "
             "table; opt-in: the truth then shares the gyro with the estimators and needs the IMU on the mocap "
             "clock), or from the mocap alone (the --rotation-window smoother; default).")] = False,
    mocap_offset: Annotated[str, typer.Option(
        help="Mocap latency against the IMU: estimate (from the gyro, removed when the estimate is clear), "
             "none, or milliseconds (t_mocap = t_imu + offset).")] = "estimate",
) -> None:
    """Compare solutions with motion capture; write OUT/evaluation/ (tables, summary.json, report, plots)."""
    from vifuse_cli.evaluate import evaluate_dataset, truth_config

    evaluate_dataset(dataset, methods=methods, json_out=json_out, plots_enabled=plots,
                     config=truth_config(truth_window, rotation_window, max_gap, gyro_aided=gyro_aided,
                                        mocap_offset=mocap_offset))


@app.command()
def run(
    rig: Annotated[Path, typer.Argument(help="Rig YAML.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Dataset folder (one per flight).")],
    config: Annotated[Path | None, typer.Option(help="pipeline.toml with stage parameters (see pipelines/).")] = None,
    force: Annotated[bool, typer.Option(help="Redo every stage, even when its inputs are unchanged.")] = False,
    workers: Annotated[int, typer.Option(help="Worker processes (0 = number of cores).")] = 0,
    executor: Annotated[str, typer.Option(help="serial, process or dask.")] = "",
    scheduler: Annotated[str, typer.Option(help="Dask scheduler address tcp://HOST:PORT (--executor dask).")] = "",
    json_out: Annotated[bool, typer.Option("--json", help="Print a machine-readable summary on stdout.")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Only warnings and errors on stderr.")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Debug logging on stderr.")] = False,
    plots: Annotated[bool | None, typer.Option("--plots/--no-plots",
                                               help="Write the evaluation's PNG plots (default: [evaluate] plots "
                                                    "of the config, off in pipelines/pipeline.toml).")] = None,
) -> None:
    """Run ingest, detect, window, solve and evaluate; skip stages whose inputs and parameters are unchanged.

    Stage state is kept in OUT/.vifuse/; a lock file OUT.vifuse-lock refuses a concurrent run on the same OUT.
    """
    from vifuse_cli.pipeline import run_pipeline

    if quiet or verbose:
        setup_logging(quiet=quiet, verbose=verbose)
    run_pipeline(rig, out, config=config, force=force, workers=workers, executor=executor or None,
                 scheduler=scheduler or None, json_out=json_out, plots=plots)


@app.command()
def combine(
    outs: Annotated[list[Path], typer.Argument(help="Dataset folders of several flights (each evaluated).")],
    summary: Annotated[Path, typer.Option("--summary", help="Combined summary JSON to write.")],
) -> None:
    """Combine the evaluation summaries of several flights into one table (used by pipelines/batch.sh)."""
    from vifuse_cli.pipeline import combine_summaries

    combine_summaries(outs, summary)


def main(argv: list[str] | None = None) -> None:
    """Console entry point: maps errors to exit codes and one-line messages on stderr.

    BLAS runs one thread per process unless the user's environment says otherwise (set here, before
    numpy is first imported): the stages parallelize over frames and windows, and a multi-threaded BLAS
    on the small per-window matrices spends more CPU spinning than computing (coop ml on the sample
    data: 25 % less CPU with one thread).

    Called as the process's entry point (``argv`` None: the ``vifuse`` script, ``python -m vifuse_cli``), the
    process ends once the command is done, its output flushed and the ``atexit`` handlers run (the worker
    pool is reaped there), without the interpreter's teardown of every imported module: that teardown was
    ~0.4 s of CPU after a `vifuse run` (pandas, scipy, pyarrow, OpenCV loaded) and wrote nothing. Every
    table and file is complete, closed and renamed into place before a command returns. Called with
    ``argv`` (tests, embedding), it raises :class:`SystemExit` as before.
    """
    try:
        _main(argv)
    except SystemExit as exc:
        if argv is not None:
            raise
        _exit_now(exc.code)


def _exit_now(code: object) -> None:
    """What ``sys.exit(code)`` does at the top of the process, minus the interpreter's module teardown."""
    import atexit
    import os

    if code is None:
        status = 0
    elif isinstance(code, int):
        status = code
    else:
        sys.stderr.write(f"{code}\n")
        status = 1
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed or broken pipe: as the interpreter, exit 120 if it was fine so far
            status = status or 120
    os._exit(status & 0xFF)


def _main(argv: list[str] | None) -> None:
    import os

    from vifuse_cli.parallel import THREAD_ENV

    for key in THREAD_ENV:
        os.environ.setdefault(key, "1")
    try:
        rv = app(args=argv, standalone_mode=False)
        # typer turns KeyboardInterrupt (and a typer.Exit raised in a command) into an exit code that,
        # outside standalone mode, is *returned*: without this, Ctrl-C during a run exited 0
        if isinstance(rv, int) and not isinstance(rv, bool) and rv:
            if rv == EXIT_INTERRUPTED:
                sys.stderr.write("vifuse: interrupted\n")
            sys.exit(rv)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except typer.Abort:
        sys.stderr.write("vifuse: interrupted\n")
        sys.exit(EXIT_INTERRUPTED)
    except typer.TyperException as exc:
        # bad usage: one line naming the option and what was expected (typer's own exceptions)
        ctx = getattr(exc, "ctx", None)
        prefix = f"{ctx.command_path}: " if ctx is not None else "vifuse: "
        message = exc.format_message() if hasattr(exc, "format_message") else str(exc)
        if type(exc).__name__ == "NoArgsIsHelpError" and ctx is not None:
            sys.stderr.write(ctx.get_help() + "\n")
            sys.exit(EXIT_USAGE)
        sys.stderr.write(f"{prefix}error: {message} (see --help)\n")
        sys.exit(int(getattr(exc, "exit_code", EXIT_USAGE)) or EXIT_USAGE)
    except VifuseError as exc:
        sys.stderr.write(f"vifuse: error: {exc}\n")
        sys.exit(exc.exit_code)
    except KeyboardInterrupt:
        sys.stderr.write("vifuse: interrupted\n")
        sys.exit(EXIT_INTERRUPTED)
    sys.exit(0)
