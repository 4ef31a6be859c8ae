"""Mocap files with the wrong units or quaternion order (issue: evaluate gave wrong truth with exit 0).

Each recording is an ASL folder written from a simulated flight (IMU with noise, 120 Hz mocap with noise),
then broken the way writers break pose files: positions in millimetres under EuRoC's ``[m]`` header,
or ``x, y, z, w`` under EuRoC's w-first names. Before, ingest read both as they stood: the mocap table was
off by a factor 1000 (or by a different rotation per sample), and evaluate computed its truth from it.
Now ingest checks the file against the IMU, converts what the data show clearly, warns naming the file,
and never changes a clean recording (loops, hover, spin, a drone parked on the ground).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from tests.conftest import assert_user_error, run_cli
from vifuse_cli.evaluate.truth import make_track
from vifuse_cli.geometry import matrix_to_quat, so3_exp
from vifuse_cli.io.asl import GROUNDTRUTH_HEADER, IMU_HEADER, VICON_HEADER
from vifuse_cli.io.ingest import ingest
from vifuse_cli.simulate.trajectory import random_flight

T0 = 1_403_636_579_000_000_000
GRAVITY = 9.81


def _flight(scenario: str, seed: int = 3, duration: float = 20.0):
    rng = np.random.default_rng(seed)
    parked = 1 if scenario == "parked" else 0
    return random_flight(rng, "loops" if parked else scenario, n_agents=2, duration=duration, parked=parked)


def write_asl(root: Path, scenario: str = "loops", *, agent_index: int = 0, scale: float = 1.0,
              quat_columns: str = "wxyz", mocap_shift_s: float = 0.0, mocap: str = "groundtruth",
              t_b_m: np.ndarray | None = None, seed: int = 3) -> dict:
    """An ASL mav0 folder: imu0 (200 Hz, EuRoC-like noise) and a ground-truth / vicon0 / mocap0 CSV (120 Hz,
    0.3 mm and 1 mrad noise) of one drone of a simulated flight. ``scale`` multiplies the positions written,
    ``quat_columns`` is what the four quaternion columns (named w, x, y, z) really hold. Returns the truth."""
    flight = _flight(scenario, seed)
    name = flight.names[agent_index]
    rng = np.random.default_rng(seed + 100)
    mav0 = root / "mav0"
    (mav0 / "imu0").mkdir(parents=True)
    t_imu = np.arange(0.0, flight.duration, 1 / 200.0)
    st = flight.state(t_imu)[name]
    gyro = st.omega_b + rng.normal(size=st.omega_b.shape) * 1.7e-4 * np.sqrt(200) + [0.003, -0.002, 0.001]
    accel = st.specific_force_b(GRAVITY) + rng.normal(size=st.omega_b.shape) * 2e-3 * np.sqrt(200) + [0.05, 0, -0.03]
    rows = np.column_stack([gyro, accel])
    lines = [IMU_HEADER] + [f"{T0 + round(t * 1e9)}," + ",".join(f"{v:.9g}" for v in r) for t, r in zip(t_imu, rows, strict=True)]
    (mav0 / "imu0" / "data.csv").write_text("\n".join(lines) + "\n")
    t_m = np.arange(0.0, flight.duration, 1 / 120.0)
    sm = flight.state(t_m)[name]
    tbm = np.eye(4) if t_b_m is None else t_b_m
    r_w_m = sm.rotation @ tbm[:3, :3] @ so3_exp(rng.normal(size=(t_m.size, 3)) * 1e-3)
    p_w_m = sm.position + sm.rotation @ tbm[:3, 3] + rng.normal(size=(t_m.size, 3)) * 3e-4
    q = matrix_to_quat(r_w_m)  # xyzw
    held = q[:, [3, 0, 1, 2]] if quat_columns == "wxyz" else q
    folder = {"groundtruth": "state_groundtruth_estimate0", "vicon": "vicon0", "mocap0": "mocap0"}[mocap]
    (mav0 / folder).mkdir()
    header = GROUNDTRUTH_HEADER if mocap == "groundtruth" else VICON_HEADER
    extra = ",0,0,0,0,0,0,0,0,0" if mocap == "groundtruth" else ""
    stamps = T0 + np.round((t_m + mocap_shift_s) * 1e9).astype(np.int64)
    lines = [header] + [f"{s}," + ",".join(f"{v:.9g}" for v in (*(p * scale), *qq)) + extra
                        for s, p, qq in zip(stamps, p_w_m, held, strict=True)]
    (mav0 / folder / "data.csv").write_text("\n".join(lines) + "\n")
    if mocap != "groundtruth" and t_b_m is not None:
        (mav0 / folder / "sensor.yaml").write_text(
            "sensor_type: visual-inertial\nT_BS:\n  cols: 4\n  rows: 4\n  data: " + str(tbm.ravel().tolist()) + "\n")
    return {"t_ns": stamps, "position": p_w_m, "quat": q}


def write_rig(root: Path, agent: dict, clock: str = "common") -> Path:
    path = root / "rig.yaml"
    path.write_text(yaml.safe_dump({"vifuse_rig": 1, "gravity": GRAVITY, "clock": clock,
                                    "agents": {"alpha": {"source": ".", "imu": {}, "mocap": {}, **agent}}}))
    return path


def _mocap_table(out: Path) -> pd.DataFrame:
    return pd.read_parquet(out / "mocap.parquet").sort_values("t_ns").reset_index(drop=True)


def _assert_mocap_is(out: Path, truth: dict) -> None:
    m = _mocap_table(out)
    assert m.t_ns.tolist() == truth["t_ns"].tolist()
    np.testing.assert_allclose(m[["px", "py", "pz"]].to_numpy(), truth["position"], atol=1e-8)
    q = m[["qx", "qy", "qz", "qw"]].to_numpy()
    np.testing.assert_allclose(np.abs(np.sum(q * truth["quat"], axis=1)), 1.0, atol=1e-7)


def _manifest(out: Path) -> dict:
    return json.loads((out / "manifest.json").read_text())


@pytest.mark.parametrize("scenario", ["loops", "hover", "spin"])
def test_millimetre_positions_are_converted_and_warned(tmp_path, scenario):
    """Positions in mm under the EuRoC ``[m]`` header: before, the mocap table (and the truth) was 1000x
    too large, exit 0. Now: converted to metres, a warning names the file and the rig key."""
    truth = write_asl(tmp_path / "rec", scenario, scale=1000.0)
    out = ingest(write_rig(tmp_path, {"source": "rec"}), tmp_path / "out")
    _assert_mocap_is(out, truth)
    m = _manifest(out)
    assert m["repaired"]["position_unit_mm_to_m"] == {"alpha/mocap": len(truth["t_ns"])}
    warning = next(w for w in m["warnings"] if "not metres" in w)
    assert "state_groundtruth_estimate0/data.csv" in warning and "agents.alpha.mocap.position_unit: mm" in warning
    assert yaml.safe_load((out / "rig.yaml").read_text())["agents"]["alpha"]["mocap"]["position_unit"] == "mm"


def test_centimetre_positions_and_a_mocap_on_its_own_clock(tmp_path):
    """cm, with the mocap 0.3 s off the IMU (``clock: per-agent``, within the window stage's +-0.5 s): the
    clocks are aligned on the rate magnitudes first, then cm is told from mm by the per-sample test."""
    truth = write_asl(tmp_path / "rec", "loops", scale=100.0, mocap_shift_s=0.3)
    out = ingest(write_rig(tmp_path, {"source": "rec"}, clock="per-agent"), tmp_path / "out")
    _assert_mocap_is(out, truth)
    assert _manifest(out)["repaired"]["position_unit_cm_to_m"] == {"alpha/mocap": len(truth["t_ns"])}


def test_not_metres_but_cm_or_mm_undecidable_is_one_line_exit_3(tmp_path):
    """Mocap stamped on a clock that does not overlap the IMU's (1000 s off): not metres is still clear (the
    magnitudes need no clock), but cm and mm differ only by second-order terms on a level loop: a one-line
    error naming the file and the rig key, exit 3, instead of a guess."""
    write_asl(tmp_path / "rec", "loops", scale=100.0, mocap_shift_s=1000.0)
    r = run_cli("ingest", write_rig(tmp_path, {"source": "rec"}, clock="per-agent"), "--out", tmp_path / "out")
    assert_user_error(r, 3, "state_groundtruth_estimate0/data.csv", "not in metres",
                      "agents.alpha.mocap.position_unit")
    rig = write_rig(tmp_path, {"source": "rec", "mocap": {"position_unit": "cm"}}, clock="per-agent")
    assert run_cli("ingest", rig, "--out", tmp_path / "out").returncode == 0


@pytest.mark.parametrize("scenario, agent_index", [("loops", 0), ("loops", 1), ("hover", 1), ("spin", 0),
                                                   ("parked", 1)])
def test_x_first_quaternions_under_w_first_names_are_reordered(tmp_path, scenario, agent_index):
    """x, y, z, w written in EuRoC's q_RS_w, q_RS_x ... columns: before, every orientation was wrong (a level
    drone read upside down or on its side). Now the gyro and the accelerometer decide, with a warning: on a
    hover and on a drone parked on the ground (no rotation: the gravity test alone) too."""
    truth = write_asl(tmp_path / "rec", scenario, agent_index=agent_index, quat_columns="xyzw")
    out = ingest(write_rig(tmp_path, {"source": "rec"}), tmp_path / "out")
    _assert_mocap_is(out, truth)
    m = _manifest(out)
    assert m["repaired"]["quaternion_order_xyzw_not_wxyz"] == {"alpha/mocap": len(truth["t_ns"])}
    warning = next(w for w in m["warnings"] if "quaternion columns" in w)
    assert "state_groundtruth_estimate0/data.csv" in warning and "quaternion_order: xyzw" in warning


def test_both_faults_in_a_vicon_file_with_a_rotated_marker_body(tmp_path):
    """vicon0 with its sensor.yaml T_BS (the marker body rotated 90 deg about z and offset): mm and x-first
    together; the checks use T_B_M, and the truth built from the table is the flight's."""
    t_b_m = np.eye(4)
    t_b_m[:3, :3] = so3_exp([0.0, 0.0, np.pi / 2])
    t_b_m[:3, 3] = [0.05, 0.0, 0.03]
    truth = write_asl(tmp_path / "rec", "loops", scale=1000.0, quat_columns="xyzw", mocap="vicon", t_b_m=t_b_m)
    out = ingest(write_rig(tmp_path, {"source": "rec"}), tmp_path / "out")
    _assert_mocap_is(out, truth)
    m = _mocap_table(out)
    track = make_track("alpha", m.t_ns, m[["px", "py", "pz"]], m[["qx", "qy", "qz", "qw"]], t_b_m)
    exact = _flight("loops").state(track.times - T0 * 1e-9)["drone0"]
    assert np.abs(track.position - exact.position).max() < 2e-3
    assert np.degrees(np.arccos(np.clip((np.einsum("nij,nij->n", track.rotation, exact.rotation) - 1) / 2, -1, 1))).max() < 0.5


