"""Fault injection (issue 9): every bad input or hostile environment, through the CLI.

Each case asserts the documented exit code (README: 0 with a warning where the README says the fault is
repaired or counted, 2 bad usage / unwritable output, 3 bad input data), one line on stderr naming the
file and the reason, no traceback, and that a previous good OUT (from an earlier successful run) is
byte-for-byte unchanged and no temporary folder is left next to it.

Fixtures are built once per module: a 6 s two-drone MCAP without frames (external bearings, no
rendering) and a 3.5 s one with frames at 15 Hz (for the image faults). Faulty recordings are derived
from them by rewriting the MCAP message by message (``_rewrite_mcap``) or by cutting / flipping bytes.

Read-only output and full disk use real file systems: a 1-MiB-class tmpfs (``mount -t tmpfs``; the tests
run as root, so ``chmod`` would not stop the writes) remounted read-only, or sized so that a second copy
of the dataset does not fit (the kernel returns ENOSPC). Without mount permission those two tests skip
and the in-process fallbacks (ENOTDIR: --out under a regular file; os functions patched to raise
ENOSPC / EROFS) still run.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
import yaml

from tests.conftest import CliResult, assert_user_error, run_cli

DURATION = "6"


# ------------------------------------------------------------------------------------------ helpers

def _tree_hashes(root: Path) -> dict[str, str]:
    """Relative path -> sha256 of every file under ``root`` (the whole previous OUT)."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _to_plain(value: Any) -> Any:
    """A decoded mcap_ros2 message -> nested dicts/lists the ROS 2 writer accepts."""
    slots = getattr(type(value), "__slots__", None)
    if slots:
        return {name: _to_plain(getattr(value, name)) for name in slots}
    if isinstance(value, list):
        return [_to_plain(v) for v in value]
    return value


Transform = Callable[[str, dict[str, Any], int, int], list[tuple[dict[str, Any], int]]]


