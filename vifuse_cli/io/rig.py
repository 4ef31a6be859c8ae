"""The rig file (one per setup) and the Kalibr calibration files it names.

:func:`load_rig` validates the YAML against ``schemas/rig.jsonschema.json``, resolves paths
relative to the rig file, loads the Kalibr camchain / imu YAMLs, and returns plain dataclasses.
Every error is a :class:`~vifuse_cli.errors.RigError` naming the file and the key.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import yaml

from vifuse_cli.errors import RigError
from vifuse_cli.schemas import load_json_schema

DEFAULT_TAG_DIAMETER = 0.04


@dataclass(frozen=True)
class ImuNoise:
    """Kalibr imu.yaml noise model (continuous-time densities)."""

    gyroscope_noise_density: float = 1.7e-4  # rad/s/sqrt(Hz)
    gyroscope_random_walk: float = 2.0e-5  # rad/s^2/sqrt(Hz)
    accelerometer_noise_density: float = 2.0e-3  # m/s^2/sqrt(Hz)
    accelerometer_random_walk: float = 3.0e-3  # m/s^3/sqrt(Hz)
    update_rate: float = 200.0  # Hz
    source: str | None = None  # file it came from; None = defaults (EuRoC-like)


@dataclass(frozen=True)
class CameraCalibration:
    """Kalibr ``cam0`` block: pinhole intrinsics, distortion, extrinsics and time shift."""

    intrinsics: tuple[float, float, float, float]  # fu, fv, pu, pv
    distortion_model: str  # 'radtan' | 'equidistant' | 'none'
    distortion: tuple[float, ...]
    resolution: tuple[int, int]  # width, height
    T_cam_imu: np.ndarray = field(default_factory=lambda: np.eye(4))  # T_C_B
    timeshift_cam_imu: float = 0.0  # s, t_imu = t_cam + shift
    camera_model: str = "pinhole"
    source: str | None = None

    @property
    def K(self) -> np.ndarray:
        fu, fv, pu, pv = self.intrinsics
        return np.array([[fu, 0.0, pu], [0.0, fv, pv], [0.0, 0.0, 1.0]])

    @property
    def R_B_C(self) -> np.ndarray:
        return self.T_cam_imu[:3, :3].T

    @property
    def camera_centre_b(self) -> np.ndarray:
        """Camera optical centre in B: ``-R_C_B^T t_C_B``."""
        r, t = self.T_cam_imu[:3, :3], self.T_cam_imu[:3, 3]
        return -r.T @ t


@dataclass(frozen=True)
class ImuConfig:
    topic: str | None
    file: Path | None
    kalibr: Path | None
    noise: ImuNoise
    accel_topic: str | None = None  # separate accelerometer and gyroscope topics (Intel RealSense):
    gyro_topic: str | None = None  # both sensor_msgs/msg/Imu with one half filled; merged onto the gyro stamps

    @property
    def split_topics(self) -> bool:
        """Whether the IMU comes as two topics (``accel_topic`` + ``gyro_topic``) instead of one."""
        return self.accel_topic is not None and self.gyro_topic is not None


@dataclass(frozen=True)
class CameraConfig:
    topic: str | None
    folder: Path | None
    camchain: Path | None
    camera_info_topic: str | None
    calibration: CameraCalibration | None  # None until CameraInfo is read (no camchain given)
    cam: str = "cam0"  # the camera of the camchain (and of an ASL folder: cam0/, cam1/ ...) this agent uses


@dataclass(frozen=True)
class MocapConfig:
    topic: str | None
    file: Path | None
    format: str | None
    rigid_body: str | None
    up_axis: str
    T_B_M: np.ndarray
    position_unit: str | None = None  # 'm' | 'cm' | 'mm' of a mocap file's positions; None: m, checked on ingest
    quaternion_order: str | None = None  # 'wxyz' | 'xyzw' of a mocap file's quaternion columns; None: as the
    # header names them (EuRoC w first, Motive x first), checked on ingest against the gyro and accelerometer


@dataclass(frozen=True)
class AgentConfig:
    name: str
    source: Path
    source_kind: str  # 'mcap' | 'asl' | 'csv'
    imu: ImuConfig
    camera: CameraConfig | None
    tags_b: np.ndarray  # (K, 3) tag centres in B, metres
    tag_diameter: float
    mocap: MocapConfig | None


@dataclass(frozen=True)
class Rig:
    path: Path
    gravity: float
    clock: str
    agents: dict[str, AgentConfig]  # in rig order: the first observes the second
    bearings: Path | None
    landmarks_w: np.ndarray | None  # (L, 3)
    raw: dict[str, Any]

    @property
    def agent_names(self) -> list[str]:
        return list(self.agents)

    def agent(self, name: str) -> AgentConfig:
        if name not in self.agents:
            raise RigError(f"{self.path}: unknown agent {name!r}; the rig has {', '.join(self.agents)}")
        return self.agents[name]

    def with_agent(self, agent: AgentConfig) -> Rig:
        agents = dict(self.agents)
        agents[agent.name] = agent
        return replace(self, agents=agents)


class _CalibrationLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that also reads what OpenCV's ``cv::FileStorage`` writes (VINS, ORB-SLAM and
    many camera drivers' calibration files): ``!!opencv-matrix`` mappings (rows, cols, dt, data) are read
    as plain mappings, which :func:`_matrix` and EuRoC ``T_BS`` accept."""