@pytest.mark.parametrize("scenario", ["loops", "hover", "spin", "parked"])
@pytest.mark.parametrize("mocap", ["groundtruth", "mocap0"])
def test_clean_recordings_are_not_changed(tmp_path, scenario, mocap):
    """No false alarm: metres and w-first, as the header says, for every motion including a drone that never
    leaves the ground (where neither check has evidence); TUM-VI's mocap0/ folder is read as mocap."""
    truth = write_asl(tmp_path / "rec", scenario, mocap=mocap)
    out = ingest(write_rig(tmp_path, {"source": "rec"}), tmp_path / "out")
    _assert_mocap_is(out, truth)
    m = _manifest(out)
    assert not any(k.startswith(("position_unit", "quaternion_order")) for k in m["repaired"])
    assert not any("not metres" in w or "quaternion" in w for w in m["warnings"])


def test_the_rig_keys_say_it_and_are_not_second_guessed(tmp_path):
    """``mocap.position_unit`` / ``mocap.quaternion_order`` in the rig: applied as given, no check, no warning
    (a mocap file in a CSV source, next to an IMU CSV)."""
    truth = write_asl(tmp_path / "rec", "loops", scale=1000.0, quat_columns="xyzw")
    mav0 = tmp_path / "rec" / "mav0"
    agent = {"source": "rec/mav0/imu0/data.csv", "imu": {"file": "rec/mav0/imu0/data.csv"},
             "mocap": {"file": "rec/mav0/state_groundtruth_estimate0/data.csv", "position_unit": "mm",
                       "quaternion_order": "xyzw"}}
    out = ingest(write_rig(tmp_path, agent), tmp_path / "out")
    _assert_mocap_is(out, truth)
    m = _manifest(out)
    assert not any("not metres" in w or "quaternion columns" in w for w in m["warnings"])
    assert (mav0 / "imu0" / "data.csv").is_file()