def _rewrite_mcap(src: Path, dst: Path, transform: Transform) -> None:
    """Copy ``src`` to ``dst`` message by message; ``transform(topic, msg, log_ns, index_in_topic)``
    returns the messages to write instead (``[]`` drops it, two entries duplicate it)."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType
    from mcap_ros2.decoder import DecoderFactory
    from mcap_ros2.writer import Writer

    counters: dict[str, int] = {}
    with src.open("rb") as fin, dst.open("wb") as fout:
        writer = Writer(fout, chunk_size=64 * 1024, compression=CompressionType.ZSTD, enable_crcs=True)
        schemas: dict[str, Any] = {}
        reader = make_reader(fin, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            if schema.name not in schemas:
                schemas[schema.name] = writer.register_msgdef(schema.name, schema.data.decode())
            k = counters.get(channel.topic, 0)
            counters[channel.topic] = k + 1
            for msg, log_ns in transform(channel.topic, _to_plain(decoded), message.log_time, k):
                writer.write_message(channel.topic, schemas[schema.name], msg, log_time=log_ns,
                                     publish_time=log_ns)
        writer.finish()


def _stamp_ns(msg: dict[str, Any]) -> int:
    s = msg["header"]["stamp"]
    return int(s["sec"]) * 1_000_000_000 + int(s["nanosec"])


def _set_stamp(msg: dict[str, Any], t_ns: int) -> dict[str, Any]:
    msg = dict(msg)
    msg["header"] = {**msg["header"], "stamp": {"sec": t_ns // 1_000_000_000, "nanosec": t_ns % 1_000_000_000}}
    return msg


def _copy_recording(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("truth.parquet"))
    return dst / "rig.yaml"


def _edit_rig(rig: Path, edit: Callable[[dict[str, Any]], None]) -> Path:
    doc = yaml.safe_load(rig.read_text())
    edit(doc)
    rig.write_text(yaml.safe_dump(doc, sort_keys=False))
    return rig


def _chunks(path: Path) -> list[tuple[int, int]]:
    """(start offset, length) of every chunk record, from the MCAP summary."""
    from mcap.reader import make_reader

    with path.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    return sorted((c.chunk_start_offset, c.chunk_length) for c in summary.chunk_indexes)


def _manifest(out: Path) -> dict[str, Any]:
    return json.loads((out / "manifest.json").read_text())


def _imu(out: Path, agent: str) -> pd.DataFrame:
    df = pd.read_parquet(out / "imu.parquet", filters=[("agent", "=", agent)])
    return df.sort_values("t_ns").reset_index(drop=True)


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    """A 6 s two-drone ROS 2 MCAP, no frames, external bearings (no rendering)."""
    root = tmp_path_factory.mktemp("base")
    result = run_cli("simulate", "--out", root / "rec", "--duration", DURATION, "--seed", "3",
                     "--no-frames", "--bearings")
    assert result.returncode == 0, result.stderr
    # the simulator writes 1 MiB chunks (one chunk for this file): rewrite with 64 KiB chunks so that
    # "mid-chunk" and "the second chunk" exist; same messages, same order
    mcap = root / "rec" / "flight.mcap"
    os.replace(mcap, root / "one-chunk.mcap")
    _rewrite_mcap(root / "one-chunk.mcap", mcap, lambda topic, msg, log_ns, k: [(msg, log_ns)])
    assert len(_chunks(mcap)) >= 3
    return root / "rec"


@pytest.fixture(scope="module")
def good(base, tmp_path_factory) -> Path:
    """A previous good OUT: ``vifuse run`` finished on the clean recording."""
    out = tmp_path_factory.mktemp("good") / "out"
    result = run_cli("run", base / "rig.yaml", "--out", out, "--workers", "1")
    assert result.returncode == 0, result.stderr
    assert (out / "evaluation" / "summary.json").exists()
    return out


@pytest.fixture
def previous(good, tmp_path) -> Iterator[tuple[Path, dict[str, str]]]:
    """A private copy of the good OUT (and its hashes) for one test to throw a fault at."""
    out = tmp_path / "prev" / "out"
    shutil.copytree(good, out, symlinks=True)
    yield out, _tree_hashes(out)


def _assert_untouched(out: Path, hashes: dict[str, str]) -> None:
    assert _tree_hashes(out) == hashes, "the previous OUT was changed"
    siblings = sorted(p.name for p in out.parent.iterdir())
    assert siblings == [out.name], f"left behind next to OUT: {siblings}"


def _refused(rig: Path, previous: tuple[Path, dict[str, str]], code: int, *fragments: str) -> CliResult:
    out, hashes = previous
    result = run_cli("run", rig, "--out", out, "--workers", "1")
    assert_user_error(result, code, *fragments)
    _assert_untouched(out, hashes)
    return result


# ------------------------------------------------------------------------------------------ recordings

def test_truncated_mcap_is_read_to_its_last_complete_record(base, tmp_path):
    """Recorder crash: the file ends mid-chunk. README: read up to the last complete record (exit 0),
    with a warning naming the file and the offset; the manifest records the truncation."""
    rig = _copy_recording(base, tmp_path / "rec")
    mcap = tmp_path / "rec" / "flight.mcap"
    chunks = _chunks(mcap)
    start, length = chunks[len(chunks) // 2]
    data = mcap.read_bytes()
    mcap.write_bytes(data[: start + length // 2])
    out = tmp_path / "out"
    result = run_cli("ingest", rig, "--out", out)
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr
    warning = [ln for ln in result.stderr.splitlines() if "truncated recording" in ln]
    assert len(warning) == 1 and str(mcap) in warning[0] and f"byte {start} " in warning[0], result.stderr
    m = _manifest(out)
    assert any(i.get("truncated") for i in m["inputs"]), m["inputs"]
    rows = m["streams"]["alpha/imu"]["rows"]
    assert 0 < rows < 1200  # 6 s at 200 Hz in full


def test_corrupt_chunk_stops_naming_the_offset_and_keeps_the_previous_out(base, tmp_path, previous):
    rig = _copy_recording(base, tmp_path / "rec")
    mcap = tmp_path / "rec" / "flight.mcap"
    start, length = _chunks(mcap)[1]
    data = bytearray(mcap.read_bytes())
    for i in range(start + length // 2, start + length // 2 + 64):  # inside the compressed records
        data[i] ^= 0xA5
    mcap.write_bytes(bytes(data))
    _refused(rig, previous, 3, str(mcap), "corrupt chunk", str(start))


def test_corrupt_chunk_skip_counts_what_was_lost(base, good, tmp_path):
    rig = _copy_recording(base, tmp_path / "rec")
    mcap = tmp_path / "rec" / "flight.mcap"
    start, length = _chunks(mcap)[1]
    data = bytearray(mcap.read_bytes())
    for i in range(start + length // 2, start + length // 2 + 64):
        data[i] ^= 0xA5
    mcap.write_bytes(bytes(data))
    out = tmp_path / "out"
    result = run_cli("ingest", rig, "--out", out, "--on-corrupt", "skip")
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr
    assert any("corrupt chunk" in ln and str(mcap) in ln for ln in result.stderr.splitlines()), result.stderr
    m = _manifest(out)
    lost = sum(s["left_out"].get("corrupt_chunk", 0) for s in m["streams"].values())
    rows = sum(s["rows"] for s in m["streams"].values())
    clean_rows = sum(s["rows"] for s in _manifest(good)["streams"].values())
    assert lost > 0 and rows + lost == clean_rows, m["streams"]  # every lost message is accounted for


def _imu_fault_ingest(base: Path, tmp_path: Path, transform: Transform) -> tuple[CliResult, Path]:
    rig = _copy_recording(base, tmp_path / "rec")
    mcap = tmp_path / "rec" / "flight.mcap"
    src = tmp_path / "clean.mcap"
    os.replace(mcap, src)
    _rewrite_mcap(src, mcap, transform)
    src.unlink()
    out = tmp_path / "out"
    result = run_cli("ingest", rig, "--out", out)
    return result, out


def test_nan_and_inf_imu_values_are_left_out_and_counted(base, good, tmp_path):
    bad = {100: ("linear_acceleration", "x", float("nan")), 101: ("angular_velocity", "z", float("inf")),
           102: ("linear_acceleration", "z", float("-inf")), 500: ("angular_velocity", "x", float("nan"))}

    def transform(topic, msg, log_ns, k):
        if topic == "/alpha/imu/data" and k in bad:
            field_, axis, value = bad[k]
            msg = {**msg, field_: {**msg[field_], axis: value}}
        return [(msg, log_ns)]

    result, out = _imu_fault_ingest(base, tmp_path, transform)
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr
    s = _manifest(out)["streams"]["alpha/imu"]
    assert s["left_out"] == {"nan_or_inf": 4} and s["rows"] == s["received"] - 4, s
    imu = _imu(out, "alpha")
    numeric = imu.select_dtypes("number").to_numpy(float)
    assert np.isfinite(numeric).all()
    clean = _imu(good, "alpha")
    assert len(imu) == len(clean) - 4


def test_out_of_order_timestamps_are_sorted_to_the_clean_table(base, good, tmp_path):
    """Messages written out of order (pairs swapped): the table equals the clean recording's."""
    pending: dict[str, Any] = {}

    def transform(topic, msg, log_ns, k):
        if topic != "/bravo/imu/data" or not (200 <= k < 260):
            return [(msg, log_ns)]
        if k % 2 == 0:
            pending["m"] = (msg, log_ns)
            return []
        return [(msg, log_ns), pending.pop("m")]

    result, out = _imu_fault_ingest(base, tmp_path, transform)
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr
    s = _manifest(out)["streams"]["bravo/imu"]
    assert s["repaired"].get("out_of_order_sorted", 0) >= 30 and not s["left_out"], s
    pd.testing.assert_frame_equal(_imu(out, "bravo"), _imu(good, "bravo"))


