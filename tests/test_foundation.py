"""Foundation: schemas load, the rig example is accepted as it stands, CLI exit codes."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import yaml

from tests.conftest import EXAMPLE_RIG, REPO, SHARED, assert_user_error, run_cli
from tests.kalibr_fixtures import kalibr_camchain_yaml, kalibr_imu_yaml
from vifuse_cli import geometry as geo
from vifuse_cli.errors import RigError
from vifuse_cli.io import store
from vifuse_cli.io.rig import load_rig
from vifuse_cli.schemas import load_table_schema, schema_dir, schema_tag


def make_example_rig(folder: Path) -> Path:
    """The shared example rig, as it stands, next to the files it names."""
    rig = folder / "rig.yaml"
    shutil.copy(EXAMPLE_RIG, rig)
    (folder / "flight.mcap").write_bytes(b"")
    for agent in ("alpha", "bravo"):
        (folder / f"{agent}-imu.yaml").write_text(kalibr_imu_yaml())
        (folder / f"{agent}-camchain.yaml").write_text(kalibr_camchain_yaml((-0.1, 0.01, 0.0001, -0.0002), 0.002))
    return rig


def test_every_table_schema_loads_and_builds_arrow():
    names = [p.name.split(".")[0] for p in schema_dir().glob("*.schema.json")]
    assert {"imu", "frames", "camera_info", "mocap", "bearings", "solutions", "truth"} <= set(names)
    for n in names:
        s = load_table_schema(n)
        assert s.arrow().metadata[b"vifuse.schema"] == f"{n}/{s.version}".encode()


def test_vendored_rig_example_matches_shared():
    shared = SHARED / "examples" / "rig.example.yaml"
    if not shared.exists():
        pytest.skip("shared/ not beside the repository")
    assert shared.read_text() == (REPO / "tests" / "data" / "rig.example.yaml").read_text()


def test_rig_example_is_accepted_as_it_stands(tmp_path):
    rig = load_rig(make_example_rig(tmp_path))
    assert rig.agent_names == ["alpha", "bravo"]
    assert rig.gravity == 9.81 and rig.clock == "common"
    a = rig.agents["alpha"]
    assert a.source_kind == "mcap" and a.imu.topic == "/alpha/imu/data"
    assert a.camera is not None and a.camera.calibration is not None
    assert a.camera.calibration.intrinsics == (450.0, 450.0, 320.0, 240.0)
    np.testing.assert_allclose(a.camera.calibration.camera_centre_b, [0.05, 0, 0], atol=1e-12)
    np.testing.assert_allclose(a.tags_b, [[0.1, 0, 0.03], [-0.1, 0, 0.03]])
    assert rig.landmarks_w is not None and rig.landmarks_w.shape == (2, 3)


@pytest.mark.parametrize(
    "edit, fragment",
    [
        (lambda d: d["agents"]["alpha"].pop("imu"), "'imu' is a required property"),
        (lambda d: d["agents"]["alpha"].__setitem__("tags", [[1, 2]]), "agents.alpha.tags.0"),
        (lambda d: d.__setitem__("gravity", "nine"), "key gravity"),
        (lambda d: d["agents"]["bravo"].__setitem__("colour", "red"), "agents.bravo"),
        (lambda d: d["agents"]["alpha"]["imu"].__setitem__("kalibr", "missing.yaml"), "missing.yaml"),
    ],
)
def test_rig_errors_name_the_key(tmp_path, edit, fragment):
    path = make_example_rig(tmp_path)
    doc = yaml.safe_load(path.read_text())
    edit(doc)
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(RigError) as info:
        load_rig(path)
    assert fragment in str(info.value)
    assert str(path.name) in str(info.value) or "missing.yaml" in str(info.value)


def test_store_roundtrip_partitioned_and_atomic(tmp_path):
    n = 1000
    table = pa.table({
        "agent": ["a"] * n + ["b"] * n, "t_ns": np.arange(2 * n, dtype=np.int64),
        **{k: np.random.default_rng(0).normal(size=2 * n) for k in ("gx", "gy", "gz", "ax", "ay", "az")},
    })
    store.write_table(table, tmp_path, "imu")
    back = store.read_table(tmp_path, "imu")
    assert back.num_rows == 2 * n and schema_tag(back) == "imu/1"
    assert back.column("gx").to_pylist() == table.column("gx").to_pylist()
    # a failing writer leaves the previous table intact and no temporary files
    with pytest.raises(RuntimeError), store.TableWriter(tmp_path, "imu") as w:
        w.write(table.slice(0, 10))
        raise RuntimeError("boom")
    assert store.read_table(tmp_path, "imu").num_rows == 2 * n
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp")]


def test_geometry_roundtrips():
    rng = np.random.default_rng(1)
    w = rng.normal(size=(100, 3))
    r = geo.so3_exp(w)
    np.testing.assert_allclose(r @ np.swapaxes(r, 1, 2), np.broadcast_to(np.eye(3), r.shape), atol=1e-12)
    np.testing.assert_allclose(geo.quat_to_matrix(geo.matrix_to_quat(r)), r, atol=1e-12)
    small = geo.so3_exp(1e-7 * w)
    np.testing.assert_allclose(geo.so3_log(small), 1e-7 * w, rtol=1e-6)


def test_cli_version_and_usage_errors():
    ok = run_cli("--version")
    assert ok.returncode == 0 and ok.stdout.startswith("vifuse ")
    bad = run_cli("solve", "--no-such-option")
    assert_user_error(bad, 2, "--no-such-option")
    for sub in ("simulate", "ingest", "detect", "window", "solve", "evaluate", "run"):
        h = run_cli(sub, "--help")
        assert h.returncode == 0 and "Usage" in h.stdout, sub
