"""``vifuse simulate`` options and their checks (light imports: the CLI fails fast on bad arguments)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from vifuse_cli.errors import UsageError

SCENARIOS = ("loops", "figure8", "hover", "line", "spin")  # = simulate.trajectory.SCENARIOS (checked in tests)
YAW_MODES = ("face", "fixed", "turn")
DISTORTION_MODELS = ("radtan", "equidistant", "none")
FORMATS = ("mcap", "asl")
IMU_PROFILES = ("default", "real")
TOPIC_STYLES = ("vifuse", "mavros")
AGENT_NAMES = ("alpha", "bravo", "charlie", "delta", "echo", "foxtrot", "golf", "hotel")
MARKER_FILE = "simulation.json"

@dataclass(frozen=True)
class SimulationOptions:
    """Everything ``vifuse simulate`` can change besides scenario, agents, duration, seed, format."""

    imu_rate: float = 200.0  # Hz
    camera_rate: float = 30.0  # Hz
    mocap_rate: float = 120.0  # Hz
    frames: bool = True  # render camera frames (otherwise only CameraInfo on the camera topics)
    bearings: bool = False  # also write OUT/bearings.csv (true bearings + centroid noise), named by the rig
    landmarks: int = 0  # static red tags on the floor and walls
    distractors: int = 0  # red clutter objects in the room (renderer)
    clock_offsets: tuple[float, ...] | None = None  # s per agent (agent clock = true time + offset)
    timeshifts: tuple[float, ...] | None = None  # s per agent, Kalibr timeshift_cam_imu
    camera_delays: tuple[float, ...] | None = None  # s per agent: true capture time after the common trigger
    synced_cameras: bool = True  # all cameras triggered together (else each has its own random phase)
    noise_free: bool = False  # IMU, mocap and image noise off, zero biases
    blur: float = 0.0  # exposure time in s for motion blur (0 = none)
    jpeg_quality: int = 90
    yaw: str = "face"  # face | fixed | turn
    distortion: str = "radtan"  # radtan | equidistant | none
    t_static: float = 1.5  # s on the ground before take-off
    imu_yaml: Path | None = None  # Kalibr imu.yaml to take the noise model from
    width: int = 640
    height: int = 480
    focal: float = 450.0
    # real-data variants (simulate/vibration.py); the defaults leave the output byte-identical
    imu_profile: str = "default"  # default | real (ADIS16448-like turn-on biases 0.1-0.3 m/s^2, 0.01-0.03 rad/s)
    vibration: float = 0.0  # m/s^2 propeller vibration amplitude at the accelerometer (0 = none)
    vibration_hz: float | None = None  # rotor fundamental; None = drawn per drone in 80-200 Hz
    vibration_idle: float = 0.0  # vibration factor on the ground (motors idling before take-off)
    imu_jitter: float = 0.0  # s, standard deviation of the IMU stamp jitter
    separation: float | None = None  # m between neighbouring drones' flight centres (None = drawn 2-4 m)
    parked: int = 0  # the last N drones stay on the ground the whole flight
    brightness: float = 1.0  # image gain (0.4 dark, 1.8 bright: clipping)
    tag_hue: float = 0.0  # deg added to the tags' hue (+ toward orange, - toward magenta)
    specular: float = 0.0  # radius of a saturated white highlight on each tag, fraction of the tag radius
    image_noise: float = 2.0  # DN, Gaussian sensor noise per channel
    topic_style: str = "vifuse"  # vifuse (/<agent>/imu/data) | mavros (/<agent>/mavros/imu/data_raw, vrpn mocap)


#: Options added for the robustness variants: written to simulation.json only when not at their default
#: (so the default recording, and sample_data/, keep their bytes).
VARIANT_FIELDS = ("imu_profile", "vibration", "vibration_hz", "vibration_idle", "imu_jitter", "separation", "parked",
                  "brightness", "tag_hue", "specular", "image_noise", "topic_style")


def _per_agent(values: tuple[float, ...] | None, n: int, what: str) -> list[float]:
    if values is None:
        return [0.0] * n
    vals = [float(v) for v in values]
    if len(vals) == 1:
        vals = vals * n
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise UsageError(f"{what}: expected 1 or {n} finite numbers (one per agent), got {len(vals)}")
    return vals


def parse_seconds_list(text: str | None, option: str) -> tuple[float, ...] | None:
    """``"0,0.013"`` -> ``(0.0, 0.013)``; ``None`` stays ``None``."""
    if text is None or not text.strip():
        return None
    try:
        return tuple(float(x) for x in text.split(","))
    except ValueError as exc:
        raise UsageError(f"{option}: expected comma-separated seconds such as 0,0.013, got {text!r}") from exc


def check_arguments(out: Path, scenario: str, n_agents: int, duration: float, seed: int, fmt: str,
                    options: SimulationOptions) -> None:
    """Raise :class:`UsageError` naming the first bad argument (nothing is written)."""
    if scenario not in SCENARIOS:
        raise UsageError(f"--scenario: unknown scenario {scenario!r}; expected one of {', '.join(SCENARIOS)}")
    if not isinstance(n_agents, int) or n_agents < 2:
        raise UsageError(f"--agents: at least 2 drones are needed, got {n_agents}")
    if n_agents > len(AGENT_NAMES):
        raise UsageError(f"--agents: at most {len(AGENT_NAMES)} drones are supported, got {n_agents}")
    if not math.isfinite(duration) or duration <= 0:
        raise UsageError(f"--duration: expected a positive number of seconds, got {duration:g}")
    if duration < 0.1:
        raise UsageError(f"--duration: at least 0.1 s, got {duration:g}")
    if duration > 3600:
        raise UsageError(f"--duration: at most 3600 s, got {duration:g}")
    if seed < 0:
        raise UsageError(f"--seed: expected a non-negative integer, got {seed}")
    if fmt not in FORMATS:
        raise UsageError(f"--format: unknown format {fmt!r}; expected mcap or asl")
    for name, rate in (("--imu-rate", options.imu_rate), ("--camera-rate", options.camera_rate),
                       ("--mocap-rate", options.mocap_rate)):
        if not math.isfinite(rate) or rate <= 0 or rate > 10000:
            raise UsageError(f"{name}: expected a rate in Hz in (0, 10000], got {rate:g}")
    if options.yaw not in YAW_MODES:
        raise UsageError(f"--yaw: unknown yaw mode {options.yaw!r}; expected one of {', '.join(YAW_MODES)}")
    if options.distortion not in DISTORTION_MODELS:
        raise UsageError(f"--distortion: unknown model {options.distortion!r}; expected one of "
                         f"{', '.join(DISTORTION_MODELS)}")
    if not 1 <= options.jpeg_quality <= 100:
        raise UsageError(f"--jpeg-quality: expected 1 to 100, got {options.jpeg_quality}")
    if options.landmarks < 0 or options.distractors < 0:
        raise UsageError("--landmarks/--distractors: expected a non-negative count")
    if not math.isfinite(options.blur) or options.blur < 0 or options.blur > 0.1:
        raise UsageError(f"--blur: expected an exposure time in [0, 0.1] s, got {options.blur:g}")
    if not math.isfinite(options.t_static) or options.t_static < 0:
        raise UsageError(f"--static: expected a non-negative number of seconds, got {options.t_static:g}")
    if options.width < 16 or options.height < 16 or options.focal <= 0:
        raise UsageError("--width/--height/--focal: expected an image of at least 16 x 16 px and f > 0")
    if options.imu_profile not in IMU_PROFILES:
        raise UsageError(f"--imu-profile: unknown profile {options.imu_profile!r}; expected one of "
                         f"{', '.join(IMU_PROFILES)}")
    if options.topic_style not in TOPIC_STYLES:
        raise UsageError(f"--topic-style: unknown style {options.topic_style!r}; expected one of "
                         f"{', '.join(TOPIC_STYLES)}")
    if not math.isfinite(options.vibration) or not 0 <= options.vibration <= 50:
        raise UsageError(f"--vibration: expected an amplitude in [0, 50] m/s^2, got {options.vibration:g}")
    if options.vibration_hz is not None and not (math.isfinite(options.vibration_hz) and 0 < options.vibration_hz <= 2000):
        raise UsageError(f"--vibration-hz: expected a frequency in (0, 2000] Hz, got {options.vibration_hz:g}")
    if not math.isfinite(options.vibration_idle) or not 0 <= options.vibration_idle <= 1:
        raise UsageError(f"--vibration-idle: expected a fraction in [0, 1], got {options.vibration_idle:g}")
    if not math.isfinite(options.imu_jitter) or not 0 <= options.imu_jitter <= 0.05:
        raise UsageError(f"--imu-jitter: expected a standard deviation in [0, 0.05] s, got {options.imu_jitter:g}")
    if options.separation is not None and not (math.isfinite(options.separation) and 0.5 <= options.separation <= 500):
        raise UsageError(f"--separation: expected a distance in [0.5, 500] m, got {options.separation:g}")
    if not isinstance(options.parked, int) or not 0 <= options.parked < n_agents:
        raise UsageError(f"--parked: expected 0 to {n_agents - 1} drones (at least one flies), got {options.parked}")
    if not math.isfinite(options.brightness) or not 0.05 <= options.brightness <= 5:
        raise UsageError(f"--brightness: expected a gain in [0.05, 5], got {options.brightness:g}")
    if not math.isfinite(options.tag_hue) or not -90 <= options.tag_hue <= 90:
        raise UsageError(f"--tag-hue: expected a hue shift in [-90, 90] deg, got {options.tag_hue:g}")
    if not math.isfinite(options.specular) or not 0 <= options.specular <= 1:
        raise UsageError(f"--specular: expected a fraction of the tag radius in [0, 1], got {options.specular:g}")
    if not math.isfinite(options.image_noise) or not 0 <= options.image_noise <= 50:
        raise UsageError(f"--image-noise: expected a standard deviation in [0, 50] DN, got {options.image_noise:g}")
    offsets = _per_agent(options.clock_offsets, n_agents, "--clock-offsets")
    shifts = _per_agent(options.timeshifts, n_agents, "--timeshift")
    delays = _per_agent(options.camera_delays, n_agents, "--camera-delays")
    if any(abs(v) > 10 for v in offsets) or any(abs(v) > 0.5 for v in shifts):
        raise UsageError("--clock-offsets/--timeshift: offsets at most 10 s, time shifts at most 0.5 s")
    if any(v < 0 or v >= 1.0 / options.camera_rate for v in delays):
        raise UsageError(f"--camera-delays: expected delays in [0, {1.0 / options.camera_rate:g}) s "
                         "(one camera period)")
    if options.imu_yaml is not None and not Path(options.imu_yaml).is_file():
        raise UsageError(f"--imu-yaml: {options.imu_yaml} is not a file (expected a Kalibr imu.yaml)")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not (out / MARKER_FILE).is_file():
        raise UsageError(f"--out: {out} is not empty and holds no earlier simulation; "
                         "choose a new or empty folder")


