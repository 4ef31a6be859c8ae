"""``vifuse window OUT/``: time alignment, bias handling, whole-flight preintegration, windows.parquet.

Reads ``OUT/rig.yaml``, the ``imu`` and ``bearings`` tables (and ``mocap`` for ``clock: per-agent``),
then per agent: static segment -> biases (``--gyro-bias`` / ``--accel-bias``) -> clock offset to the
mocap clock -> one cumulative preintegration pass. Windows of ``length`` every ``stride`` on one grid
from the first time every agent's IMU runs; each is assembled in O(its bearings) (assemble.py) and streamed to
``OUT/windows.parquet`` in small batches (memory flat in the number of windows). What was used and
why goes to ``OUT/manifest.json`` under ``"window"``.

Pairs (coop): for each two agents in rig order, B1 is the first, unless it never observes the
other while the other observes it (then the roles swap so camera 1 is a real camera).
"""

from __future__ import annotations

import json
import logging
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow.compute as pc

from vifuse_cli.errors import DatasetError, UsageError
from vifuse_cli.imu.preintegration import integrate_flight
from vifuse_cli.io.rig import AgentConfig, Rig, load_dataset_rig
from vifuse_cli.io.store import TableWriter, read_table, table_path, write_json_atomic
from vifuse_cli.log import Progress
from vifuse_cli.solvers.problem import ImuNoiseParams
from vifuse_cli.window.assemble import (
    AgentImu,
    BearingSeries,
    Thresholds,
    iter_coop_windows,
    iter_single_windows,
    window_starts,
)
from vifuse_cli.window.bias import (
    BiasChoice,
    accel_bias_from_single,
    choose_bias,
    detect_static_segment,
    parse_bias_option,
)
from vifuse_cli.window.clock import ClockOffset, estimate_clock_offset
from vifuse_cli.window.imu_noise import effective_noise, measure_noise, noise_summary
from vifuse_cli.window.table import WINDOWS_PER_ROW_GROUP, rows_to_table, window_row

log = logging.getLogger("vifuse.window")
NS = 1e-9
BATCH_ROWS = 64
DEFAULT_SIGMA_PX = 0.5  # bearing sigma when the table has none: 0.5 px over the focal length


def _check_options(length: float, stride: float, mode: str, sync_tolerance: float, at: str,
                   gyro_bias: str, accel_bias: str) -> None:
    if not np.isfinite(length) or length <= 0:
        raise UsageError(f"--length {length}: expected a positive number of seconds")
    if not np.isfinite(stride) or stride <= 0:
        raise UsageError(f"--stride {stride}: expected a positive number of seconds")
    if mode not in ("coop", "single"):
        raise UsageError(f"--mode {mode!r}: expected coop or single")
    if not np.isfinite(sync_tolerance) or sync_tolerance < 0:
        raise UsageError(f"--sync-tolerance {sync_tolerance}: expected seconds >= 0")
    if at not in ("end", "start"):
        raise UsageError(f"--at {at!r}: expected end or start")
    parse_bias_option(gyro_bias, "--gyro-bias")
    parse_bias_option(accel_bias, "--accel-bias")


