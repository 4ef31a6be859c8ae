"""The bundled sample recording is what its README and pipelines/make_sample_data.sh say it is."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from mcap.reader import make_reader

from vifuse_cli.io.rig import load_rig

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / "sample_data"

pytestmark = pytest.mark.skipif(not (SAMPLE / "rig.yaml").is_file(), reason="sample_data not generated")


def _options(text: str) -> dict[str, str]:
    """``--key value`` pairs of the `vifuse simulate` command in a text."""
    command = re.search(r"simulate --out \S+((?:\s+\\?\s*--[a-z-]+ \S+)+)", text)
    assert command, "no `vifuse simulate --out ...` command found"
    return dict(re.findall(r"--([a-z-]+) (\S+)", command.group(1)))


def test_sample_is_small_and_loads():
    total = sum(p.stat().st_size for p in SAMPLE.rglob("*") if p.is_file())
    assert total <= 15_000_000, total
    rig = load_rig(SAMPLE / "rig.yaml")
    assert rig.agent_names == ["alpha", "bravo"]
    assert rig.landmarks_w is not None and 4 <= len(rig.landmarks_w) <= 6
    with (SAMPLE / "flight.mcap").open("rb") as fh:
        summary = make_reader(fh).get_summary()
    counts = {ch.topic: summary.statistics.channel_message_counts[cid] for cid, ch in summary.channels.items()}
    for agent in rig.agent_names:
        assert counts[f"/{agent}/imu/data"] == 2400
        assert counts[f"/{agent}/camera/image_raw/compressed"] == 240
        assert abs(counts[f"/mocap/{agent}/pose"] - 1440) <= 1


def test_readme_and_script_give_the_command_that_made_it():
    made = json.loads((SAMPLE / "simulation.json").read_text())["command"]
    readme = _options((SAMPLE / "README.md").read_text())
    script = _options((REPO / "pipelines" / "make_sample_data.sh").read_text())
    assert readme == script
    assert int(readme["seed"]) == made["seed"]
    assert readme["scenario"] == made["scenario"] and int(readme["agents"]) == made["agents"]
    assert float(readme["duration"]) == made["duration"]
    assert int(readme["landmarks"]) == made["landmarks"]
    assert float(readme["camera-rate"]) == made["camera_rate"]
    assert int(readme["jpeg-quality"]) == made["jpeg_quality"]
    assert float(readme["static"]) == made["t_static"] and readme["yaw"] == made["yaw"]
