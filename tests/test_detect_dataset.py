"""detect_dataset / `vifuse detect`: rows for every frame, pool == serial, overlays, encodings, errors."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from vifuse_cli.detect import detect_dataset
from vifuse_cli.detect.synthetic import SequenceSpec
from vifuse_cli.errors import DatasetError, UsageError
from vifuse_cli.io.store import read_table, write_table
from vifuse_cli.schemas import schema_tag
from vifuse_cli.simulate.render import RenderOptions

sys.path.insert(0, str(Path(__file__).parent))
from conftest import assert_user_error, run_cli  # noqa: E402
from detect_fixtures import make_dataset  # noqa: E402

N = 30
LANDMARKS = [[1.2, -0.6, 0.5], [1.5, 0.8, 1.8], [2.0, 0.2, 0.3]]


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "OUT"
    spec = SequenceSpec(
        n_frames=N,
        seed=4,
        options=RenderOptions(noise_sigma=2.0, room_seed=5),
        landmarks_w=np.array(LANDMARKS),
    )
    make_dataset(out, spec, landmarks=LANDMARKS)
    return out


def _copy(base: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "OUT"
    shutil.copytree(base, dst)
    return dst


def test_one_row_per_frame_and_target_with_consistent_columns(base, tmp_path):
    out = _copy(base, tmp_path)
    path = detect_dataset(
        out, workers=1, overlay=tmp_path / "ov", every=10, overlay_range="0:25", chunk_frames=16
    )
    assert path == out / "bearings.parquet"
    table = read_table(out, "bearings")
    assert schema_tag(table) == "bearings/1"
    df = table.to_pandas()
    bravo = df[df.target == "bravo"]
    assert len(bravo) == N and bravo.t_cam_ns.is_unique
    assert (bravo.t_ns - bravo.t_cam_ns == 4_000_000).all()  # timeshift_cam_imu = 4 ms
    assert set(df.status) <= {"ok", "lost", "out_of_view"} | {
        s for s in df.status if s.startswith("rejected:")
    }
    ok = bravo[bravo.status == "ok"]
    assert len(ok) >= N // 2
    assert (ok.n_tags == 2).all() and set(ok["mode"]) <= {"tracking", "full"}
    b = ok[["bx", "by", "bz"]].to_numpy()
    assert np.allclose(np.linalg.norm(b, axis=1), 1.0)
    for _, row in ok.iterrows():
        tags = np.column_stack([row.tag_bx, row.tag_by, row.tag_bz])
        mid = tags.sum(axis=0) / np.linalg.norm(tags.sum(axis=0))
        assert np.allclose(mid, [row.bx, row.by, row.bz], atol=1e-12)
        assert row.tag_u[0] <= row.tag_u[1]
    assert (ok.sigma_rad > 0).all() and (ok.sigma_rad < 1e-3).all()
    lost = bravo[bravo.status != "ok"]
    assert lost.bx.isna().all()
    # landmarks: tracks with stable ids
    lm = df[df.target.str.startswith("landmark:")]
    assert len(lm) > 0
    assert all(t.split(":")[1].isdigit() for t in lm.target)
    # sorted by observer, t_ns, target
    assert list(df.sort_values(["observer", "t_ns", "target"], kind="stable").index) == list(df.index)
    pngs = sorted(p.name for p in (tmp_path / "ov").glob("*.png"))
    assert [p.split("_")[2] for p in pngs] == ["000000", "000010", "000020"]


def test_process_pool_gives_the_same_table(base, tmp_path):
    a = _copy(base, tmp_path / "a")
    b = _copy(base, tmp_path / "b")
    detect_dataset(a, workers=1, chunk_frames=12)
    detect_dataset(b, workers=2, chunk_frames=12)
    pd.testing.assert_frame_equal(
        read_table(a, "bearings").to_pandas(), read_table(b, "bearings").to_pandas()
    )


def test_raw_rgb8_and_bgr8_frames_give_the_same_bearings(tmp_path):
    spec = SequenceSpec(n_frames=8, seed=2, options=RenderOptions(noise_sigma=1.0))
    rgb, _ = make_dataset(tmp_path / "rgb", spec, encoding="rgb8")
    bgr, _ = make_dataset(tmp_path / "bgr", spec, encoding="bgr8")
    detect_dataset(rgb, workers=1)
    detect_dataset(bgr, workers=1)
    ta, tb = read_table(rgb, "bearings").to_pandas(), read_table(bgr, "bearings").to_pandas()
    assert (ta.status == "ok").sum() >= 4
    pd.testing.assert_frame_equal(ta, tb)


def test_undecodable_frame_is_a_row_and_mono_is_an_error(tmp_path):
    spec = SequenceSpec(n_frames=3, seed=2)
    out, _ = make_dataset(tmp_path / "OUT", spec)
    frames = read_table(out, "frames").to_pandas()
    frames.loc[1, "data"] = b"not a jpeg"
    write_table(frames, out, "frames")
    detect_dataset(out, workers=1)
    df = read_table(out, "bearings").to_pandas()
    assert df[df.target == "bravo"].status.tolist()[1] == "rejected:undecodable"
    frames["encoding"] = "mono8"
    write_table(frames, out, "frames")
    with pytest.raises(DatasetError, match="colour camera"):
        detect_dataset(out, workers=1)


def test_external_bearings_skip_detection_unless_forced(tmp_path):
    spec = SequenceSpec(n_frames=3, seed=2)
    out, _ = make_dataset(tmp_path / "OUT", spec, bearings_csv=True)
    assert detect_dataset(out, workers=1) is None
    assert not (out / "bearings.parquet").exists()
    assert detect_dataset(out, workers=1, force=True) == out / "bearings.parquet"


def test_bad_arguments(tmp_path, base):
    with pytest.raises(UsageError, match="--every"):
        detect_dataset(base, every=0)
    with pytest.raises(UsageError, match="--overlay-range"):
        detect_dataset(base, overlay=tmp_path, overlay_range="9:3")
    with pytest.raises(DatasetError, match="not found"):
        detect_dataset(tmp_path / "nothing")


def test_cli(base, tmp_path):
    out = _copy(base, tmp_path)
    res = run_cli("detect", out, "--workers", "1")
    assert res.returncode == 0, res.stderr
    assert (out / "bearings.parquet").exists()
    assert_user_error(run_cli("detect", tmp_path / "missing"), 3, "missing")
    assert_user_error(run_cli("detect", out, "--every", "0", "--overlay", tmp_path / "ov"), 2, "--every")


def test_tasks_carry_paths_not_frames_and_each_starts_full_frame(base, tmp_path):
    import pickle

    from vifuse_cli.detect import dataset as dmod
    from vifuse_cli.detect.dataset import detect_task, frame_files

    out = _copy(base, tmp_path)
    tasks = []

    real = dmod.map_tasks

    def spy(fn, ts, config):
        tasks.extend(ts)
        return real(fn, ts, config)

    dmod.map_tasks = spy
    try:
        detect_dataset(out, workers=1, chunk_frames=12)
    finally:
        dmod.map_tasks = real
    # 30 frames in row groups of 32 -> tasks of 12, 12, 6 frames, by path and row range
    assert [(t.row_group, t.row_start, t.row_stop, t.first_index) for t in tasks] == [
        (0, 0, 12, 0),
        (0, 12, 24, 12),
        (0, 24, 30, 24),
    ]
    assert all(Path(t.path) == frame_files(out)[0][0] for t in tasks)
    assert max(len(pickle.dumps(t)) for t in tasks) < 4096  # a JPEG frame alone is ~30 kB
    df = read_table(out, "bearings").to_pandas()
    bravo = df[df.target == "bravo"].reset_index(drop=True)
    # the tracker restarts at each task: its first frame is never searched in tracking mode
    assert (bravo.loc[[0, 12, 24], "mode"] == "full").all()
    assert (bravo["mode"] == "tracking").sum() >= 10
    # a task run alone gives the same rows as inside the run
    alone = detect_task(tasks[1]).rows.to_pandas()
    got = bravo.iloc[12:24].reset_index(drop=True)
    pd.testing.assert_frame_equal(alone[got.columns], got, check_dtype=False)


def test_dask_executor_gives_the_same_table(base, tmp_path):
    """Detect tasks (frames Parquet path + row range) on a real dask.distributed cluster."""
    distributed = pytest.importorskip("distributed")
    from vifuse_cli.parallel import ExecutorConfig

    a = _copy(base, tmp_path / "a")
    b = _copy(base, tmp_path / "b")
    detect_dataset(a, workers=1, chunk_frames=12)
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        detect_dataset(b, chunk_frames=12, executor=ExecutorConfig("dask", 0, cluster.scheduler_address))
        transitions = cluster.scheduler.transition_counter
    assert transitions > 0, "no task reached the dask cluster"
    pd.testing.assert_frame_equal(
        read_table(a, "bearings").to_pandas(), read_table(b, "bearings").to_pandas()
    )


def test_bearing_sigma_follows_the_frames_jpeg_quality(tmp_path):
    """The centroid covariance's compression term comes from the stream's own JPEG tables (read from the
    frame bytes by the detect task), 0 for raw frames. Before, the detect stage left it at its default
    (taken as JPEG 80) whatever the frames were: sigma_rad was the same at quality 95 and 50."""
    medians = {}
    for name, quality, encoding in (("q95", 95, "jpeg"), ("q50", 50, "jpeg"), ("raw", None, "bgr8")):
        spec = SequenceSpec(n_frames=8, seed=2, options=RenderOptions(noise_sigma=1.0), jpeg_quality=quality)
        out, _ = make_dataset(tmp_path / name, spec, encoding=encoding)
        detect_dataset(out, workers=1)
        table = read_table(out, "bearings").to_pandas()
        ok = table[table.status == "ok"]
        assert len(ok) >= 4
        medians[name] = float(ok.sigma_rad.median())
    assert medians["raw"] < medians["q95"] < medians["q50"], medians
    assert medians["q50"] > 1.5 * medians["q95"], medians
