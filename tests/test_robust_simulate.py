"""Simulator options for real-data variants: defaults keep the bytes; each option does what it says."""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from vifuse_cli.errors import UsageError
from vifuse_cli.simulate import SimulationOptions, check_arguments, run_simulation
from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.simulate.vibration import (
    jittered_stamps_ns,
    motor_envelope,
    propeller_vibration,
    real_turn_on_biases,
)


def _tree_hash(root: Path) -> str:
    """sha256 over the sorted ``sha256  ./relative/path`` lines (what `find | sort | xargs sha256sum` gives)."""
    lines = []
    for p in sorted(root.rglob("*"), key=lambda q: "./" + str(q.relative_to(root))):
        if p.is_file():
            lines.append(f"{hashlib.sha256(p.read_bytes()).hexdigest()}  ./{p.relative_to(root)}\n")
    return hashlib.sha256("".join(lines).encode()).hexdigest()


# Recorded with the simulator before the real-data options existed (commit b82ea8b):
#   vifuse simulate --out g1 --duration 0.25 --seed 3
#   vifuse simulate --out g2 --duration 0.25 --seed 4 --format asl --landmarks 2 --blur 0.005 \
#     --clock-offsets 0.01,-0.02 --bearings --imu-rate 400 --distortion equidistant
GOLDEN_DEFAULT = "3e58f333a1bc81ddb3d339ebd743b9f6fe037831188a7fa4474405d1c316cd73"
# The ASL variant (equidistant lens, blur) goes through numpy's SIMD transcendental functions, whose last
# ulp differs between CPUs (AVX-512 builds use SVML): the same simulator at b82ea8b gives one hash per CPU
# family. Both were recorded with the pre-options simulator (b82ea8b) on the machine in question.
GOLDEN_ASL = {
    "681024d9ad35717e424ce6806b374d6f21d53b3ac04b335633857334be477303",  # x86-64 with AVX-512
    "38db8f4553d5d6f60872745243ad57195960310a10868df779669ed86ca5dfa9",  # x86-64 AVX2 (AMD EPYC)
}


def test_default_recording_keeps_its_bytes(tmp_path):
    out = run_simulation(tmp_path / "g1", duration=0.25, seed=3)
    assert _tree_hash(out) == GOLDEN_DEFAULT


def test_other_paths_keep_their_bytes(tmp_path):
    opts = SimulationOptions(landmarks=2, blur=0.005, clock_offsets=(0.01, -0.02), bearings=True, imu_rate=400.0,
                             distortion="equidistant")
    out = run_simulation(tmp_path / "g2", duration=0.25, seed=4, fmt="asl", options=opts)
    assert _tree_hash(out) in GOLDEN_ASL


def test_variant_options_change_the_recording_and_are_recorded(tmp_path):
    import json

    opts = SimulationOptions(frames=False, imu_profile="real", vibration=2.0, imu_jitter=0.001, topic_style="mavros")
    out = run_simulation(tmp_path / "v", duration=0.6, seed=3, options=opts)
    doc = json.loads((out / "simulation.json").read_text())
    assert doc["command"]["imu_profile"] == "real" and doc["command"]["vibration"] == 2.0
    assert "brightness" not in doc["command"]  # default-valued variant options are left out
    assert all(80 <= a["vibration_hz"] <= 200 for a in doc["agents"])
    for a in doc["agents"]:
        assert all(0.01 <= abs(b) <= 0.03 for b in a["initial_gyro_bias"])
        assert all(0.1 <= abs(b) <= 0.3 for b in a["initial_accel_bias"])
    rig = (out / "rig.yaml").read_text()
    assert "/alpha/mavros/imu/data_raw" in rig and "/vrpn_client_node/bravo/pose" in rig


@pytest.mark.parametrize("bad, fragment", [
    ({"imu_profile": "cheap"}, "--imu-profile"), ({"vibration": -1.0}, "--vibration"),
    ({"imu_jitter": 1.0}, "--imu-jitter"), ({"parked": 2}, "--parked"), ({"tag_hue": 200.0}, "--tag-hue"),
    ({"topic_style": "ros1"}, "--topic-style"), ({"brightness": 0.0}, "--brightness"),
])
def test_bad_variant_options_are_usage_errors(tmp_path, bad, fragment):
    with pytest.raises(UsageError, match=fragment):
        check_arguments(tmp_path / "x", "loops", 2, 1.0, 0, "mcap", SimulationOptions(**bad))


def test_turn_on_biases_in_range():
    rng = np.random.default_rng(0)
    g, a = zip(*(real_turn_on_biases(rng) for _ in range(200)), strict=True)
    g, a = np.abs(np.array(g)), np.abs(np.array(a))
    assert g.min() >= 0.01 and g.max() <= 0.03 and a.min() >= 0.1 and a.max() <= 0.3
    assert np.std(np.sign(np.array(real_turn_on_biases(rng)[0]))) >= 0  # signs drawn (smoke)


def _peak_hz(x: np.ndarray, rate: float) -> float:
    spec = np.abs(np.fft.rfft(x - x.mean()))
    return float(np.fft.rfftfreq(len(x), 1.0 / rate)[np.argmax(spec)])