def test_a_wrong_t_b_m_rotation_is_named_not_repaired(tmp_path):
    """The mocap body is rotated 90 deg in B but the rig says identity: neither quaternion order fits the gyro;
    nothing is changed and the warning names T_B_M."""
    t_b_m = np.eye(4)
    t_b_m[:3, :3] = so3_exp([np.pi / 2, 0.0, 0.0])
    write_asl(tmp_path / "rec", "loops", t_b_m=t_b_m)
    mocap_file = "rec/mav0/state_groundtruth_estimate0/data.csv"
    agent = {"imu": {"file": "rec/mav0/imu0/data.csv"}, "source": "rec/mav0/imu0/data.csv",
             "mocap": {"file": mocap_file}}
    out = ingest(write_rig(tmp_path, agent), tmp_path / "out")
    m = _manifest(out)
    assert "quaternion_order_xyzw_not_wxyz" not in m["repaired"]
    assert any("neither quaternion order" in w and "T_B_M" in w for w in m["warnings"])


def test_pose_csv_with_other_column_names(tmp_path):
    """A pose CSV naming its columns ``t,x,y,z,qx,qy,qz,qw`` (x first, by name): read by the names."""
    truth = write_asl(tmp_path / "rec", "loops")
    gt = tmp_path / "rec" / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    rows = [line.split(",") for line in gt.read_text().splitlines()[1:]]
    lines = ["t,x,y,z,qx,qy,qz,qw"] + [",".join([r[0], *r[1:4], r[5], r[6], r[7], r[4]]) for r in rows]
    other = tmp_path / "poses.csv"
    other.write_text("\n".join(lines) + "\n")
    out = ingest(write_rig(tmp_path, {"source": "rec", "mocap": {"file": "poses.csv"}}), tmp_path / "out")
    _assert_mocap_is(out, truth)


