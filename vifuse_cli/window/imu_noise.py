"""The IMU's white-noise level as the flight shows it, next to the one the rig states (pure numpy).

The rig's Kalibr densities describe the sensor on a bench. In flight an IMU also sees the propellers'
vibration (80-200 Hz and harmonics, metres per second squared at the accelerometer). Sampled without an
anti-aliasing filter at 100-400 Hz it folds down into the band the estimators integrate: at 100 Hz the
accelerometer error density in 0.5-15 Hz is 0.2-0.5 m/s^2/sqrt(Hz), 100-250 x the stated 2e-3
(``--imu-profile real --vibration 3 --imu-rate 100``), and the coop ``ml`` covariance, which trusts the stated
density, was 20 x too small in velocity (normalized error squared 360 for an expected 3).

What the window stage can measure is the IMU signal in a band above any motion a drone's body makes and
below the rates at which well-sampled vibration lives: ``NOISE_BAND_HZ`` (5-40 Hz, capped at 0.8 x the
Nyquist rate). A smooth trajectory has no power there (after removing a cubic per block), white noise has its
flat density, and aliased vibration lands there as readily as in the low band that matters (its folded
frequencies are spread over 0 .. Nyquist). The white-equivalent density ``sqrt(PSD / 2)`` (one-sided PSD) is
measured per block of ``NOISE_BLOCK_S``; the flight's level is the median over the blocks (robust to a
take-off transient: real motion in one block). :func:`effective_noise` uses it in place of the stated density
when it is more than ``INFLATE_RATIO`` x larger
(else the stated value is kept exactly: a bench-like IMU keeps its rig model); the random walks stay as stated.
Coop and single-agent windows both get that model (build.py), and carry the measured level itself in their
``measured_*_noise_density_i`` diagnostics (single ``ml`` then skips its own in-window estimate).

Well-sampled vibration (a 1000 Hz IMU: the 80-400 Hz lines are above the band) and a clean IMU (EuRoC-like
white noise: measured density = stated) change nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vifuse_cli.solvers.problem import ImuNoiseParams

Array = NDArray[np.float64]
NS = 1e-9
NOISE_BAND_HZ = (5.0, 40.0)  # above a drone's motion; a 1000 Hz IMU's well-sampled vibration (>= 80 Hz) is above it
BAND_NYQUIST_FRACTION = 0.8  # the band ends below this fraction of the Nyquist rate (anti-alias roll-off)
NOISE_BLOCK_S = 2.0  # block length: 0.5 Hz resolution, the band's lower edge 10 bins away from the motion
DETREND_DEGREE = 3  # polynomial removed per block (the trajectory's slow motion) before the Hann window
INFLATE_RATIO = 2.0  # measured / stated density above which the measured density replaces the stated one
MIN_BLOCK_SAMPLES = 32  # fewer samples than this in a block: no measurement there


@dataclass(frozen=True)
class MeasuredNoise:
    """White-equivalent noise densities measured in the flight, per block of ``NOISE_BLOCK_S``.

    ``start_ns`` / ``end_ns`` (m,) block spans; ``gyro_density`` (rad/s/sqrt(Hz)) and ``accel_density``
    (m/s^2/sqrt(Hz)) (m,) each, the mean over the three axes and the band's frequency bins of the one-sided
    PSD, as ``sqrt(PSD / 2)`` (the Kalibr convention: white noise of density q has a one-sided PSD 2 q^2).
    ``band_hz`` the band used."""

    start_ns: NDArray[np.int64]
    end_ns: NDArray[np.int64]
    gyro_density: Array
    accel_density: Array
    band_hz: tuple[float, float]

    def __len__(self) -> int:
        return int(len(self.start_ns))

    def level(self) -> tuple[float, float]:
        """(gyro, accel) density of the flight: the median over the blocks (a take-off transient or a manoeuvre
        puts real motion into one block's band; vibration is in most of them)."""
        return float(np.nanmedian(self.gyro_density)), float(np.nanmedian(self.accel_density))


def _band_density(x: Array, rate_hz: float, band: tuple[float, float]) -> float:
    """sqrt(mean one-sided PSD / 2) of the columns of ``x`` (n, 3) over ``band``: cubic removed, Hann window."""
    n = x.shape[0]
    s = np.linspace(-1.0, 1.0, n)
    basis = np.vander(s, DETREND_DEGREE + 1)
    coef, *_ = np.linalg.lstsq(basis, x, rcond=None)
    resid = x - basis @ coef
    win = np.hanning(n)
    spec = np.fft.rfft(resid * win[:, None], axis=0)
    freqs = np.fft.rfftfreq(n, 1.0 / rate_hz)
    psd = 2.0 * np.abs(spec) ** 2 / (rate_hz * np.sum(win**2))  # one-sided, per axis
    sel = (freqs >= band[0]) & (freqs <= band[1])
    if not np.any(sel):
        return float("nan")
    return float(np.sqrt(np.mean(psd[sel]) / 2.0))


def measure_noise(t_ns: ArrayLike, gyro: ArrayLike, accel: ArrayLike, block_s: float = NOISE_BLOCK_S,
                  band_hz: tuple[float, float] = NOISE_BAND_HZ) -> MeasuredNoise | None:
    """Per-block white-equivalent densities of one IMU (module docstring); None when the rate is too low for
    the band (Nyquist fraction below its lower edge) or the flight shorter than one block.

    The samples are taken as uniformly spaced at the median interval (stamp jitter of a few ms does not move
    a 5-40 Hz measurement); blocks do not overlap."""
    t = np.asarray(t_ns, dtype=np.int64)
    g = np.asarray(gyro, dtype=float)
    f = np.asarray(accel, dtype=float)
    if len(t) < MIN_BLOCK_SAMPLES:
        return None
    dt = float(np.median(np.diff(t))) * NS
    if not dt > 0:
        return None
    rate = 1.0 / dt
    band = (band_hz[0], min(band_hz[1], BAND_NYQUIST_FRACTION * 0.5 * rate))
    if band[1] <= band[0]:
        return None
    per_block = max(MIN_BLOCK_SAMPLES, int(round(block_s * rate)))
    m = len(t) // per_block
    if m == 0:
        return None
    starts, ends, gd, ad = [], [], [], []
    for k in range(m):
        sl = slice(k * per_block, (k + 1) * per_block)
        starts.append(int(t[sl.start]))
        ends.append(int(t[sl.stop - 1]))
        gd.append(_band_density(g[sl], rate, band))
        ad.append(_band_density(f[sl], rate, band))
    return MeasuredNoise(np.array(starts, np.int64), np.array(ends, np.int64), np.array(gd), np.array(ad), band)


def effective_noise(stated: ImuNoiseParams, measured: MeasuredNoise | None) -> ImuNoiseParams:
    """The noise model of the agent's windows: ``stated`` with each white-noise density replaced by the
    flight's measured level (:meth:`MeasuredNoise.level`) when that is more than ``INFLATE_RATIO`` x larger
    (module docstring); ``stated`` itself otherwise."""
    if measured is None or len(measured) == 0:
        return stated
    gyro, accel = measured.level()
    changes = {}
    if np.isfinite(gyro) and gyro > INFLATE_RATIO * stated.gyro_noise_density:
        changes["gyro_noise_density"] = gyro
    if np.isfinite(accel) and accel > INFLATE_RATIO * stated.accel_noise_density:
        changes["accel_noise_density"] = accel
    return replace(stated, **changes) if changes else stated


def noise_summary(stated: ImuNoiseParams, measured: MeasuredNoise | None) -> dict:
    """What the manifest records per agent: the band, the stated densities and the measured ones (median and
    largest over the blocks, and how many blocks exceed ``INFLATE_RATIO`` x the stated value)."""
    out: dict = {"stated_gyro_noise_density": stated.gyro_noise_density,
                 "stated_accel_noise_density": stated.accel_noise_density, "inflate_ratio": INFLATE_RATIO}
    if measured is None or len(measured) == 0:
        out["measured"] = None
        return out
    out["measured"] = {
        "band_hz": list(measured.band_hz), "block_s": float((measured.end_ns[0] - measured.start_ns[0]) * NS),
        "blocks": len(measured),
        "gyro_density_median": float(np.nanmedian(measured.gyro_density)),
        "gyro_density_max": float(np.nanmax(measured.gyro_density)),
        "accel_density_median": float(np.nanmedian(measured.accel_density)),
        "accel_density_max": float(np.nanmax(measured.accel_density)),
        "gyro_blocks_inflated": int(np.sum(measured.gyro_density > INFLATE_RATIO * stated.gyro_noise_density)),
        "accel_blocks_inflated": int(np.sum(measured.accel_density > INFLATE_RATIO * stated.accel_noise_density)),
    }
    return out


__all__ = ["MeasuredNoise", "effective_noise", "measure_noise", "noise_summary"]