def test_duplicate_timestamps_keep_the_first_and_are_counted(base, good, tmp_path):
    def transform(topic, msg, log_ns, k):
        if topic == "/alpha/imu/data" and k in (10, 11, 400):
            changed = {**msg, "linear_acceleration": {"x": 99.0, "y": 99.0, "z": 99.0}}
            return [(msg, log_ns), (changed, log_ns)]  # same stamp, different values: first one wins
        return [(msg, log_ns)]

    result, out = _imu_fault_ingest(base, tmp_path, transform)
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr
    s = _manifest(out)["streams"]["alpha/imu"]
    assert s["left_out"] == {"duplicate_timestamp": 3}, s
    pd.testing.assert_frame_equal(_imu(out, "alpha"), _imu(good, "alpha"))


@pytest.fixture(scope="module")
def clock_jump_run(base, tmp_path_factory) -> tuple[CliResult, Path]:
    """bravo's IMU clock jumps +1.5 s at 3.5 s after its first sample; then ``vifuse run``."""
    tmp_path = tmp_path_factory.mktemp("jump")
    t_jump = None

    def transform(topic, msg, log_ns, k):
        nonlocal t_jump
        if topic != "/bravo/imu/data":
            return [(msg, log_ns)]
        t = _stamp_ns(msg)
        if t_jump is None:
            t_jump = t + 3_500_000_000
        if t >= t_jump:
            return [(_set_stamp(msg, t + 1_500_000_000), log_ns)]
        return [(msg, log_ns)]

    rig = _copy_recording(base, tmp_path / "rec")
    mcap = tmp_path / "rec" / "flight.mcap"
    src = tmp_path / "clean.mcap"
    os.replace(mcap, src)
    _rewrite_mcap(src, mcap, transform)
    out = tmp_path / "out"
    result = run_cli("run", rig, "--out", out, "--workers", "1", "--config", _short_windows(tmp_path))
    return result, out