def test_unreadable_pose_header_is_one_line_exit_3(tmp_path):
    write_asl(tmp_path / "rec", "loops")
    bad = tmp_path / "poses.csv"
    bad.write_text("time,a,b,c\n1,2,3,4\n")
    r = run_cli("ingest", write_rig(tmp_path, {"source": "rec", "mocap": {"file": "poses.csv"}}), "--out",
                tmp_path / "out")
    assert_user_error(r, 3, "poses.csv", "line 1", "expected a pose CSV header")


def test_unit_misfits_are_what_the_docstring_says():
    """The metre reading of a clean 120 Hz, 0.3 mm recording misfits by well under UNIT_ACCEPT; read as mm by
    far more than UNIT_REJECT (so the thresholds are not near the data)."""
    from vifuse_cli.io import mocap_checks

    flight = _flight("hover")
    t = np.arange(0.0, flight.duration, 1 / 200.0)
    st = flight.state(t)["drone0"]
    imu = mocap_checks.ImuSamples(T0 + np.round(t * 1e9).astype(np.int64), st.omega_b, st.specific_force_b(GRAVITY))
    tm = np.arange(0.0, flight.duration, 1 / 120.0)
    p = flight.state(tm)["drone0"].position + np.random.default_rng(0).normal(size=(tm.size, 3)) * 3e-4
    t_ns = T0 + np.round(tm * 1e9).astype(np.int64)
    clean = mocap_checks.position_unit_misfits(t_ns, p, imu, GRAVITY, True)
    in_mm = mocap_checks.position_unit_misfits(t_ns, p * 1000, imu, GRAVITY, True)
    assert clean["m"] < 0.3 * mocap_checks.UNIT_ACCEPT
    assert in_mm["m"] > 3 * mocap_checks.UNIT_REJECT and in_mm["mm"] < 0.3 * mocap_checks.UNIT_ACCEPT
    assert mocap_checks.decide_position_unit(clean) is None and mocap_checks.decide_position_unit(in_mm) == "mm"


def test_a_body_that_never_turns_cannot_show_its_quaternion_order(tmp_path):
    """A hover at a constant heading near 0 (gyro ~0, so no gyro test): the misread order is a level body
    turned 180 deg about z, which gravity cannot see. Nothing is guessed: the file is read as its header
    says, without a warning (the README asks for ``quaternion_order`` in that case)."""
    from vifuse_cli.io import mocap_checks

    truth = write_asl(tmp_path / "rec", "hover", agent_index=0, quat_columns="xyzw")
    out = ingest(write_rig(tmp_path, {"source": "rec"}), tmp_path / "out")
    m = _manifest(out)
    assert not any(k.startswith("quaternion_order") for k in m["repaired"])
    q = _mocap_table(out)[["qx", "qy", "qz", "qw"]].to_numpy()
    np.testing.assert_allclose(q, mocap_checks.other_order(truth["quat"], "xyzw"), atol=1e-8)  # as the header says


def test_other_order_is_the_other_reading_of_the_same_columns():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(5, 4))
    from vifuse_cli.io import mocap_checks

    for read_as in ("wxyz", "xyzw"):
        back = "xyzw" if read_as == "wxyz" else "wxyz"
        np.testing.assert_array_equal(mocap_checks.other_order(mocap_checks.other_order(q, read_as), back), q)
    columns = q  # four file columns; read as w, x, y, z -> xyzw (c1, c2, c3, c0); the other reading is (c0..c3)
    np.testing.assert_array_equal(mocap_checks.other_order(columns[:, [1, 2, 3, 0]], "wxyz"), columns)