_CalibrationLoader.add_constructor(
    "tag:yaml.org,2002:opencv-matrix", lambda loader, node: loader.construct_mapping(node, deep=True)
)


def load_yaml_text(text: str) -> Any:
    """Parse a YAML document as :func:`yaml.safe_load` does, accepting OpenCV's files too: a first line
    ``%YAML:1.0`` (a directive PyYAML rejects: YAML spells it ``%YAML 1.0``) and ``!!opencv-matrix``."""
    if text.startswith("\ufeff"):
        text = text[1:]
    if text.startswith("%YAML:"):
        text = text.split("\n", 1)[1] if "\n" in text else ""
        if text.lstrip().startswith("---"):
            text = text.lstrip()[3:]
    return yaml.load(text, Loader=_CalibrationLoader)  # noqa: S506 - a SafeLoader subclass


def _read_yaml(path: Path, what: str) -> Any:
    if not path.exists():
        raise RigError(f"{path}: {what} not found")
    if path.is_dir():
        raise RigError(f"{path}: {what} is a folder, expected a YAML file")
    try:
        return load_yaml_text(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark is not None else ""
        raise RigError(f"{path}:{where}: invalid YAML ({getattr(exc, 'problem', exc)})") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise RigError(f"{path}: cannot read {what}: {exc}") from exc


def _key_path(error: jsonschema.ValidationError) -> str:
    return ".".join(str(p) for p in error.absolute_path) or "(top level)"


def _describe(error: jsonschema.ValidationError) -> str:
    if error.validator == "additionalProperties":
        return f"{error.message} (allowed: {', '.join(sorted(error.schema.get('properties', {})))})"
    if error.validator == "required":
        return error.message
    return f"{error.message}"


def validate_rig_document(doc: Any, path: Path) -> None:
    """Validate a parsed rig against the JSON Schema; raise RigError naming the first bad key."""
    if not isinstance(doc, dict):
        raise RigError(f"{path}: expected a YAML mapping with keys vifuse_rig, agents, ...")
    validator = jsonschema.Draft202012Validator(load_json_schema("rig"))
    errors = sorted(validator.iter_errors(doc), key=lambda e: (len(list(e.absolute_path)), _key_path(e)))
    if errors:
        e = errors[0]
        more = f" (and {len(errors) - 1} more problem(s))" if len(errors) > 1 else ""
        raise RigError(f"{path}: key {_key_path(e)}: {_describe(e)}{more}")


def _matrix(value: Any, path: Path, key: str, shape: tuple[int, ...]) -> np.ndarray:
    if isinstance(value, dict) and "data" in value:  # OpenCV !!opencv-matrix / EuRoC {rows, cols, data}
        try:
            value = np.asarray(value["data"], dtype=float).reshape(int(value.get("rows", -1)), -1)
            value = value.reshape(shape) if value.size == int(np.prod(shape)) else value
        except (TypeError, ValueError) as exc:
            raise RigError(f"{path}: key {key}: expected rows, cols and data = rows x cols numbers") from exc
    try:
        m = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise RigError(f"{path}: key {key}: expected a {shape} array of numbers") from exc
    if m.shape != shape or not np.all(np.isfinite(m)):
        raise RigError(f"{path}: key {key}: expected a finite {shape} array, got shape {m.shape}")
    return m


ROTATION_ROUNDING_TOL = 2e-3  # max |R R^T - I| of a rotation typed with 3 or more decimals
_WARNED: set[str] = set()


def _check_rigid(m: np.ndarray, path: Path, key: str) -> np.ndarray:
    """``m`` if it is a rigid transform; a rotation block that is orthonormal only to the rounding of a
    matrix typed with a few decimals (``|R R^T - I| <= ROTATION_ROUNDING_TOL``) is replaced by the
    nearest rotation (SVD), with a warning; anything further off is a RigError."""
    r = m[:3, :3]
    err = float(np.abs(r @ r.T - np.eye(3)).max())
    if err > ROTATION_ROUNDING_TOL or np.linalg.det(r) < 0 or not np.allclose(m[3], [0, 0, 0, 1]):
        raise RigError(f"{path}: key {key}: not a rigid transform (rotation block must be orthonormal, "
                       f"det +1, last row 0 0 0 1; |R R^T - I| = {err:.2g})")
    if err > 1e-5:
        u, _, vt = np.linalg.svd(r)
        m = m.copy()
        m[:3, :3] = u @ vt
        _warn_once(f"{path}: key {key}: rotation block orthonormal only to {err:.1g} (rounded entries?): the "
                   f"nearest rotation is used (entries changed by up to {np.abs(m[:3, :3] - r).max():.1g})")
    return m


def _warn_once(note: str) -> None:
    """A warning about a rig or calibration file, once per process (a run loads the rig more than once)."""
    if note not in _WARNED:
        _WARNED.add(note)
        logging.getLogger("vifuse").warning(note)


def load_kalibr_imu(path: Path) -> ImuNoise:
    """Kalibr imu.yaml (``imu0:`` block or keys at top level)."""
    doc = _read_yaml(path, "Kalibr imu file")
    block = doc.get("imu0", doc) if isinstance(doc, dict) else None
    if not isinstance(block, dict):
        raise RigError(f"{path}: expected a Kalibr imu.yaml mapping (imu0: ...)")
    keys = ["gyroscope_noise_density", "gyroscope_random_walk", "accelerometer_noise_density",
            "accelerometer_random_walk", "update_rate"]
    values = {}
    for k in keys:
        if k not in block:
            raise RigError(f"{path}: key imu0.{k} is missing (Kalibr imu.yaml)")
        try:
            values[k] = float(block[k])
        except (TypeError, ValueError) as exc:
            raise RigError(f"{path}: key imu0.{k}: expected a number, got {block[k]!r}") from exc
        if not np.isfinite(values[k]) or values[k] < 0 or (k == "update_rate" and values[k] == 0):
            raise RigError(f"{path}: key imu0.{k}: expected a positive number, got {block[k]!r}")
    return ImuNoise(**values, source=str(path))


_DISTORTION_ALIASES = {
    "radtan": "radtan", "plumb_bob": "radtan", "radial-tangential": "radtan", "radial_tangential": "radtan",
    "equidistant": "equidistant", "equidist": "equidistant", "equi": "equidistant", "fisheye": "equidistant",
    "kannala_brandt": "equidistant", "none": "none",
}  # Kalibr's names, then those of EuRoC sensor.yaml, ROS CameraInfo and OpenCV for the same models


def camchain_cameras(doc: Any) -> list[str]:
    """The camera blocks (``cam0``, ``cam1`` ...) of a parsed camchain, in file order."""
    return [k for k, v in doc.items() if isinstance(v, dict) and str(k).startswith("cam")] if isinstance(doc, dict) else []


def chained_t_cam_imu(doc: dict[str, Any], camera: str, path: Path) -> np.ndarray | None:
    """``T_cam_imu`` of ``camera`` from a camchain where only an earlier camera has it: Kalibr gives camera
    ``n`` > 0 its pose relative to camera ``n - 1`` (``T_cn_cnm1``), so ``T_cn_imu = T_cn_cnm1 T_cnm1_imu``.
    None when the chain does not reach a camera with ``T_cam_imu``."""
    chain = np.eye(4)
    name = camera
    for _ in range(16):
        block = doc.get(name)
        if not isinstance(block, dict):
            return None
        if "T_cam_imu" in block:
            return chain @ _matrix(block["T_cam_imu"], path, f"{name}.T_cam_imu", (4, 4))
        if "T_cn_cnm1" not in block or not name[3:].isdigit() or int(name[3:]) == 0:
            return None
        chain = chain @ _matrix(block["T_cn_cnm1"], path, f"{name}.T_cn_cnm1", (4, 4))
        name = f"cam{int(name[3:]) - 1}"
    return None


def load_kalibr_camchain(path: Path, camera: str = "cam0") -> CameraCalibration:
    """One camera of a Kalibr camchain YAML (``camera``: ``cam0``, ``cam1`` ...: the rig's ``camera.cam``)."""
    doc = _read_yaml(path, "Kalibr camchain")
    if not isinstance(doc, dict) or camera not in doc or not isinstance(doc[camera], dict):
        have = ", ".join(camchain_cameras(doc)) or "no camera blocks"
        hint = " (choose one with camera.cam in the rig)" if camchain_cameras(doc) else ""
        raise RigError(f"{path}: key {camera} is missing (the camchain has {have}){hint}")
    c = dict(doc[camera])
    if "T_cam_imu" not in c:
        chained = chained_t_cam_imu(doc, camera, path)
        if chained is not None:
            c["T_cam_imu"] = chained.tolist()
    pre = f"{camera}."
    model = str(c.get("camera_model", "pinhole"))
    if model != "pinhole":
        raise RigError(f"{path}: key {pre}camera_model: {model!r} is not supported (expected pinhole)")
    for k in ("intrinsics", "resolution"):
        if k not in c:
            raise RigError(f"{path}: key {pre}{k} is missing")
    intr = _matrix(c["intrinsics"], path, pre + "intrinsics", (4,))
    res = _matrix(c["resolution"], path, pre + "resolution", (2,))
    dmodel = str(c.get("distortion_model", "none")).strip().lower()
    if dmodel not in _DISTORTION_ALIASES:
        raise RigError(f"{path}: key {pre}distortion_model: {dmodel!r} is not supported "
                       "(expected radtan, equidistant or none)")
    dmodel = _DISTORTION_ALIASES[dmodel]
    coeffs = tuple(float(x) for x in (c.get("distortion_coeffs") or []))
    expected = {"radtan": (4, 5), "equidistant": (4,), "none": (0,)}[dmodel]
    if len(coeffs) not in expected:
        raise RigError(f"{path}: key {pre}distortion_coeffs: {dmodel} needs {expected[0]} coefficients, "
                       f"got {len(coeffs)}")
    if "T_cam_imu" not in c:
        _warn_once(f"{path}: key {pre}T_cam_imu is missing (a camera-only Kalibr camchain?): the camera is taken "
                   "to sit at the IMU, axes aligned (T_cam_imu = identity); give the camchain-imucam file")
    t = _check_rigid(_matrix(c.get("T_cam_imu", np.eye(4).tolist()), path, pre + "T_cam_imu", (4, 4)),
                     path, pre + "T_cam_imu")
    try:
        shift = float(c.get("timeshift_cam_imu", 0.0))
    except (TypeError, ValueError) as exc:
        raise RigError(f"{path}: key {pre}timeshift_cam_imu: expected seconds as a number") from exc
    if intr[0] <= 0 or intr[1] <= 0:
        raise RigError(f"{path}: key {pre}intrinsics: focal lengths must be positive")
    return CameraCalibration(
        intrinsics=tuple(float(x) for x in intr),  # type: ignore[arg-type]
        distortion_model=dmodel, distortion=coeffs,
        resolution=(int(res[0]), int(res[1])), T_cam_imu=t, timeshift_cam_imu=shift,
        camera_model=model, source=str(path),
    )


def _source_kind(source: Path) -> str:
    if source.is_dir():
        if (source / "imu0").is_dir() or (source / "mav0" / "imu0").is_dir():
            return "asl"
        from vifuse_cli.io.mcap_reader import is_rosbag2_folder

        if is_rosbag2_folder(source):  # ros2 bag record output: metadata.yaml + split *.mcap files
            return "mcap"
        return "csv"
    return _file_kind(source)


_MCAP_MAGIC = b"\x89MCAP0\r\n"


def _file_kind(source: Path) -> str:
    """'mcap' or 'csv' for a file source, by its first bytes (then its suffix); recordings vifuse cannot
    read (ROS 1 bags, rosbag2 sqlite3, compressed files) are a RecordingError saying what they are."""
    from vifuse_cli.errors import RecordingError

    try:
        with source.open("rb") as fh:
            head = fh.read(16)
    except OSError as exc:
        raise RecordingError(f"{source}: cannot read the recording: {exc}") from exc
    suffix = "".join(source.suffixes[-2:]).lower()
    if head.startswith(_MCAP_MAGIC) or source.suffix.lower() == ".mcap":
        return "mcap"
    if head.startswith(b"#ROSBAG") or source.suffix.lower() == ".bag":
        raise RecordingError(
            f"{source}: a ROS 1 bag; vifuse reads ROS 2 recordings (MCAP): convert its messages to ROS 2 "
            "(e.g. with rosbags-convert) into an MCAP bag (`mcap convert` alone keeps ROS 1 messages)"
        )
    if head.startswith(b"SQLite format 3\0") or source.suffix.lower() == ".db3":
        raise RecordingError(
            f"{source}: a rosbag2 sqlite3 (.db3) file; vifuse reads the mcap storage: convert it with "
            "`ros2 bag convert` (storage_id: mcap) or `mcap convert IN.db3 OUT.mcap`"
        )
    if head.startswith(b"\x28\xb5\x2f\xfd") or head.startswith(b"\x04\x22\x4d\x18") or suffix.endswith(
        (".zstd", ".zst", ".lz4")
    ):
        raise RecordingError(
            f"{source}: a compressed file (zstd or lz4, as `ros2 bag record --compression-mode file` writes); "
            "decompress it first (e.g. `zstd -d`)"
        )
    return "csv"


def load_rig(path: Path | str) -> Rig:
    """Load and validate a rig file; every path is resolved relative to it."""
    path = Path(path).expanduser().absolute()
    doc = _read_yaml(path, "rig file")
    validate_rig_document(doc, path)
    base = path.parent

    def rel(p: str | None) -> Path | None:
        return None if p is None else (base / Path(p).expanduser())

    agents: dict[str, AgentConfig] = {}
    for name, a in doc["agents"].items():
        key = f"agents.{name}"
        source = rel(a["source"])
        assert source is not None
        if not source.exists():
            raise RigError(f"{path}: key {key}.source: {source} does not exist")
        imu = a["imu"]
        kalibr = rel(imu.get("kalibr"))
        noise = load_kalibr_imu(kalibr) if kalibr is not None else ImuNoise()
        if ("accel_topic" in imu) != ("gyro_topic" in imu):
            have, lack = ("accel_topic", "gyro_topic") if "accel_topic" in imu else ("gyro_topic", "accel_topic")
            raise RigError(f"{path}: key {key}.imu.{lack} is missing: {have} needs it (separate accelerometer "
                           "and gyroscope topics are given as a pair)")
        if "accel_topic" in imu and "topic" in imu:
            raise RigError(f"{path}: key {key}.imu: give either topic (one sensor_msgs/msg/Imu topic) or "
                           "accel_topic + gyro_topic (two), not both")
        imu_cfg = ImuConfig(imu.get("topic"), rel(imu.get("file")), kalibr, noise,
                            imu.get("accel_topic"), imu.get("gyro_topic"))
        cam = a.get("camera")
        cam_cfg = None
        if cam:
            camchain = rel(cam.get("camchain"))
            cam_name = cam.get("cam", "cam0")
            calib = load_kalibr_camchain(camchain, cam_name) if camchain is not None else None
            cam_cfg = CameraConfig(cam.get("topic"), rel(cam.get("folder")), camchain,
                                   cam.get("camera_info_topic"), calib, cam_name)
        tags = np.asarray(a.get("tags") or [], dtype=float).reshape(-1, 3)
        mocap = a.get("mocap")
        mocap_cfg = None
        if mocap:
            t_b_m = _check_rigid(_matrix(mocap.get("T_B_M", np.eye(4).tolist()), path,
                                         f"{key}.mocap.T_B_M", (4, 4)), path, f"{key}.mocap.T_B_M")
            mocap_cfg = MocapConfig(mocap.get("topic"), rel(mocap.get("file")), mocap.get("format"),
                                    mocap.get("rigid_body"), mocap.get("up_axis", "y"), t_b_m,
                                    mocap.get("position_unit"), mocap.get("quaternion_order"))
        agents[name] = AgentConfig(
            name=name, source=source, source_kind=_source_kind(source), imu=imu_cfg, camera=cam_cfg,
            tags_b=tags, tag_diameter=float(a.get("tag_diameter", DEFAULT_TAG_DIAMETER)), mocap=mocap_cfg,
        )
    bearings = rel(doc.get("bearings"))
    if bearings is not None and not bearings.is_file():
        raise RigError(f"{path}: key bearings: {bearings} does not exist")
    landmarks = doc.get("landmarks")
    lm = np.asarray(landmarks, dtype=float).reshape(-1, 3) if landmarks else None
    return Rig(path=path, gravity=float(doc.get("gravity", 9.81)), clock=doc.get("clock", "common"),
               agents=agents, bearings=bearings, landmarks_w=lm, raw=doc)


def load_dataset_rig(dataset: Path | str) -> Rig:
    """The normalized rig that ``vifuse ingest`` writes into a dataset folder (``OUT/rig.yaml``)."""
    from vifuse_cli.errors import DatasetError

    dataset = Path(dataset)
    if not dataset.is_dir():
        raise DatasetError(f"{dataset}: dataset folder not found (run `vifuse ingest` first)")
    rig_path = dataset / "rig.yaml"
    if not rig_path.is_file():
        raise DatasetError(f"{rig_path}: rig not found (the dataset folder is written by `vifuse ingest`)")
    return load_rig(rig_path)