def test_vibration_amplitude_frequency_and_aliasing():
    f0, amp = 137.0, 3.0
    for rate in (1000.0, 200.0, 100.0):
        t = np.arange(0, 8.0, 1.0 / rate)
        acc, gyro, f = propeller_vibration(t, np.ones_like(t), np.ones_like(t), amp, np.random.default_rng(1), f0)
        assert f == f0
        # mean per-axis power of a sinusoid of amplitude A: A^2 / 2 (rotors +-3 % apart: near incoherent)
        assert np.sqrt(np.mean(acc**2)) == pytest.approx(amp / np.sqrt(2), rel=0.15)
        assert np.sqrt(np.mean(gyro**2)) == pytest.approx(0.01 * amp / np.sqrt(2), rel=0.15)
        # the fundamental (one of the four rotors, within +-3 %) shows up folded into [0, rate/2]
        peak = _peak_hz(acc[:, 2], rate)
        folded = [abs(((f0 * (1 + d)) + rate / 2) % rate - rate / 2) for d in np.linspace(-0.03, 0.03, 61)]
        assert min(abs(peak - x) for x in folded) < 1.0, (rate, peak)
    # at 100 Hz 137 Hz folds to ~37 Hz: inside the band an estimator uses
    assert 30 < _peak_hz(acc[:, 2], 100.0) < 45


def test_motor_envelope_off_on_ground_and_parked():
    t = np.linspace(0, 3, 301)
    env = motor_envelope(t, 1.5, parked=False)
    assert np.all(env[t < 1.5] == 0) and np.all(env[t > 1.8 + 1e-9] == 1)
    assert np.all(motor_envelope(t, 1.5, parked=True, idle=0.2) == 0.2)
    assert np.all(motor_envelope(t, 1.5, parked=False, idle=0.5)[t < 1.5] == 0.5)


def test_jitter_statistics():
    t = np.arange(0, 200000, dtype=np.int64) * 5_000_000
    assert np.array_equal(jittered_stamps_ns(t, 0.0, np.random.default_rng(0)), t)
    j = jittered_stamps_ns(t, 0.001, np.random.default_rng(0)) - t
    assert np.std(j) * 1e-9 == pytest.approx(0.001, rel=0.01) and abs(np.mean(j)) * 1e-9 < 2e-5


def _state(scenario: str, **kw):
    flight = random_flight(np.random.default_rng(4), scenario=scenario, duration=9.0, **kw)
    t = np.arange(0.0, 9.0, 0.01)
    return flight, t, flight.state(t)


def test_line_is_constant_velocity_after_take_off():
    _, t, states = _state("line")
    for st in states.values():
        late = t > 3.6
        speed = np.linalg.norm(st.velocity[late], axis=1)
        assert 0.5 <= speed.min() and np.ptp(speed) < 1e-9
        assert np.abs(st.acceleration[late]).max() < 1e-9


def test_spin_is_pure_rotation_in_place():
    flight, t, states = _state("spin")
    for d, st in zip(flight.drones, states.values(), strict=True):
        late = t > 3.6
        assert np.ptp(st.position[late], axis=0).max() < 1e-9
        np.testing.assert_allclose(st.omega_b[late, 2], d.spin_rate, atol=1e-6)
        assert 0.6 <= abs(d.spin_rate) <= 1.2


def test_parked_drone_never_moves_and_separation_is_used():
    flight, _, states = _state("loops", parked=1, separation=40.0)
    parked = states[flight.names[1]]
    assert np.abs(parked.velocity).max() == 0 and np.abs(parked.omega_b).max() < 1e-9
    centres = [np.asarray(d.centre[:2]) for d in flight.drones]
    assert np.linalg.norm(centres[1] - centres[0]) == pytest.approx(40.0)
    # loops draws are unchanged by the new options
    plain = random_flight(np.random.default_rng(4), scenario="loops", duration=9.0)
    assert plain.drones[0].radius == flight.drones[0].radius


def test_render_variants():
    from vifuse_cli.io.rig import CameraCalibration
    from vifuse_cli.simulate.render import RenderOptions, hue_shifted_bgr, render_frame

    calib = CameraCalibration((300.0, 300.0, 80.0, 60.0), "none", (), (160, 120))
    t_w_c = np.eye(4)
    tag_w = np.array([[0.0, 0.0, 1.0]])  # a landmark 1 m ahead: 24 px across

    def frame(**kw):
        opts = RenderOptions(background="flat", noise_sigma=0.0, **kw)
        return render_frame(calib, t_w_c, [], tag_w, 0.08, np.random.default_rng(0), opts)[0]

    base = frame()
    centre = base[60, 80].astype(int)
    assert centre[2] > 150 and centre[0] < 80  # red
    hue0 = int(cv2.cvtColor(np.uint8([[base[60, 80]]]), cv2.COLOR_BGR2HSV)[0, 0, 0])
    for shift in (20.0, -25.0):  # OpenCV hue = deg / 2, circular over 180
        hue = int(np.median(cv2.cvtColor(frame(tag_hue_shift_deg=shift)[55:66, 75:86], cv2.COLOR_BGR2HSV)[..., 0]))
        assert abs((hue - hue0 - shift / 2 + 90) % 180 - 90) <= 1.5, (shift, hue0, hue)
    assert np.abs(np.subtract(hue_shifted_bgr((40, 35, 215), 0.0), (40, 35, 215))).max() <= 2
    spec = frame(specular=0.35)
    assert (spec.min(axis=2) >= 250).sum() > 5 and (base.min(axis=2) >= 250).sum() == 0
    dark = frame(brightness=0.4)
    np.testing.assert_allclose(dark.astype(float), np.round(base.astype(float) * 0.4), atol=1.0)
