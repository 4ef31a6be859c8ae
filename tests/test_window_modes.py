"""`window --mode coop` and `--mode single` add up in one windows table (as solve does for solutions)."""

from __future__ import annotations

import numpy as np
import pyarrow.compute as pc

from tests.test_window_build import make_dataset
from vifuse_cli.io.store import read_table
from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.window import build_windows


def test_modes_accumulate_and_rerun_replaces_only_its_own(tmp_path):
    flight = random_flight(np.random.default_rng(9), scenario="loops", duration=8.0, t_static=1.0, t_takeoff=2.0)
    make_dataset(tmp_path, flight, landmarks=True)
    build_windows(tmp_path, length=2.0, stride=1.0, mode="coop", gyro_bias="zero", accel_bias="zero")
    coop = read_table(tmp_path, "windows")
    build_windows(tmp_path, length=2.0, stride=1.0, mode="single", gyro_bias="zero", accel_bias="zero")
    both = read_table(tmp_path, "windows")
    assert set(both.column("mode").to_pylist()) == {"coop", "single"}
    kept = both.filter(pc.equal(both["mode"], "coop"))
    assert kept.equals(coop.filter(pc.equal(coop["mode"], "coop")))
    # re-running one mode with other parameters replaces its rows only
    build_windows(tmp_path, length=3.0, stride=1.0, mode="single", gyro_bias="zero", accel_bias="zero")
    again = read_table(tmp_path, "windows")
    single = again.filter(pc.equal(again["mode"], "single"))
    assert single.num_rows and single.num_rows < both.filter(pc.equal(both["mode"], "single")).num_rows
    assert again.filter(pc.equal(again["mode"], "coop")).equals(kept)