def _imu_arrays(table, agent: str, path: Path, gravity: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    sub = table.filter(pc.equal(table.column("agent"), agent))
    t = sub.column("t_ns").to_numpy()
    gyro = np.stack([sub.column(c).to_numpy() for c in ("gx", "gy", "gz")], axis=1)
    accel = np.stack([sub.column(c).to_numpy() for c in ("ax", "ay", "az")], axis=1)
    order = np.argsort(t, kind="stable")
    t, gyro, accel = t[order], gyro[order], accel[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    if not keep.all():
        log.warning("%s: agent %s: dropped %d IMU samples with a repeated time stamp", path, agent, int((~keep).sum()))
        t, gyro, accel = t[keep], gyro[keep], accel[keep]
    bad = ~(np.isfinite(gyro).all(axis=1) & np.isfinite(accel).all(axis=1))
    if bad.any():
        k = int(np.argmax(bad))
        raise DatasetError(f"{path}: agent {agent}: IMU sample at t_ns={t[k]} is not finite")
    if len(t) < 10:
        raise DatasetError(f"{path}: agent {agent}: only {len(t)} IMU samples")
    _check_units(path, agent, accel, gravity)
    return t.astype(np.int64), gyro, accel


def _check_units(path: Path, agent: str, accel: np.ndarray, gravity: float | None) -> None:
    """A flying or resting IMU reads a specific force of about g most of the time (hover: exactly g)."""
    if gravity is None:
        return
    median = float(np.median(np.linalg.norm(accel, axis=1)))
    if not 0.5 * gravity <= median <= 2.0 * gravity:
        hint = " (is the accelerometer in g instead of m/s^2?)" if abs(median - 1.0) < 0.3 else ""
        raise DatasetError(f"{path}: agent {agent}: median |accelerometer| is {median:.3g} m/s^2, expected about "
                           f"g = {gravity:g} m/s^2{hint}")


def _noise(agent: AgentConfig) -> ImuNoiseParams:
    n = agent.imu.noise
    return ImuNoiseParams(n.gyroscope_noise_density, n.gyroscope_random_walk, n.accelerometer_noise_density,
                          n.accelerometer_random_walk, n.update_rate)


def _camera_centre(agent: AgentConfig) -> np.ndarray:
    if agent.camera is not None and agent.camera.calibration is not None:
        return np.asarray(agent.camera.calibration.camera_centre_b, float)
    return np.zeros(3)


def _default_sigma(agent: AgentConfig) -> float:
    if agent.camera is not None and agent.camera.calibration is not None:
        return DEFAULT_SIGMA_PX / float(agent.camera.calibration.intrinsics[0])
    return DEFAULT_SIGMA_PX / 450.0


def _bearing_series(table, observer: str, target_filter, offset_ns: int, default_sigma: float,
                    landmarks: bool) -> BearingSeries:
    obs = table.column("observer")
    mask = pc.and_(pc.equal(obs, observer), target_filter)
    sub = table.filter(mask)
    if sub.num_rows == 0:
        return BearingSeries.empty()
    t = sub.column("t_ns").to_numpy().astype(np.int64) + np.int64(offset_ns)
    b = np.stack([sub.column(c).to_numpy(zero_copy_only=False) for c in ("bx", "by", "bz")], axis=1).astype(float)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    sig = sub.column("sigma_rad").to_numpy(zero_copy_only=False).astype(float)
    sig = np.where(np.isfinite(sig) & (sig > 0), sig, default_sigma)
    tags = None
    lists = [sub.column(c).to_pylist() for c in ("tag_bx", "tag_by", "tag_bz")]
    k = max((len(x) for x in lists[0] if x), default=0)
    if k:
        tags = np.full((sub.num_rows, k, 3), np.nan)
        for r, (xs, ys, zs) in enumerate(zip(*lists, strict=True)):
            if xs:
                n = min(len(xs), k)
                tags[r, :n] = np.stack([xs[:n], ys[:n], zs[:n]], axis=1)
    ids = None
    if landmarks:
        ids = np.array([s.split(":", 1)[1] for s in sub.column("target").to_pylist()])
    order = np.argsort(t, kind="stable")
    return BearingSeries(t[order], b[order], sig[order], None if tags is None else tags[order],
                         None if ids is None else ids[order])


def _read_manifest(dataset: Path) -> dict:
    path = dataset / "manifest.json"
    if not path.exists():
        return {}
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(doc, dict):
        raise DatasetError(f"{path}: expected a JSON object")
    return doc


def _clock_offsets(dataset: Path, rig: Rig, imu: dict, biases: dict[str, BiasChoice]) -> dict[str, ClockOffset | None]:
    if rig.clock != "per-agent":
        return {a: None for a in imu}
    try:
        mocap = read_table(dataset, "mocap")
    except DatasetError as exc:
        raise DatasetError(f"{rig.path}: clock: per-agent needs the mocap table to align clocks: {exc}") from exc
    out: dict[str, ClockOffset | None] = {}
    for agent, (t, gyro, _) in imu.items():
        sub = mocap.filter(pc.equal(mocap.column("agent"), agent))
        if sub.num_rows < 10:
            raise DatasetError(f"{table_path(dataset, 'mocap')}: clock: per-agent needs mocap poses of agent {agent} "
                               f"(found {sub.num_rows})")
        mt = sub.column("t_ns").to_numpy()
        order = np.argsort(mt)
        q = np.stack([sub.column(c).to_numpy() for c in ("qx", "qy", "qz", "qw")], axis=1)[order]
        try:
            est = estimate_clock_offset(t, gyro - np.asarray(biases[agent].gyro_bias), mt[order], q)
        except ValueError as exc:
            raise DatasetError(f"agent {agent}: cannot estimate its clock offset to mocap: {exc}") from exc
        if est.correlation < 0.5:
            log.warning("agent %s: clock offset %.4f s has a weak gyro/mocap correlation %.2f", agent, est.offset_s,
                        est.correlation)
        out[agent] = est
    return out


SINGLE_BIAS_MAX_WINDOWS = 40  # single-agent windows solved per agent for --accel-bias single (evenly spaced)


def _single_accel_bias(agent: str, flight_agent: AgentImu, cam: BearingSeries, starts: np.ndarray, length_ns: int,
                       at: str, gravity: float, th: Thresholds, start: BiasChoice) -> BiasChoice:
    """``--accel-bias single``: the accelerometer bias from the agent's own single-agent windows (landmark
    bearings, Martinelli 2012 with the bias as unknown; the ``ml`` method), median over windows; the static
    choice (with the reason) when there are too few. ``flight_agent`` is only used when ``cam`` has bearings
    (the solver and its scipy are imported only then)."""
    pick = starts
    if len(starts) > SINGLE_BIAS_MAX_WINDOWS:
        pick = starts[np.linspace(0, len(starts) - 1, SINGLE_BIAS_MAX_WINDOWS).round().astype(int)]
    estimates = []
    tried = 0
    if len(cam):
        from vifuse_cli.solvers.single_agent import ml

        for aw in iter_single_windows(flight_agent, cam, pick, length_ns, at, gravity, th):
            if aw.window.status != "ok":
                continue
            tried += 1
            sol = ml(aw.window)
            if sol.status == "ok" and sol.accel_bias is not None:
                estimates.append(np.asarray(sol.accel_bias, float))
    total, reason = accel_bias_from_single(start.accel_bias, np.array(estimates).reshape(-1, 3), tried)
    if total is None:
        (log.warning if len(cam) else log.info)("agent %s: --accel-bias single: %s; using the static estimate",
                                                agent, reason)
        return replace(start, accel_reason=f"{start.accel_reason}; --accel-bias single not possible: {reason}")
    return replace(start, accel_bias=tuple(float(x) for x in total), accel_source="single", accel_reason=reason)


def _mocap_gyro_biases(dataset: Path, rig: Rig, imu: dict, offsets: dict[str, int],
                       biases: dict[str, BiasChoice]) -> dict[str, BiasChoice]:
    """``--gyro-bias mocap``: each agent's gyro bias from its mocap rotations (bias.gyro_bias_from_mocap)."""
    from vifuse_cli.window.bias import gyro_bias_from_mocap

    try:
        mocap = read_table(dataset, "mocap")
    except DatasetError as exc:
        raise DatasetError(f"--gyro-bias mocap needs the mocap table: {exc}") from exc
    out = dict(biases)
    for agent, (t, gyro, _) in imu.items():
        sub = mocap.filter(pc.equal(mocap.column("agent"), agent))
        cfg = rig.agent(agent).mocap
        if sub.num_rows < 10 or cfg is None:
            raise DatasetError(f"{table_path(dataset, 'mocap')}: --gyro-bias mocap needs mocap poses of agent "
                               f"{agent} (found {sub.num_rows})")
        q = np.stack([sub.column(c).to_numpy() for c in ("qx", "qy", "qz", "qw")], axis=1)
        bias, used, spread = gyro_bias_from_mocap(t + np.int64(offsets[agent]), gyro, sub.column("t_ns").to_numpy(),
                                                  q, np.asarray(cfg.T_B_M)[:3, :3])
        if used < 3:
            raise DatasetError(f"agent {agent}: --gyro-bias mocap: IMU and mocap overlap for only {used} intervals")
        out[agent] = replace(biases[agent], gyro_bias=tuple(float(x) for x in bias), gyro_source="mocap",
                             gyro_reason=f"fit of the integrated gyro to the mocap rotations over {used} intervals "
                                         f"of 0.5 s (robust spread {np.array2string(spread, precision=4)} rad/s)")
    return out


def _pairs(names: list[str], cams: dict[tuple[str, str], BearingSeries]) -> list[tuple[str, str]]:
    pairs = []
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            if len(cams[(a, b)]) == 0 and len(cams[(b, a)]) > 0:
                pairs.append((b, a))
            else:
                pairs.append((a, b))
    return pairs


def _keep_other_mode(dataset: Path | str, mode: str, writer: TableWriter) -> None:
    """Copy the existing windows of the other mode, batch by batch, so `--mode coop` and `--mode single`
    runs add up in one table (as `solve --solver` does for solutions)."""
    import pyarrow.dataset as ds

    path = table_path(dataset, "windows")
    if not path.exists():
        return
    old = ds.dataset(path, format="parquet")
    if "mode" not in old.schema.names:
        return
    for batch in old.to_batches(filter=pc.field("mode") != mode, batch_size=256):
        if batch.num_rows:
            writer.write(batch)


def build_windows(dataset: Path | str, length: float = 3.0, stride: float = 1.0, mode: str = "coop",
                  sync_tolerance: float = 0.005, gyro_bias: str = "static", at: str = "end",
                  accel_bias: str = "static", thresholds: Thresholds | None = None) -> Path:
    """Write ``dataset/windows.parquet`` (module docstring); returns its path."""
    _check_options(length, stride, mode, sync_tolerance, at, gyro_bias, accel_bias)
    started = time.perf_counter()
    dataset = Path(dataset)
    rig = load_dataset_rig(dataset)
    th = thresholds or Thresholds()
    imu_table = read_table(dataset, "imu")
    imu_path = table_path(dataset, "imu")
    present = set(imu_table.column("agent").to_pylist()) if imu_table.num_rows else set()
    names = [a for a in rig.agent_names if a in present]
    for extra in sorted(present - set(rig.agent_names)):
        log.warning("%s: agent %s is not in the rig; ignored", imu_path, extra)
    if mode == "coop" and len(names) < 2:
        raise DatasetError(f"{imu_path}: coop windows need IMU data of two agents; found {', '.join(names) or 'none'}")
    if not names:
        raise DatasetError(f"{imu_path}: no IMU samples of any rig agent ({', '.join(rig.agent_names)})")
    imu = {a: _imu_arrays(imu_table, a, imu_path, rig.gravity) for a in names}
    del imu_table
    # biases from each agent's static segment
    biases: dict[str, BiasChoice] = {}
    single_accel = accel_bias.strip().lower() == "single"
    for a in names:
        t, g, f = imu[a]
        n = rig.agent(a).imu.noise
        seg = detect_static_segment(t, g, f, rig.gravity, n.gyroscope_noise_density, n.accelerometer_noise_density)
        biases[a] = choose_bias(gyro_bias, "static" if single_accel else accel_bias, seg, rig.gravity)
        if biases[a].gyro_source == "zero" and seg is None and gyro_bias.strip().lower() == "static":
            log.warning("agent %s: no static segment found; gyro bias assumed zero (with motion capture: "
                        "--gyro-bias mocap)", a)
    clocks = _clock_offsets(dataset, rig, imu, biases)
    offsets = {a: (clocks[a].offset_ns if clocks[a] is not None else 0) for a in names}
    if gyro_bias.strip().lower() == "mocap":
        biases = _mocap_gyro_biases(dataset, rig, imu, offsets, biases)
    agents: dict[str, AgentImu] = {}
    noise_notes: dict[str, dict] = {}
    for a in names:
        t, g, f = imu[a]
        cfg = rig.agent(a)
        flight = integrate_flight(t + np.int64(offsets[a]), g, f, biases[a].gyro_bias, biases[a].accel_bias,
                                  jacobians=(mode == "single"))
        # every window (coop and single): the white-noise level the flight shows (aliased propeller vibration:
        # imu_noise) where it exceeds the rig's; the measured level rides along in the windows' diagnostics
        # (measured_*_noise_density_i), so the solvers know it was measured (single ml: robustness_findings F13)
        stated = _noise(cfg)
        measured = measure_noise(t, g, f)
        noise = effective_noise(stated, measured)
        level = measured.level() if measured is not None and len(measured) else None
        noise_notes[a] = {**noise_summary(stated, measured), "gyro_noise_density_used": noise.gyro_noise_density,
                          "accel_noise_density_used": noise.accel_noise_density}
        if noise != stated:
            log.warning("agent %s: the IMU's white noise in %s Hz is %.3g rad/s/sqrt(Hz) and %.3g m/s^2/sqrt(Hz) "
                        "(%.1f x and %.1f x the rig's densities: aliased vibration?); the windows use the larger",
                        a, "-".join(f"{x:g}" for x in measured.band_hz), *measured.level(),
                        measured.level()[0] / stated.gyro_noise_density, measured.level()[1] / stated.accel_noise_density)
        agents[a] = AgentImu(a, flight, noise, _camera_centre(cfg), np.asarray(cfg.tags_b, float).reshape(-1, 3),
                             measured_noise=level)
    bearings = read_table(dataset, "bearings")
    ok = pc.and_(pc.equal(bearings.column("status"), "ok"), pc.is_valid(bearings.column("bx")))
    bearings = bearings.filter(ok)
    length_ns, stride_ns = round(length / NS), round(stride / NS)
    # one grid for every pair / agent (window ids line up): from when every agent's IMU runs, to the last
    # sample of any (windows past an agent's IMU end are no_imu rows, not missing)
    t_first = max(ag.flight.t0_ns for ag in agents.values())
    t_last = max(ag.flight.t_end_ns for ag in agents.values())
    starts = window_starts(t_first, t_last, length_ns, stride_ns)
    if single_accel and mode == "coop":  # single-agent windows estimate their own bias: static for them
        for a in names:
            cam = _bearing_series(bearings, a, pc.starts_with(bearings.column("target"), "landmark:"), offsets[a],
                                  _default_sigma(rig.agent(a)), True)
            # no landmark bearings: no single-agent window to solve, so no pass with the bias Jacobians either
            # (the same noise model as the single windows: the measured level where it exceeds the rig's)
            single_agent = agents[a] if len(cam) == 0 else replace(agents[a], flight=integrate_flight(
                imu[a][0] + np.int64(offsets[a]), imu[a][1], imu[a][2], biases[a].gyro_bias, biases[a].accel_bias,
                jacobians=True))
            biases[a] = _single_accel_bias(a, single_agent, cam, starts, length_ns, at, rig.gravity, th, biases[a])
            if biases[a].accel_source == "single":
                t, g, f = imu[a]
                agents[a] = replace(agents[a], flight=integrate_flight(t + np.int64(offsets[a]), g, f,
                                                                       biases[a].gyro_bias, biases[a].accel_bias))
    del imu
    tol_ns = round(sync_tolerance / NS)
    meta = {a: {"gyro_bias": biases[a].gyro_bias, "accel_bias": biases[a].accel_bias,
                "bias_source": f"gyro={biases[a].gyro_source};accel={biases[a].accel_source}",
                "clock_offset_ns": offsets[a]} for a in names}
    counts: Counter[str] = Counter()
    rows: list[dict] = []
    pair_list: list[list[str]] = []
    n_units = max(1, len(names) * (len(names) - 1) // 2) if mode == "coop" else len(names)
    progress = Progress("window", total=len(starts) * n_units)
    with TableWriter(dataset, "windows", row_group_rows=WINDOWS_PER_ROW_GROUP) as writer:
        _keep_other_mode(dataset, mode, writer)

        def emit(row: dict) -> None:
            rows.append(row)
            counts[row["status"]] += 1
            progress.update()
            if len(rows) >= BATCH_ROWS:
                writer.write(rows_to_table(rows))
                rows.clear()

        if mode == "coop":
            target_col = bearings.column("target")
            cams = {(o, t): _bearing_series(bearings, o, pc.equal(target_col, t), offsets[o],
                                            _default_sigma(rig.agent(o)), False)
                    for o in names for t in names if o != t}
            for b1, b2 in _pairs(names, cams):
                pair_list.append([b1, b2])
                for aw in iter_coop_windows(agents[b1], agents[b2], cams[(b1, b2)], cams[(b2, b1)], starts,
                                            length_ns, at, rig.gravity, tol_ns, th):
                    emit(window_row(aw, aw.window.t_start_ns + length_ns, meta[b1], meta[b2]))
        else:
            lm = pc.starts_with(bearings.column("target"), "landmark:")
            for a in names:
                cam = _bearing_series(bearings, a, lm, offsets[a], _default_sigma(rig.agent(a)), True)
                if len(cam) == 0:
                    log.warning("agent %s has no landmark bearings: its single-agent windows are too_few_bearings", a)
                for aw in iter_single_windows(agents[a], cam, starts, length_ns, at, rig.gravity, th):
                    emit(window_row(aw, aw.window.t_start_ns + length_ns, meta[a]))
        if rows:
            writer.write(rows_to_table(rows))
            rows.clear()
    progress.close()
    out = table_path(dataset, "windows")
    manifest = _read_manifest(dataset)
    old_window = manifest.get("window")
    old_by_mode = old_window.get("by_mode", {}) if isinstance(old_window, dict) else {}
    manifest["window"] = {
        "parameters": {"length_s": length, "stride_s": stride, "mode": mode, "sync_tolerance_s": sync_tolerance,
                       "gyro_bias": gyro_bias, "accel_bias": accel_bias, "at": at},
        "clock": rig.clock,
        "agents": {a: {"bias": biases[a].as_dict(),
                       "clock_offset": clocks[a].as_dict() if clocks[a] is not None else
                       {"offset_s": 0.0, "offset_ns": 0, "method": "clock: common (no alignment)"},
                       "imu_noise": noise_notes[a],
                       "imu_samples": len(agents[a].flight), "imu_rate_hz": 1.0 / agents[a].nominal_dt_s,
                       "imu_span_ns": [agents[a].flight.t0_ns, agents[a].flight.t_end_ns]} for a in names},
        "grid": {"t_first_ns": int(t_first), "t_last_ns": int(t_last), "starts": len(starts),
                 "rule": "t_start = t_first + window_id * stride, t_first = latest first IMU sample of the agents"},
        "pairs": pair_list,
        "windows": int(sum(counts.values())),
        "status_counts": dict(sorted(counts.items())),
        "thresholds": th.__dict__,
        "runtime_s": time.perf_counter() - started,
    }
    # windows.parquet keeps the other mode's rows (see _keep_other_mode): keep its summary too
    by_mode = dict(old_by_mode) if isinstance(old_by_mode, dict) else {}
    by_mode[mode] = {k: manifest["window"][k] for k in ("parameters", "pairs", "windows", "status_counts")}
    manifest["window"]["by_mode"] = by_mode
    write_json_atomic(dataset / "manifest.json", manifest)
    total = sum(counts.values())
    biases_used = "; ".join(f"{a}: gyro {biases[a].gyro_source}, accel {biases[a].accel_source}" for a in names)
    clock_note = ", ".join(f"{a} {offsets[a] * 1e-6:+.2f} ms" for a in names) if rig.clock == "per-agent" else "common"
    log.info("window: %d %s rows (%s) -> %s; biases %s; clock %s", total, mode,
             ", ".join(f"{k} {v}" for k, v in sorted(counts.items())), out, biases_used, clock_note)
    if total == 0:
        log.warning("no window of %.2f s fits in the IMU span (%.2f s)", length, (t_last - t_first) * NS)
    return out


__all__ = ["build_windows"]
