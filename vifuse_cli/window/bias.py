"""Static-segment detection and IMU bias estimation (pure numpy).

The closed-form solvers assume a known gyro bias; a MEMS gyro's bias (EuRoC: up to 0.08 rad/s)
ruins them. Before take-off the vehicle is still, so there

- the gyro measures its bias: ``b_g = mean(gyro)`` (Earth rate, 7.3e-5 rad/s, is neglected);
- the accelerometer measures ``R_B_W (-g_W) + b_a``: with ``|g|`` known, the bias component along
  gravity is ``(|mean f| - g) u`` with ``u = mean f / |mean f|`` (the horizontal components are not
  separable from the tilt).

A sample is *still* when, in the window of ``window_s`` seconds centred on it, every gyro axis and
every accelerometer axis has a standard deviation below its threshold and ``| |mean f| - g |`` is below
``max_gravity_error``. Thresholds are ``k`` times the per-sample white-noise standard deviation from
the Kalibr densities (``density * sqrt(rate)``), with floors for vibration. The static segment is the
first run of still samples lasting at least ``min_duration_s``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vifuse_cli.errors import UsageError

Array = NDArray[np.float64]
NS = 1e-9


@dataclass(frozen=True)
class StaticSegment:
    """A still interval ``[start_ns, end_ns]`` and the statistics measured in it."""

    start_ns: int
    end_ns: int
    n_samples: int
    gyro_mean: tuple[float, float, float]
    accel_mean: tuple[float, float, float]
    gyro_std: float  # max over axes, rad/s
    accel_std: float  # max over axes, m/s^2
    gyro_threshold: float
    accel_threshold: float

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) * NS

    def as_dict(self) -> dict:
        d = asdict(self)
        d["duration_s"] = self.duration_s
        return d


@dataclass(frozen=True)
class BiasChoice:
    """The bias subtracted from one agent's IMU, where it came from and why."""

    gyro_bias: tuple[float, float, float]
    gyro_source: str  # static | zero | given
    gyro_reason: str
    accel_bias: tuple[float, float, float]
    accel_source: str  # static | zero | given
    accel_reason: str
    static_segment: StaticSegment | None

    def as_dict(self) -> dict:
        d = asdict(self)
        d["static_segment"] = self.static_segment.as_dict() if self.static_segment else None
        return d


def _rolling_std(x: Array, half: int) -> Array:
    """Standard deviation of each column over the centred window [i - half, i + half] (clipped)."""
    n = x.shape[0]
    c1 = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x - x.mean(axis=0), axis=0)])
    xc = x - x.mean(axis=0)
    c2 = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(xc * xc, axis=0)])
    lo = np.clip(np.arange(n) - half, 0, n)
    hi = np.clip(np.arange(n) + half + 1, 0, n)
    cnt = (hi - lo)[:, None]
    mean = (c1[hi] - c1[lo]) / cnt
    var = (c2[hi] - c2[lo]) / cnt - mean * mean
    return np.sqrt(np.maximum(var, 0.0))


def detect_static_segment(t_ns: ArrayLike, gyro: ArrayLike, accel: ArrayLike, gravity: float,
                          gyro_noise_density: float, accel_noise_density: float, window_s: float = 0.5,
                          min_duration_s: float = 1.0, k_sigma: float = 5.0, gyro_floor: float = 0.01,
                          accel_floor: float = 0.1, max_gravity_error: float = 0.5) -> StaticSegment | None:
    """The first still segment of at least ``min_duration_s`` (module docstring), or None."""
    t = np.asarray(t_ns, dtype=np.int64)
    w = np.asarray(gyro, dtype=float)
    f = np.asarray(accel, dtype=float)
    n = t.shape[0]
    if n < 3:
        return None
    dt = float(np.median(np.diff(t))) * NS
    rate = 1.0 / dt
    gyro_thr = max(k_sigma * gyro_noise_density * np.sqrt(rate), gyro_floor)
    accel_thr = max(k_sigma * accel_noise_density * np.sqrt(rate), accel_floor)
    half = max(1, round(0.5 * window_s / dt))
    gstd = _rolling_std(w, half).max(axis=1)
    astd = _rolling_std(f, half)
    fmean_norm = np.linalg.norm(_rolling_mean(f, half), axis=1)
    still = (gstd < gyro_thr) & (astd.max(axis=1) < accel_thr) & (np.abs(fmean_norm - gravity) < max_gravity_error)
    if not still.any():
        return None
    edges = np.diff(np.concatenate([[0], still.astype(np.int8), [0]]))
    starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0] - 1
    for s, e in zip(starts, ends, strict=True):
        if (t[e] - t[s]) * NS >= min_duration_s:
            seg = slice(s, e + 1)
            return StaticSegment(
                start_ns=int(t[s]), end_ns=int(t[e]), n_samples=int(e - s + 1),
                gyro_mean=tuple(float(x) for x in w[seg].mean(axis=0)),  # type: ignore[arg-type]
                accel_mean=tuple(float(x) for x in f[seg].mean(axis=0)),  # type: ignore[arg-type]
                gyro_std=float(w[seg].std(axis=0).max()), accel_std=float(f[seg].std(axis=0).max()),
                gyro_threshold=float(gyro_thr), accel_threshold=float(accel_thr),
            )
    return None


