"""Ingest speed and memory: IMU and image messages/s from ROS 2 MCAP next to the raw floor, EuRoC CSV rows/s.

The floor is ``mcap.reader.make_reader(f).iter_messages(topics, log_time_order=False)`` over the same
file, measured in the same run (no decoding, no writing). The ingest rate is the whole
``vifuse_cli.io.ingest.ingest`` (read, decode, validate, sort, write zstd Parquet, sha256 of the input,
manifest) divided into the number of messages of that kind. Peak RSS of a fresh ingest process is
measured for two recording sizes to show that memory does not grow with the recording.

Run: ``pytest benchmarks/bench_ingest.py -m benchmark`` (``VIFUSE_BENCH_SMOKE=1`` for a seconds-long
version) or ``python benchmarks/bench_ingest.py``. Results: ``benchmarks/results/ingest.{json,md}``.
"""

from __future__ import annotations

import json
import os
import platform
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from vifuse_cli.io import ros2_msgs as R  # noqa: E402

RESULTS = REPO / "benchmarks" / "results"
CPU: dict[tuple, float] = {}  # CPU seconds (all threads) of the last measurement of each kind (best run)
CPU_MEDIAN: dict[tuple, float] = {}  # ... median over the runs
T0 = 1_700_000_000_000_000_000


def smoke() -> bool:
    return os.environ.get("VIFUSE_BENCH_SMOKE") == "1"


# ------------------------------------------------------------------------------------------ fixtures


def _header(t_ns: int, frame_id: bytes) -> bytes:
    sec, nsec = divmod(t_ns, 1_000_000_000)
    fid = frame_id + b"\0"
    return b"\x00\x01\x00\x00" + struct.pack("<iiI", sec, nsec, len(fid)) + fid


def _pad(buf: bytes, n: int) -> bytes:
    rel = len(buf) - 4
    return buf + b"\0" * ((-rel) % n)


def imu_cdr(t_ns: int, g, a) -> bytes:
    """sensor_msgs/msg/Imu in CDR_LE (same bytes as mcap_ros2's encoder; the tests check the decoders)."""
    b = _pad(_header(t_ns, b"imu"), 8)
    cov = [0.0] * 9
    return b + struct.pack("<4d9d3d9d3d9d", 0, 0, 0, 1, -1, *cov[1:], *g, *cov, *a, *cov)


def compressed_cdr(t_ns: int, data: bytes) -> bytes:
    b = _pad(_header(t_ns, b"camera"), 4)
    b += struct.pack("<I", 5) + b"jpeg\0"
    b = _pad(b, 4)
    return b + struct.pack("<I", len(data)) + data