def test_clock_jump_windows_get_a_status_and_the_run_finishes(clock_jump_run):
    """The run finishes; the windows over the jump are rows with a non-ok status (an IMU gap)."""
    result, out = clock_jump_run
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr
    windows = pd.read_parquet(out / "windows.parquet")
    assert (windows["status"] == "gap_in_imu").any(), windows["status"].value_counts()
    assert (windows["status"] == "ok").any()
    assert (out / "evaluation" / "summary.json").exists()


def test_clock_jump_failed_windows_are_counted_in_the_summary(clock_jump_run):
    result, out = clock_jump_run
    assert result.returncode == 0, result.stderr
    windows = pd.read_parquet(out / "windows.parquet")
    summary = json.loads((out / "evaluation" / "summary.json").read_text())
    assert summary["solvers"]["coop"]["analytic"]["windows"] == len(windows)


def _short_windows(tmp_path: Path) -> Path:
    cfg = tmp_path / "pipeline.toml"
    cfg.write_text('[window]\nlength = 1.5\nstride = 0.5\n[solve]\ncoop_methods = "analytic"\n'
                   '[evaluate]\nmethods = "analytic"\n')
    return cfg


# ------------------------------------------------------------------------------------------ frames

FRAME_FAULTS = {4: "corrupt", 8: "empty", 12: "encoding"}
DROPPED = range(16, 22)


