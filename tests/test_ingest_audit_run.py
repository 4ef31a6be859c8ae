"""`vifuse run` end to end on a recording as a driver that never stamps its IMU messages writes it
(``header.stamp`` = 0): before the audit, ingest kept one IMU sample per agent and the window stage
stopped with "only 1 IMU samples"."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from conftest import run_cli  # noqa: E402

from vifuse_cli.io import ros2_msgs as R  # noqa: E402

pytestmark = pytest.mark.slow


def _to_dict(o):
    if hasattr(o, "__slots__"):
        return {k: _to_dict(getattr(o, k)) for k in o.__slots__}
    if isinstance(o, list):
        return [_to_dict(x) for x in o]
    return o


def test_run_on_a_recording_with_unstamped_imu_messages(tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    rec = tmp_path / "rec"
    r = run_cli("simulate", "--out", rec, "--duration", "6", "--seed", "5", "--no-frames", "--bearings")
    assert r.returncode == 0, r.stderr
    with (rec / "flight.mcap").open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        msgs = [(m.log_time, c.topic, s.name, _to_dict(d))
                for s, c, m, d in reader.iter_decoded_messages(log_time_order=True)]
    unstamped = 0
    for _, _, ty, d in msgs:
        if ty == R.IMU:
            d["header"]["stamp"] = {"sec": 0, "nanosec": 0}
            unstamped += 1
    with R.McapRecorder(rec / "flight.mcap") as out:
        for log_t, topic, ty, d in msgs:
            out.write(topic, ty, d, log_t)
    result = run_cli("run", rec / "rig.yaml", "--out", tmp_path / "out", "--workers", "1")
    assert result.returncode == 0, result.stderr[-2000:]
    assert "header.stamp = 0" in result.stderr
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert sum(manifest["repaired"]["zero_header_stamp_log_time_used"].values()) == unstamped
    assert sum(s["rows"] for k, s in manifest["streams"].items() if k.endswith("/imu")) == unstamped
    summary = json.loads((tmp_path / "out" / "evaluation" / "summary.json").read_text())
    ml = summary["solvers"]["coop"]["ml"]
    assert ml["windows"] >= 3 and ml["solved"] == ml["windows"]