def _rolling_mean(x: Array, half: int) -> Array:
    n = x.shape[0]
    c1 = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
    lo = np.clip(np.arange(n) - half, 0, n)
    hi = np.clip(np.arange(n) + half + 1, 0, n)
    return (c1[hi] - c1[lo]) / (hi - lo)[:, None]


def accel_bias_along_gravity(accel_mean: ArrayLike, gravity: float) -> Array:
    """``(|mean f| - g) u``, ``u = mean f / |mean f|``: the accelerometer bias component along gravity."""
    m = np.asarray(accel_mean, dtype=float)
    norm = float(np.linalg.norm(m))
    return (norm - gravity) * m / norm


def parse_bias_option(value: str, option: str) -> tuple[str, Array | None]:
    """``static`` | ``zero`` | ``x,y,z`` -> (kind, vector or None); UsageError naming the option otherwise."""
    v = value.strip().lower()
    if v in ("static", "zero"):
        return v, None
    parts = [p for p in v.replace(" ", "").split(",") if p]
    try:
        vec = np.array([float(p) for p in parts])
    except ValueError:
        vec = np.zeros(0)
    if vec.shape != (3,) or not np.all(np.isfinite(vec)):
        raise UsageError(f"{option} {value!r}: expected static, zero or three comma-separated numbers x,y,z")
    return "given", vec


def choose_bias(gyro_option: str, accel_option: str, segment: StaticSegment | None,
                gravity: float) -> BiasChoice:
    """Resolve ``--gyro-bias`` / ``--accel-bias`` for one agent given its static segment (or None)."""
    gkind, gvec = parse_bias_option(gyro_option, "--gyro-bias")
    akind, avec = parse_bias_option(accel_option, "--accel-bias")
    where = (f"static segment {segment.duration_s:.2f} s ({segment.n_samples} samples, gyro std "
             f"{segment.gyro_std:.4f} < {segment.gyro_threshold:.4f} rad/s, accel std "
             f"{segment.accel_std:.3f} < {segment.accel_threshold:.3f} m/s^2)") if segment else ""
    none = "no static segment found (no still run of >= 1 s): bias assumed zero"
    if gkind == "given":
        gb, gsrc, grs = gvec, "given", "--gyro-bias given on the command line"
    elif gkind == "zero":
        gb, gsrc, grs = np.zeros(3), "zero", "--gyro-bias zero"
    elif segment is not None:
        gb, gsrc, grs = np.asarray(segment.gyro_mean), "static", f"mean gyro over the {where}"
    else:
        gb, gsrc, grs = np.zeros(3), "zero", none
    if akind == "given":
        ab, asrc, ars = avec, "given", "--accel-bias given on the command line"
    elif akind == "zero":
        ab, asrc, ars = np.zeros(3), "zero", "--accel-bias zero"
    elif segment is not None:
        ab = accel_bias_along_gravity(segment.accel_mean, gravity)
        excess = float(np.linalg.norm(segment.accel_mean)) - gravity
        asrc, ars = "static", f"component along gravity (|mean f| - g = {excess:+.4f} m/s^2) over the {where}"
    else:
        ab, asrc, ars = np.zeros(3), "zero", none
    return BiasChoice(tuple(float(x) for x in gb), gsrc, grs,  # type: ignore[arg-type]
                      tuple(float(x) for x in ab), asrc, ars, segment)  # type: ignore[arg-type]