def image_cdr(t_ns: int, width: int, height: int, encoding: bytes, data: bytes | memoryview) -> bytes:
    """sensor_msgs/msg/Image in CDR_LE, rows tightly packed (step = width x channels)."""
    b = _pad(_header(t_ns, b"camera"), 4)
    enc = encoding + b"\0"
    b += struct.pack("<III", height, width, len(enc)) + enc + b"\0"  # ... is_bigendian = 0
    b = _pad(b, 4)
    return b + struct.pack("<II", len(data) // height, len(data)) + bytes(data)


def write_raw_mcap_streaming(
    path: Path, agents: list[str], seconds: float, imu_hz: int, cam_hz: int, shape: tuple[int, int]
) -> dict[str, int]:
    """IMU + raw rgb8 ``sensor_msgs/msg/Image`` frames (incompressible noise, 8 distinct frames per agent),
    zstd chunks of 1 MB (each frame is then a chunk of its own, as with a recorder's default chunk size)."""
    from mcap.writer import CompressionType, Writer

    rng = np.random.default_rng(2)
    h, w = shape
    frames = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8).tobytes() for _ in range(8)]
    counts: dict[str, int] = {}
    with path.open("wb") as fh:
        wr = Writer(fh, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        wr.start(profile="ros2", library="vifuse-bench")
        s_imu = wr.register_schema(R.IMU, "ros2msg", R.MSGDEFS[R.IMU].encode())
        s_img = wr.register_schema(R.IMAGE, "ros2msg", R.MSGDEFS[R.IMAGE].encode())
        ch = {}
        for a in agents:
            ch[(a, "imu")] = wr.register_channel(f"/{a}/imu/data", "cdr", s_imu)
            ch[(a, "cam")] = wr.register_channel(f"/{a}/camera/image_raw", "cdr", s_img)
        per_frame = imu_hz // cam_hz
        k = 0
        for i in range(int(seconds * imu_hz)):
            t = T0 + i * (1_000_000_000 // imu_hz)
            for a in agents:
                g = rng.normal(size=3)
                wr.add_message(ch[(a, "imu")], log_time=t, publish_time=t, data=imu_cdr(t, g, g + 9.81))
                counts[f"/{a}/imu/data"] = counts.get(f"/{a}/imu/data", 0) + 1
                if i % per_frame == 0:
                    # logged 5 ms after the exposure stamp, as a driver would: stamps stay in order
                    data = image_cdr(t, w, h, b"rgb8", frames[k % len(frames)])
                    wr.add_message(ch[(a, "cam")], log_time=t + 5_000_000, publish_time=t, data=data)
                    k += 1
                    counts[f"/{a}/camera/image_raw"] = counts.get(f"/{a}/camera/image_raw", 0) + 1
        wr.finish()
    return counts


def write_mcap(path: Path, streams: list[tuple[str, str, list[tuple[int, bytes]]]]) -> dict[str, int]:
    from mcap.writer import CompressionType, Writer

    counts = {}
    with path.open("wb") as fh:
        w = Writer(fh, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        w.start(profile="ros2", library="vifuse-bench")
        chans = {}
        schemas = {}
        for topic, ty, _ in streams:
            if ty not in schemas:
                schemas[ty] = w.register_schema(ty, "ros2msg", R.MSGDEFS[ty].encode())
            chans[topic] = w.register_channel(topic, "cdr", schemas[ty])
        merged = sorted((t, topic, data) for topic, _, msgs in streams for t, data in msgs)
        for t, topic, data in merged:
            w.add_message(chans[topic], log_time=t, data=data, publish_time=t)
            counts[topic] = counts.get(topic, 0) + 1
        w.finish()
    return counts


def write_mcap_streaming(
    path: Path, agents: list[str], seconds: float, imu_hz: int, cam_hz: int, jpegs: list[bytes]
) -> dict[str, int]:
    """Big recordings without holding them: messages generated in time order and written as they come."""
    from mcap.writer import CompressionType, Writer

    rng = np.random.default_rng(0)
    counts: dict[str, int] = {}
    with path.open("wb") as fh:
        w = Writer(fh, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        w.start(profile="ros2", library="vifuse-bench")
        s_imu = w.register_schema(R.IMU, "ros2msg", R.MSGDEFS[R.IMU].encode())
        s_img = w.register_schema(R.COMPRESSED_IMAGE, "ros2msg", R.MSGDEFS[R.COMPRESSED_IMAGE].encode())
        ch = {}
        for a in agents:
            ch[(a, "imu")] = w.register_channel(f"/{a}/imu/data", "cdr", s_imu)
            if cam_hz:
                ch[(a, "cam")] = w.register_channel(f"/{a}/camera/image_raw/compressed", "cdr", s_img)
        n_imu = int(seconds * imu_hz)
        per_frame = imu_hz // cam_hz if cam_hz else None
        k = 0
        for i in range(n_imu):
            t = T0 + i * (1_000_000_000 // imu_hz)
            for a in agents:
                g = rng.normal(size=3)
                w.add_message(ch[(a, "imu")], log_time=t, publish_time=t, data=imu_cdr(t, g, g + 9.81))
                counts[f"/{a}/imu/data"] = counts.get(f"/{a}/imu/data", 0) + 1
                if per_frame and i % per_frame == 0:
                    w.add_message(
                        ch[(a, "cam")],
                        log_time=t,
                        publish_time=t,
                        data=compressed_cdr(t, jpegs[k % len(jpegs)]),
                    )
                    k += 1
                    key = f"/{a}/camera/image_raw/compressed"
                    counts[key] = counts.get(key, 0) + 1
        w.finish()
    return counts


def make_jpegs(n: int, shape=(480, 640)) -> list[bytes]:
    import cv2

    rng = np.random.default_rng(1)
    out = []
    for i in range(n):
        base = cv2.GaussianBlur(rng.integers(0, 255, (*shape, 3), dtype=np.uint8), (0, 0), 2.0)
        cv2.circle(base, (50 + 7 * i % 500, 240), 12, (0, 0, 255), -1)
        ok, buf = cv2.imencode(".jpg", base, [cv2.IMWRITE_JPEG_QUALITY, 90])
        out.append(buf.tobytes())
    return out


def rig_for(
    folder: Path, agents: list[str], camera: bool, image_topic: str = "camera/image_raw/compressed",
    resolution: tuple[int, int] = (640, 480),
) -> Path:
    cam = {
        "cam0": {
            "camera_model": "pinhole",
            "intrinsics": [500.0, 500.0, resolution[0] / 2, resolution[1] / 2],
            "distortion_model": "none",
            "resolution": list(resolution),
        }
    }
    (folder / "cam.yaml").write_text(yaml.safe_dump(cam))
    doc = {"vifuse_rig": 1, "agents": {}}
    for a in agents:
        d = {"source": "flight.mcap", "imu": {"topic": f"/{a}/imu/data"}}
        if camera:
            d["camera"] = {"topic": f"/{a}/{image_topic}", "camchain": "cam.yaml"}
        doc["agents"][a] = d
    path = folder / "rig.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


# ------------------------------------------------------------------------------------------ measures


def repeats() -> int:
    """Floor and ingest are each measured this many times; the best of each is kept (wall and CPU
    separately): on a shared machine the best run is the one least disturbed. Medians are kept too."""
    return 1 if smoke() else 3


def image_repeats() -> int:
    """Runs of floor and ingest, alternating, for the image cases (a second or less each)."""
    return 1 if smoke() else 7


WALL_MEDIAN: dict[tuple, float] = {}  # wall seconds, median over the runs (alternating measurements)


def floor_and_ingest_alternating(path: Path, topics: list[str], rig: Path, out: Path) -> tuple[int, float, float]:
    """Floor (raw ``iter_messages`` over ``topics``) and whole ingest, run one after the other
    :func:`image_repeats` times, so that both see the same machine load. Returns (messages of the
    floor, best floor wall s, best ingest wall s); CPU and medians go to CPU / CPU_MEDIAN / WALL_MEDIAN."""
    import shutil

    from mcap.reader import make_reader

    from vifuse_cli.io.ingest import ingest

    runs: dict[str, list[tuple[float, float]]] = {"raw": [], "ingest": []}
    n = 0
    for _ in range(image_repeats()):
        t0, c0 = time.perf_counter(), time.process_time()
        n = 0
        with path.open("rb") as fh:
            for _ in make_reader(fh).iter_messages(topics=topics, log_time_order=False):
                n += 1
        runs["raw"].append((time.perf_counter() - t0, time.process_time() - c0))
        shutil.rmtree(out, ignore_errors=True)  # a fresh OUT each time (no old dataset to move away)
        t0, c0 = time.perf_counter(), time.process_time()
        ingest(rig, out)
        runs["ingest"].append((time.perf_counter() - t0, time.process_time() - c0))
    keys = {"raw": ("raw", str(path), tuple(topics)), "ingest": ("ingest", str(rig))}
    for kind, key in keys.items():
        walls, cpus = zip(*runs[kind], strict=True)
        CPU[key], CPU_MEDIAN[key], WALL_MEDIAN[key] = min(cpus), float(np.median(cpus)), float(np.median(walls))
    return n, min(w for w, _ in runs["raw"]), min(w for w, _ in runs["ingest"])


def scan_cpu(path: Path, topics: list[str]) -> float:
    """CPU seconds of vifuse's MCAP scan alone (read, decompress, CRC, record walk; no decoding, no hash)."""
    from vifuse_cli.io.mcap_reader import McapFile

    c0 = time.process_time()
    for _ in McapFile(path).iter_batches(topics):
        pass
    return time.process_time() - c0


def frames_write_cpu(out: Path) -> tuple[float, float]:
    """(CPU s, MB) of writing the ingested frames again with ingest's own Parquet writer settings
    (the frames table's share of an ingest: Parquet encoding and the kernel's copy into the page cache)."""
    import tempfile

    import pyarrow.parquet as pq

    from vifuse_cli.io.ingest import Accounting, FrameCollector

    parts = sorted((out / "frames.parquet").rglob("*.parquet"))
    tables = [pq.read_table(p) for p in parts]
    with tempfile.TemporaryDirectory(dir=out.parent) as d:
        fc = FrameCollector(Path(d), Path(d), Accounting())
        try:
            c0 = time.process_time()
            for i, t in enumerate(tables):
                w = fc.output_writer(Path(d) / f"{i}.parquet")
                w.write_table(t, row_group_size=128)
                w.close()
            cpu = time.process_time() - c0
        finally:
            fc.close()
    return cpu, sum(t.column("data").nbytes for t in tables) / 1e6


def raw_floor(path: Path, topics: list[str]) -> tuple[int, float]:
    from mcap.reader import make_reader

    best_wall, cpus = float("inf"), []
    for _ in range(repeats()):
        t0, c0 = time.perf_counter(), time.process_time()
        n = 0
        with path.open("rb") as fh:
            for _ in make_reader(fh).iter_messages(topics=topics, log_time_order=False):
                n += 1
        cpus.append(time.process_time() - c0)
        best_wall = min(best_wall, time.perf_counter() - t0)
    CPU[("raw", str(path), tuple(topics))] = min(cpus)
    CPU_MEDIAN[("raw", str(path), tuple(topics))] = float(np.median(cpus))
    return n, best_wall


def timed_ingest(rig: Path, out: Path) -> float:
    import shutil

    from vifuse_cli.io.ingest import ingest

    best_wall, cpus = float("inf"), []
    for _ in range(repeats()):
        shutil.rmtree(out, ignore_errors=True)  # a fresh OUT each time (no old dataset to move away)
        t0, c0 = time.perf_counter(), time.process_time()
        ingest(rig, out)
        cpus.append(time.process_time() - c0)
        best_wall = min(best_wall, time.perf_counter() - t0)
    CPU[("ingest", str(rig))] = min(cpus)
    CPU_MEDIAN[("ingest", str(rig))] = float(np.median(cpus))
    return best_wall


def sha256_cpu(path: Path) -> float:
    """CPU seconds of hashlib.sha256 over the file (part of every ingest: the manifest's input hash)."""
    import hashlib

    c0 = time.process_time()
    h = hashlib.sha256()
    with path.open("rb") as fh:
        while block := fh.read(1 << 22):
            h.update(block)
    return time.process_time() - c0


def ingest_peak_rss_mb(rig: Path, out: Path) -> tuple[float, float]:
    """(peak RSS in MB, wall seconds) of ``ingest`` in a fresh process."""
    # VmHWM (this process's own peak), not ru_maxrss: Linux carries ru_maxrss over exec from the
    # forking parent, which here holds the benchmark's own test data
    code = (
        "import time; from vifuse_cli.io.ingest import ingest; t = time.perf_counter(); "
        f"ingest({str(rig)!r}, {str(out)!r}); w = time.perf_counter() - t; "
        "hwm = [l for l in open('/proc/self/status') if l.startswith('VmHWM')][0].split()[1]; "
        "print(int(hwm) / 1024, w)"
    )
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    rss, wall = proc.stdout.split()[-2:]
    return float(rss), float(wall)


def bench_mcap_imu(tmp: Path, n_per_agent: int) -> dict:
    folder = tmp / "imu"
    folder.mkdir()
    agents = ["alpha", "bravo"]
    rng = np.random.default_rng(0)
    streams = []
    for k, a in enumerate(agents):
        msgs = []
        for i in range(n_per_agent):
            t = T0 + i * 1_000_000 + k
            g = rng.normal(size=3)
            msgs.append((t, imu_cdr(t, g, g + 9.81)))
        streams.append((f"/{a}/imu/data", R.IMU, msgs))
    counts = write_mcap(folder / "flight.mcap", streams)
    rig = rig_for(folder, agents, camera=False)
    topics = list(counts)
    n_raw, t_raw = raw_floor(folder / "flight.mcap", topics)
    t_ing = timed_ingest(rig, folder / "out")
    n = sum(counts.values())
    assert n_raw == n
    cpu_raw = CPU[("raw", str(folder / "flight.mcap"), tuple(topics))]
    cpu_ing = CPU[("ingest", str(rig))]
    # reader + fast decoder alone (what the floor compares to, without the Parquet writing)
    from vifuse_cli.io.cdr import MessageDecoder
    from vifuse_cli.io.mcap_reader import McapFile

    t0 = time.perf_counter()
    m = 0
    for b in McapFile(folder / "flight.mcap").iter_batches(topics):
        m += len(MessageDecoder(b.channel.schema_name, b.channel.schema_text).imu(b.payloads).t_ns)
    t_dec = time.perf_counter() - t0
    assert m == n
    return {
        "messages": n,
        "file_mb": (folder / "flight.mcap").stat().st_size / 1e6,
        "raw_iter_messages_per_s": n_raw / t_raw,
        "ingest_messages_per_s": n / t_ing,
        "read_and_decode_messages_per_s": n / t_dec,
        "ingest_over_raw": (n / t_ing) / (n_raw / t_raw),
        "read_and_decode_over_raw": (n / t_dec) / (n_raw / t_raw),
        "raw_cpu_s": cpu_raw,
        "ingest_cpu_s": cpu_ing,
        "ingest_over_raw_cpu": cpu_raw / cpu_ing,
        "ingest_over_raw_cpu_median": CPU_MEDIAN[("raw", str(folder / "flight.mcap"), tuple(topics))]
        / CPU_MEDIAN[("ingest", str(rig))],
    }


def bench_mcap_images(tmp: Path, seconds: float) -> dict:
    folder = tmp / "img"
    folder.mkdir()
    agents = ["alpha", "bravo"]
    jpegs = make_jpegs(24)
    counts = write_mcap_streaming(folder / "flight.mcap", agents, seconds, imu_hz=200, cam_hz=30, jpegs=jpegs)
    rig = rig_for(folder, agents, camera=True)
    img_topics = [t for t in counts if "camera" in t]
    n_img = sum(counts[t] for t in img_topics)
    n_raw, t_raw = raw_floor(folder / "flight.mcap", img_topics)
    assert n_raw == n_img
    n_raw_all, t_raw_all, t_ing = floor_and_ingest_alternating(
        folder / "flight.mcap", list(counts), rig, folder / "out"
    )
    key_raw, key_ing = ("raw", str(folder / "flight.mcap"), tuple(counts)), ("ingest", str(rig))
    cpu_raw = CPU[key_raw]
    cpu_ing = CPU[key_ing]
    # reader + decoder + image checks alone (the bulk path ingest takes), no writing or hashing
    from vifuse_cli.io.cdr import MessageDecoder, fast_compressed_image_batch
    from vifuse_cli.io.images import JpegSizeCache, check_compressed_batch
    from vifuse_cli.io.mcap_reader import McapFile

    t0 = time.perf_counter()
    ok = 0
    cache = JpegSizeCache()
    for b in McapFile(folder / "flight.mcap").iter_batches(list(counts)):
        dec = MessageDecoder(b.channel.schema_name, b.channel.schema_text)
        if "camera" in b.channel.topic:
            sp = fast_compressed_image_batch(b.buffer, b.starts, b.ends)
            ok += int(check_compressed_batch(b.buffer, sp.data_start, sp.data_end, cache)[0].sum())
        else:
            dec.imu(b.payloads)
    t_dec = time.perf_counter() - t0
    assert ok == n_img
    sha_cpu = sha256_cpu(folder / "flight.mcap")
    return {
        "image_messages": n_img,
        "all_messages": sum(counts.values()),
        "file_mb": (folder / "flight.mcap").stat().st_size / 1e6,
        "mean_jpeg_kb": float(np.mean([len(j) for j in jpegs]) / 1e3),
        "raw_iter_image_messages_per_s": n_raw / t_raw,
        "raw_iter_all_messages_per_s": n_raw_all / t_raw_all,
        "ingest_all_messages_per_s": sum(counts.values()) / t_ing,
        "ingest_image_messages_per_s_whole_file": n_img / t_ing,
        "ingest_over_raw_all_topics": (sum(counts.values()) / t_ing) / (n_raw_all / t_raw_all),
        "ingest_over_raw_all_topics_median": WALL_MEDIAN[key_raw] / WALL_MEDIAN[key_ing],
        "ingest_over_raw_image_topics": (n_img / t_ing) / (n_raw / t_raw),
        "read_decode_check_all_messages_per_s": sum(counts.values()) / t_dec,
        "read_decode_check_over_raw_all_topics": (sum(counts.values()) / t_dec) / (n_raw_all / t_raw_all),
        "raw_all_cpu_s": cpu_raw,
        "ingest_cpu_s": cpu_ing,
        "ingest_over_raw_all_topics_cpu": cpu_raw / cpu_ing,
        "ingest_over_raw_all_topics_cpu_median": CPU_MEDIAN[("raw", str(folder / "flight.mcap"), tuple(counts))]
        / CPU_MEDIAN[("ingest", str(rig))],
        "sha256_of_file_cpu_s": sha_cpu,
    }


def bench_memory(tmp: Path, seconds_list: list[float]) -> list[dict]:
    out = []
    jpegs = make_jpegs(24)
    for s in seconds_list:
        folder = tmp / f"mem{s:g}"
        folder.mkdir()
        write_mcap_streaming(folder / "flight.mcap", ["alpha", "bravo"], s, imu_hz=200, cam_hz=30, jpegs=jpegs)
        rig = rig_for(folder, ["alpha", "bravo"], camera=True)
        rss, wall = ingest_peak_rss_mb(rig, folder / "out")
        out.append(
            {
                "seconds": s,
                "file_mb": (folder / "flight.mcap").stat().st_size / 1e6,
                "peak_rss_mb": rss,
                "wall_s": wall,
            }
        )
        import shutil

        shutil.rmtree(folder)
    return out


def bench_mcap_raw_images(tmp: Path, seconds: float) -> dict:
    """Raw rgb8 640x480 frames (921 kB) + IMU: ingest against the raw floor over all topics."""
    folder = tmp / "raw"
    folder.mkdir()
    agents = ["alpha", "bravo"]
    counts = write_raw_mcap_streaming(folder / "flight.mcap", agents, seconds, 200, 30, (480, 640))
    rig = rig_for(folder, agents, camera=True, image_topic="camera/image_raw")
    n_img = sum(v for k, v in counts.items() if "camera" in k)
    n_raw_all, t_raw_all, t_ing = floor_and_ingest_alternating(
        folder / "flight.mcap", list(counts), rig, folder / "out"
    )
    key_raw, key_ing = ("raw", str(folder / "flight.mcap"), tuple(counts)), ("ingest", str(rig))
    cpu_raw = CPU[key_raw]
    cpu_ing = CPU[key_ing]
    import pyarrow.parquet as pq

    assert pq.read_table(folder / "out" / "frames.parquet", columns=["t_ns"]).num_rows == n_img
    # the costs an ingest cannot leave out, each measured alone (best of three): the scan (what the
    # floor does too), the manifest's sha256 of the input, and writing the frames table
    scan_s = min(scan_cpu(folder / "flight.mcap", list(counts)) for _ in range(3))
    sha_s = min(sha256_cpu(folder / "flight.mcap") for _ in range(3))
    write_s, frames_mb = min(frames_write_cpu(folder / "out") for _ in range(3))
    res = {
        "image_messages": n_img,
        "all_messages": sum(counts.values()),
        "file_mb": (folder / "flight.mcap").stat().st_size / 1e6,
        "frame_kb": 640 * 480 * 3 / 1e3,
        "raw_iter_all_messages_per_s": n_raw_all / t_raw_all,
        "ingest_all_messages_per_s": sum(counts.values()) / t_ing,
        "ingest_over_raw_all_topics": (sum(counts.values()) / t_ing) / (n_raw_all / t_raw_all),
        "raw_all_cpu_s": cpu_raw,
        "ingest_cpu_s": cpu_ing,
        "ingest_over_raw_all_topics_cpu": cpu_raw / cpu_ing,
        "ingest_over_raw_all_topics_cpu_median": CPU_MEDIAN[key_raw] / CPU_MEDIAN[key_ing],
        "ingest_over_raw_all_topics_median": WALL_MEDIAN[key_raw] / WALL_MEDIAN[key_ing],
        "raw_all_wall_s_median": WALL_MEDIAN[key_raw],
        "ingest_wall_s_median": WALL_MEDIAN[key_ing],
        "sha256_of_file_cpu_s": sha_s,
        "scan_cpu_s": scan_s,
        "frames_parquet_write_cpu_s": write_s,
        "frames_mb": frames_mb,
        "unavoidable_cpu_s": scan_s + sha_s + write_s,
        "best_possible_cpu_ratio": cpu_raw / (scan_s + sha_s + write_s),
    }
    import shutil

    shutil.rmtree(folder)
    return res


def bench_memory_raw(tmp: Path, file_bytes: float, shapes: list[tuple[int, int]]) -> list[dict]:
    """Peak RSS of a fresh ingest process for raw rgb8 MCAPs of about ``file_bytes`` (two agents,
    30 Hz cameras + 200 Hz IMU): the frames are 0.9 to 2.8 MB, so a reorder buffer or row group
    counted in frames alone would hold hundreds of MB."""
    out = []
    for h, w in shapes:
        folder = tmp / f"memraw{w}x{h}"
        folder.mkdir()
        seconds = max(0.2, round(file_bytes / (2 * 30 * w * h * 3), 1))
        counts = write_raw_mcap_streaming(folder / "flight.mcap", ["alpha", "bravo"], seconds, 200, 30, (h, w))
        rig = rig_for(folder, ["alpha", "bravo"], camera=True, image_topic="camera/image_raw", resolution=(w, h))
        rss, wall = ingest_peak_rss_mb(rig, folder / "out")
        out.append(
            {
                "encoding": "rgb8",
                "width": w,
                "height": h,
                "frame_mb": w * h * 3 / 1e6,
                "frames": sum(v for k, v in counts.items() if "camera" in k),
                "seconds": seconds,
                "file_mb": (folder / "flight.mcap").stat().st_size / 1e6,
                "peak_rss_mb": rss,
                "wall_s": wall,
            }
        )
        import shutil

        shutil.rmtree(folder)
    return out


def bench_euroc_csv(tmp: Path, n: int) -> dict:
    from vifuse_cli.io.asl import IMU_HEADER, read_imu_csv

    folder = tmp / "asl" / "mav0" / "imu0"
    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    t = T0 + np.arange(n, dtype=np.int64) * 5_000_000
    v = rng.normal(size=(n, 6))
    with (folder / "data.csv").open("w") as fh:
        fh.write(IMU_HEADER + "\n")
        block = 200_000
        for s in range(0, n, block):
            lines = [f"{t[i]}," + ",".join(repr(float(x)) for x in v[i]) for i in range(s, min(n, s + block))]
            fh.write("\n".join(lines) + "\n")
    t_parse, c_parse = float("inf"), float("inf")
    for _ in range(repeats()):
        t0, c0 = time.perf_counter(), time.process_time()
        rows = sum(len(b.t_ns) for b in read_imu_csv(folder / "data.csv"))
        t_parse, c_parse = min(t_parse, time.perf_counter() - t0), min(c_parse, time.process_time() - c0)
        assert rows == n
    rig = tmp / "asl-rig.yaml"
    rig.write_text(yaml.safe_dump({"vifuse_rig": 1, "agents": {"a": {"source": "asl", "imu": {}}}}))
    t_ing = timed_ingest(rig, tmp / "asl-out")
    return {
        "rows": n,
        "file_mb": (folder / "data.csv").stat().st_size / 1e6,
        "parse_rows_per_s": n / t_parse,
        "ingest_rows_per_s": n / t_ing,
        "parse_rows_per_cpu_s": n / c_parse,
        "parse_threads": 2,
    }


# ------------------------------------------------------------------------------------------ report


def run(tmp: Path) -> dict:
    quick = smoke()
    res = {
        "benchmark": "ingest",
        "smoke": quick,
        "machine": {
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "load_avg_1min": os.getloadavg()[0],
        },
        "mcap_imu": bench_mcap_imu(tmp, 5_000 if quick else 300_000),
        "mcap_images": bench_mcap_images(tmp, 2.0 if quick else 60.0),
        "euroc_csv": bench_euroc_csv(tmp, 50_000 if quick else 2_000_000),
        "mcap_raw_images": bench_mcap_raw_images(tmp, 0.4 if quick else 6.0),
        "memory": bench_memory(tmp, [2.0, 4.0] if quick else [60.0, 480.0]),
        "memory_raw": bench_memory_raw(tmp, 40e6 if quick else 2e9, [(480, 640), (720, 1280)]),
    }
    res["machine"]["load_avg_1min_end"] = os.getloadavg()[0]
    res["repeats"] = repeats()
    res["image_repeats"] = image_repeats()
    res["targets"] = {
        "mcap_imu_ingest_over_raw >= 0.7": res["mcap_imu"]["ingest_over_raw"] >= 0.7,
        "mcap_images_ingest_over_raw >= 0.7": res["mcap_images"]["ingest_over_raw_all_topics"] >= 0.7,
        "euroc_csv_rows_per_s >= 1e6": res["euroc_csv"]["parse_rows_per_s"] >= 1e6,
        "euroc_csv_rows_per_cpu_s >= 1e6": res["euroc_csv"]["parse_rows_per_cpu_s"] >= 1e6,
        "mcap_imu_ingest_over_raw_cpu >= 0.7": res["mcap_imu"]["ingest_over_raw_cpu"] >= 0.7,
        "mcap_images_ingest_over_raw_cpu >= 0.7": res["mcap_images"]["ingest_over_raw_all_topics_cpu"] >= 0.7,
        "mcap_raw_images_ingest_over_raw >= 0.7": res["mcap_raw_images"]["ingest_over_raw_all_topics"] >= 0.7,
        "mcap_raw_images_ingest_over_raw_cpu >= 0.7": res["mcap_raw_images"]["ingest_over_raw_all_topics_cpu"]
        >= 0.7,
        "peak_rss_mb <= 400": max(m["peak_rss_mb"] for m in res["memory"]) <= 400,
        "raw_rgb8_peak_rss_mb <= 400": max(m["peak_rss_mb"] for m in res["memory_raw"]) <= 400,
    }
    return res


def markdown(res: dict) -> str:
    i, g, c, r = res["mcap_imu"], res["mcap_images"], res["euroc_csv"], res["mcap_raw_images"]
    lines = [
        f"# Ingest speed ({'smoke' if res['smoke'] else 'full'} run)",
        "",
        f"Machine: {res['machine']['cpus']} CPUs, load average {res['machine']['load_avg_1min']:.1f} at the start, "
        f"{res['machine'].get('load_avg_1min_end', float('nan')):.1f} at the end",
        "(shared machine: absolute rates vary with load; the ratios are measured back to back in one run;",
        f"floor and ingest each best of {res.get('repeats', 1)}, wall and CPU separately; CPU ratios also as the",
        f"ratio of the medians; the image cases run floor and ingest alternately, {res.get('image_repeats', 1)} times",
        "each, and give the ratio of the median walls too).",
        "",
        "| measure | raw `iter_messages` floor | vifuse | ratio | target |",
        "|---|---|---|---|---|",
        f"| MCAP IMU msgs/s, whole ingest ({i['messages']} msgs, {i['file_mb']:.0f} MB) | "
        f"{i['raw_iter_messages_per_s']:,.0f} | {i['ingest_messages_per_s']:,.0f} | "
        f"{i['ingest_over_raw']:.2f}x | >= 0.7x |",
        f"| MCAP IMU msgs/s, read + decode only | {i['raw_iter_messages_per_s']:,.0f} | "
        f"{i['read_and_decode_messages_per_s']:,.0f} | {i['read_and_decode_over_raw']:.2f}x | |",
        f"| MCAP all msgs/s, IMU + {g['mean_jpeg_kb']:.0f} kB JPEG frames ({g['all_messages']} msgs, "
        f"{g['file_mb']:.0f} MB) | {g['raw_iter_all_messages_per_s']:,.0f} | "
        f"{g['ingest_all_messages_per_s']:,.0f} | {g['ingest_over_raw_all_topics']:.2f}x "
        f"(median {g.get('ingest_over_raw_all_topics_median', float('nan')):.2f}x) | >= 0.7x |",
        f"| MCAP all msgs/s, IMU + JPEG, read + decode + image checks only | "
        f"{g['raw_iter_all_messages_per_s']:,.0f} | {g['read_decode_check_all_messages_per_s']:,.0f} | "
        f"{g['read_decode_check_over_raw_all_topics']:.2f}x | |",
        f"| MCAP image msgs/s ({g['image_messages']} frames; vifuse: whole ingest of the file) | "
        f"{g['raw_iter_image_messages_per_s']:,.0f} | {g['ingest_image_messages_per_s_whole_file']:,.0f} | "
        f"{g['ingest_over_raw_image_topics']:.2f}x | |",
        f"| EuRoC CSV IMU rows/s, parse ({c['rows']} rows, {c['file_mb']:.0f} MB) | | "
        f"{c['parse_rows_per_s']:,.0f} | | >= 1,000,000 |",
        f"| EuRoC CSV IMU rows per CPU-second, parse | | {c['parse_rows_per_cpu_s']:,.0f} | | >= 1,000,000 |",
        f"| EuRoC CSV IMU rows/s, whole ingest | | {c['ingest_rows_per_s']:,.0f} | | |",
        f"| MCAP IMU, CPU seconds (all threads) | {i['raw_cpu_s']:.2f} | {i['ingest_cpu_s']:.2f} | "
        f"{i['ingest_over_raw_cpu']:.2f}x (median {i['ingest_over_raw_cpu_median']:.2f}x) | >= 0.7x |",
        f"| MCAP IMU + JPEG, CPU seconds (all threads) | {g['raw_all_cpu_s']:.2f} | "
        f"{g['ingest_cpu_s']:.2f} | "
        f"{g['ingest_over_raw_all_topics_cpu']:.2f}x (median {g['ingest_over_raw_all_topics_cpu_median']:.2f}x) | "
        ">= 0.7x |",
        f"| of which: sha256 of the input alone (hashlib, CPU s) | | {g.get('sha256_of_file_cpu_s', float('nan')):.2f} | | |",
        f"| MCAP all msgs/s, IMU + raw rgb8 640x480 frames ({r['all_messages']} msgs, {r['file_mb']:.0f} MB) | "
        f"{r['raw_iter_all_messages_per_s']:,.0f} | {r['ingest_all_messages_per_s']:,.0f} | "
        f"{r['ingest_over_raw_all_topics']:.2f}x (median {r['ingest_over_raw_all_topics_median']:.2f}x) | >= 0.7x |",
        f"| MCAP IMU + raw rgb8, CPU seconds (all threads) | {r['raw_all_cpu_s']:.2f} | {r['ingest_cpu_s']:.2f} | "
        f"{r['ingest_over_raw_all_topics_cpu']:.2f}x (median {r['ingest_over_raw_all_topics_cpu_median']:.2f}x) | "
        ">= 0.7x |",
        f"| of which: sha256 of the input alone (hashlib, CPU s) | | {r['sha256_of_file_cpu_s']:.2f} | | |",
        f"| of which: the MCAP scan alone (read, decompress, CRC; CPU s) | | {r['scan_cpu_s']:.2f} | | |",
        f"| of which: writing the frames table alone ({r['frames_mb']:.0f} MB of pixels, Parquet + kernel; CPU s) | | "
        f"{r['frames_parquet_write_cpu_s']:.2f} | | |",
        f"| MCAP IMU + raw rgb8: floor CPU over those three together (the best CPU ratio any ingest can reach) | "
        f"{r['raw_all_cpu_s']:.2f} | {r['unavoidable_cpu_s']:.2f} | {r['best_possible_cpu_ratio']:.2f}x | |",
        "",
        "Peak RSS of a fresh `ingest` process (IMU 200 Hz + 30 Hz JPEG, two agents):",
        "",
        "| recording | file MB | peak RSS MB | wall s |",
        "|---|---|---|---|",
    ]
    for m in res["memory"]:
        lines.append(f"| {m['seconds']:g} s | {m['file_mb']:.0f} | {m['peak_rss_mb']:.0f} | {m['wall_s']:.1f} |")
    lines += [
        "",
        "Peak RSS of a fresh `ingest` process, raw `sensor_msgs/msg/Image` rgb8 (30 Hz, two agents, + IMU 200 Hz):",
        "",
        "| frames | frame MB | file MB | peak RSS MB | wall s |",
        "|---|---|---|---|---|",
    ]
    for m in res["memory_raw"]:
        lines.append(
            f"| {m['frames']} x {m['width']}x{m['height']} | {m['frame_mb']:.2f} | {m['file_mb']:.0f} | "
            f"{m['peak_rss_mb']:.0f} | {m['wall_s']:.1f} |"
        )
    lines += [
        "",
        "Targets: " + ", ".join(f"{k}: {'pass' if v else 'FAIL'}" for k, v in res["targets"].items()),
        "",
    ]
    return "\n".join(lines)


def save(res: dict) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    name = "ingest-smoke" if res["smoke"] else "ingest"
    (RESULTS / f"{name}.json").write_text(json.dumps(res, indent=2) + "\n")
    (RESULTS / f"{name}.md").write_text(markdown(res))


@pytest.mark.benchmark
def test_bench_ingest(tmp_path):
    res = run(tmp_path)
    save(res)
    assert res["mcap_imu"]["messages"] > 0


if __name__ == "__main__":
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        r = run(Path(d))
    save(r)
    print(markdown(r))