@pytest.fixture(scope="module")
def frames_run(tmp_path_factory) -> tuple[CliResult, Path, Path, int]:
    """A 3.5 s recording with frames; alpha's frame 4 is a corrupt JPEG, 8 is zero bytes, 12 claims an
    encoding it does not have, 16-21 are dropped; then ``vifuse run`` on it."""
    root = tmp_path_factory.mktemp("frames")
    result = run_cli("simulate", "--out", root / "clean", "--duration", "3.5", "--seed", "4",
                     "--camera-rate", "15")
    assert result.returncode == 0, result.stderr
    rig = _copy_recording(root / "clean", root / "rec")
    mcap = root / "rec" / "flight.mcap"
    os.replace(mcap, root / "clean.mcap")
    rng = np.random.default_rng(0)
    n_alpha = 0

    def transform(topic, msg, log_ns, k):
        nonlocal n_alpha
        if topic != "/alpha/camera/image_raw/compressed":
            return [(msg, log_ns)]
        n_alpha += 1
        data = bytes(msg["data"])
        if k in DROPPED:
            return []
        if FRAME_FAULTS.get(k) == "corrupt":
            data = data[:2] + rng.integers(0, 256, 400, dtype=np.uint8).tobytes() + data[402:]
        elif FRAME_FAULTS.get(k) == "empty":
            data = b""
        elif FRAME_FAULTS.get(k) == "encoding":  # a BMP: neither of the supported JPEG / PNG
            import cv2

            image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            data = cv2.imencode(".bmp", image)[1].tobytes()
            msg = {**msg, "format": "bgr8; bmp"}
        return [({**msg, "data": data}, log_ns)]

    _rewrite_mcap(root / "clean.mcap", mcap, transform)
    out = root / "out"
    result = run_cli("run", rig, "--out", out, "--workers", "1", "--config", _short_windows(root))
    return result, out, mcap, n_alpha


def test_frame_faults_do_not_stop_the_run(frames_run):
    result, out, _mcap, _n = frames_run
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr
    assert (out / "evaluation" / "summary.json").exists()


def test_corrupt_empty_and_misencoded_frames_are_counted(frames_run):
    result, out, mcap, n_alpha = frames_run
    assert result.returncode == 0, result.stderr
    s = _manifest(out)["streams"]
    cam = next(v for k, v in s.items() if k.startswith("alpha/") and "imu" not in k and "mocap" not in k
               and "info" not in k)
    assert cam["left_out"] == {"undecodable_image": len(FRAME_FAULTS)}, cam
    assert cam["received"] == n_alpha - len(DROPPED)
    assert cam["rows"] == n_alpha - len(DROPPED) - len(FRAME_FAULTS)
    frames = pd.read_parquet(out / "frames.parquet", columns=["agent", "t_ns"])
    assert (frames["agent"] == "alpha").sum() == cam["rows"]


def test_dropped_frames_leave_a_gap_not_an_error(frames_run):
    result, out, _mcap, _n = frames_run
    assert result.returncode == 0, result.stderr
    t = np.sort(pd.read_parquet(out / "frames.parquet", columns=["agent", "t_ns"]).query("agent == 'alpha'")
                ["t_ns"].to_numpy())
    dt = np.diff(t) / 1e9
    assert dt.max() > 5.0 / 15  # the hole of the 6 dropped (and 3 bad) frames is visible ...
    bearings = pd.read_parquet(out / "bearings.parquet")
    assert len(bearings) > 0  # ... and detection ran on the rest


# ------------------------------------------------------------------------------------------ rig

def test_rig_missing_key(base, tmp_path, previous):
    rig = _edit_rig(_copy_recording(base, tmp_path / "rec"), lambda d: d["agents"]["alpha"].pop("imu"))
    _refused(rig, previous, 3, str(rig), "imu")


def test_rig_wrong_type(base, tmp_path, previous):
    def edit(d):
        d["agents"]["bravo"]["tag_diameter"] = "four centimetres"
    rig = _edit_rig(_copy_recording(base, tmp_path / "rec"), edit)
    _refused(rig, previous, 3, str(rig), "tag_diameter")


def test_unknown_agent_in_bearings(base, tmp_path, previous):
    rig = _copy_recording(base, tmp_path / "rec")
    csv = tmp_path / "rec" / "bearings.csv"
    lines = csv.read_text().splitlines(keepends=True)
    lines[5] = lines[5].replace("alpha", "charlie", 1)
    csv.write_text("".join(lines))
    _refused(rig, previous, 3, str(csv), "charlie")


def test_calibration_file_missing(base, tmp_path, previous):
    def edit(d):
        d["agents"]["alpha"]["imu"]["kalibr"] = "no-such-imu.yaml"
    rig = _edit_rig(_copy_recording(base, tmp_path / "rec"), edit)
    _refused(rig, previous, 3, "no-such-imu.yaml")


def test_rig_file_missing(tmp_path, previous):
    _refused(tmp_path / "nowhere" / "rig.yaml", previous, 3, "rig.yaml")


# ------------------------------------------------------------------------------------------ paths

def test_paths_with_spaces_and_non_ascii(base, tmp_path):
    rig = _copy_recording(base, tmp_path / "flight data" / "vol ✈ über")
    out = tmp_path / "résultats 1" / "sortie ü"
    result = run_cli("run", rig, "--out", out, "--workers", "1", "--config", _short_windows(tmp_path))
    assert result.returncode == 0, result.stderr
    assert (out / "evaluation" / "summary.json").exists()
    assert str(rig.parent) in _manifest(out)["inputs"][0]["path"]


def test_out_under_a_regular_file(tmp_path, base, previous):
    """--out whose parent is a file (ENOTDIR): a usage error naming the path, not a traceback."""
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    result = run_cli("run", base / "rig.yaml", "--out", blocker / "out", "--workers", "1")
    assert_user_error(result, 2, str(blocker))
    _assert_untouched(*previous)


# ------------------------------------------------------------------------------------------ file systems

def _mount_tmpfs(where: Path, size: str) -> bool:
    where.mkdir(parents=True, exist_ok=True)
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                          capture_output=True, text=True)
    return proc.returncode == 0


def _umount(where: Path) -> None:
    subprocess.run(["umount", "-l", str(where)], capture_output=True)


def _du(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def test_read_only_output_folder(base, good, tmp_path):
    """OUT on a file system remounted read-only; ``--force`` must fail cleanly and change nothing."""
    mnt = tmp_path / "ro"
    if not _mount_tmpfs(mnt, "16m"):
        pytest.skip("mount -t tmpfs not permitted here (the in-process EROFS test still runs)")
    try:
        out = mnt / "out"
        shutil.copytree(good, out, symlinks=True)
        hashes = _tree_hashes(out)
        subprocess.run(["mount", "-o", "remount,ro", str(mnt)], check=True)
        result = run_cli("run", base / "rig.yaml", "--out", out, "--workers", "1", "--force")
        assert_user_error(result, 2, str(mnt))
        assert "read-only file system" in result.stderr.strip().splitlines()[-1].lower()
        _assert_untouched(out, hashes)
    finally:
        _umount(mnt)


def test_full_disk(base, good, tmp_path):
    """OUT on a tmpfs with room for one dataset only: the re-ingest hits ENOSPC, OUT is unchanged and
    the half-written copy is removed."""
    mnt = tmp_path / "full"
    size_kib = _du(good) // 1024 + 256
    if not _mount_tmpfs(mnt, f"{size_kib}k"):
        pytest.skip("mount -t tmpfs not permitted here (the in-process ENOSPC test still runs)")
    try:
        out = mnt / "out"
        shutil.copytree(good, out, symlinks=True)
        hashes = _tree_hashes(out)
        result = run_cli("run", base / "rig.yaml", "--out", out, "--workers", "1", "--force")
        assert_user_error(result, 2, "no space left on device")
        assert str(mnt) in result.stderr.strip().splitlines()[-1]
        _assert_untouched(out, hashes)
    finally:
        _umount(mnt)


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EROFS])
def test_write_error_in_process(good, tmp_path, monkeypatch, capsys, code):
    """The same through ``vifuse_cli.cli.main`` in-process, every ``os.replace`` failing like a full or
    read-only disk while the window stage rewrites windows.parquet."""
    from vifuse_cli import cli

    out = tmp_path / "out"
    shutil.copytree(good, out, symlinks=True)
    hashes = _tree_hashes(out)

    def failing_replace(src, dst, *a, **k):
        raise OSError(code, os.strerror(code), str(dst))

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(SystemExit) as exc:
        cli.main(["window", str(out), "--length", "2"])
    monkeypatch.undo()
    err = capsys.readouterr().err
    assert exc.value.code == 2, err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert "windows.parquet" in last and ("no space" in last if code == errno.ENOSPC else "read-only" in last)
    _assert_untouched(out, hashes)

