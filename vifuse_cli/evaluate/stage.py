"""``vifuse evaluate OUT/``: read solutions, mocap, windows and the rig; write ``OUT/evaluation/``.

Output folder (written to a temporary sibling and renamed into place, so it is complete or absent):

- ``windows.parquet``   one row per window and method (schema ``schemas/evaluation.schema.json``)
- ``summary.json``      per solver and method: counts and error statistics
                        (``schemas/summary.jsonschema.json``); ``--json`` prints it on stdout
- ``report.md``         comparison tables, worst windows with their diagnostics, truth gaps
- ``*.png``             errors vs time with the excitation underneath, error distributions, top view
                        (skipped, with a note, when matplotlib is not installed)
- ``tum/``              estimated and true relative poses of B2 in B1 for ``evo_ape tum``
"""

from __future__ import annotations

import json
import logging
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path

import jsonschema
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq

from vifuse_cli.errors import DatasetError, UsageError
from vifuse_cli.evaluate import plots
from vifuse_cli.evaluate.evaluation import EvaluationInputs, evaluate_windows, excitation_grid, truth_check
from vifuse_cli.evaluate.report import build_summary, console_table, markdown_report, write_tum
from vifuse_cli.evaluate.truth import (
    NS,
    BodyTrack,
    TruthConfig,
    make_track,
    mocap_clock_offset,
    mocap_quality,
    sampled_truth_at,
)
from vifuse_cli.io.rig import Rig, load_dataset_rig
from vifuse_cli.io.store import atomic_path, read_table
from vifuse_cli.log import logger
from vifuse_cli.schemas import load_json_schema, load_table_schema

EVALUATION_DIR = "evaluation"


def _read_windows(out: Path) -> pd.DataFrame | None:
    """windows.parquet if present (its schema belongs to the window stage: read tolerantly)."""
    path = out / "windows.parquet"
    if not path.exists():
        return None
    try:
        dataset = ds.dataset(path, format="parquet", partitioning="hive" if path.is_dir() else None)
        names = [f.name for f in dataset.schema
                 if not (pa.types.is_list(f.type) or pa.types.is_large_list(f.type) or pa.types.is_binary(f.type)
                         or pa.types.is_large_binary(f.type) or pa.types.is_struct(f.type))]
        return dataset.to_table(columns=names).to_pandas()
    except (OSError, pa.ArrowInvalid) as exc:
        raise DatasetError(f"{path}: cannot read table 'windows': {exc}") from exc


def _select_methods(solutions: pd.DataFrame, methods: str | list[str] | None, path: Path) -> pd.DataFrame:
    available = sorted(solutions["method"].astype(str).unique())
    if methods is None or methods == "all" or methods == ["all"]:
        return solutions
    wanted = [m.strip() for m in (methods.split(",") if isinstance(methods, str) else methods) if m.strip()]
    unknown = [m for m in wanted if m not in available]
    if not wanted or unknown:
        raise UsageError(f"--methods: unknown method(s) {', '.join(map(repr, unknown)) or '(none given)'}; "
                         f"{path} has {', '.join(available) or 'no methods'} (or use all)")
    return solutions[solutions["method"].astype(str).isin(wanted)]


def build_tracks(mocap: pd.DataFrame, rig: Rig) -> tuple[dict[str, BodyTrack], list[str]]:
    """Body tracks per agent (T_B_M from the rig) and notes about agents without a rig mocap block."""
    notes: list[str] = []
    tracks: dict[str, BodyTrack] = {}
    for agent, rows in mocap.groupby("agent", sort=False):
        cfg = rig.agents.get(str(agent))
        if cfg is not None and cfg.mocap is not None:
            t_b_m = cfg.mocap.T_B_M
            if np.array_equal(np.asarray(t_b_m, dtype=float), np.eye(4)):
                notes.append(f"agent {agent}: T_B_M is the identity (given or by default): the mocap rigid body "
                             "frame is taken as the IMU frame; if the mocap body is defined elsewhere, give its pose "
                             "in B as mocap.T_B_M in the rig")
        else:
            t_b_m = np.eye(4)
            notes.append(f"agent {agent}: no mocap block in the rig, T_B_M taken as identity")
        tracks[str(agent)] = make_track(str(agent), rows["t_ns"].to_numpy(), rows[["px", "py", "pz"]].to_numpy(),
                                        rows[["qx", "qy", "qz", "qw"]].to_numpy(), t_b_m)
        if tracks[str(agent)].outliers:
            notes.append(f"agent {agent}: {tracks[str(agent)].outliers} mocap poses dropped as outliers (marker swaps, "
                         "flips or glitches: off the neighbouring samples' motion)")
    return tracks, notes


def window_clock_offsets(out: Path) -> dict[str, int]:
    """Each agent's clock offset (ns) to the mocap clock as the window stage found it (``manifest.json``
    window.agents.<a>.clock_offset.offset_ns; the window stage writes 0 for ``clock: common``); agents the
    manifest does not name are absent (0)."""
    try:
        manifest = json.loads((out / "manifest.json").read_text(encoding="utf-8"))
        clocks = manifest.get("window", {}).get("agents", {})
    except (OSError, ValueError, AttributeError):
        clocks = {}
    offsets: dict[str, int] = {}
    for agent, entry in (clocks.items() if isinstance(clocks, dict) else ()):
        offset = (entry.get("clock_offset") or {}).get("offset_ns", 0) if isinstance(entry, dict) else 0
        offsets[str(agent)] = int(offset) if isinstance(offset, int | float) else 0
    return offsets


def attach_gyro(tracks: dict[str, BodyTrack], out: Path, offsets_ns: dict[str, int] | None = None) -> dict[str, str]:
    """Give each track its agent's gyro samples (``OUT/imu.parquet``) on the mocap clock, for the gyro-aided
    rotation truth. The clock offset is ``offsets_ns`` (per agent, 0 for one not named), by default the window
    stage's (:func:`window_clock_offsets`). Returns, per agent, where its gyro came from or why there is none."""
    info: dict[str, str] = {}
    try:
        imu = read_table(out, "imu", columns=["agent", "t_ns", "gx", "gy", "gz"]).to_pandas()
    except (OSError, pa.ArrowInvalid, DatasetError) as exc:
        return {agent: f"no gyro ({exc.__class__.__name__}: no readable imu table): mocap-only rotation"
                for agent in tracks}
    offsets = window_clock_offsets(out) if offsets_ns is None else offsets_ns
    for agent, rows in imu.groupby("agent", sort=False):
        agent = str(agent)
        if agent not in tracks or len(rows) < 2:
            continue
        offset_ns = int(offsets.get(agent, 0))
        t_ns = rows["t_ns"].to_numpy(dtype=np.int64) + np.int64(offset_ns)
        rates = rows[["gx", "gy", "gz"]].to_numpy(dtype=float)
        keep = np.all(np.isfinite(rates), axis=1)
        order = np.argsort(t_ns[keep], kind="stable")
        t_s, rates = t_ns[keep][order].astype(float) * NS, rates[keep][order]
        first = np.concatenate([[True], np.diff(t_s) > 0])
        tracks[agent] = replace(tracks[agent], gyro_times=t_s[first], gyro_rates=rates[first])
        info[agent] = f"imu table, {int(first.sum())} samples, clock offset {offset_ns * NS:.4f} s"
    for agent in tracks:
        info.setdefault(agent, "no gyro samples in the imu table: mocap-only rotation")
    return info


def align_mocap_clocks(tracks: dict[str, BodyTrack], config: TruthConfig, notes: list[str]) -> dict[str, dict]:
    """Put each mocap track on the solutions' clock (``config.mocap_offset``): ``"estimate"`` estimates the
    mocap latency from the track's gyro (:func:`truth.mocap_clock_offset`) and removes it when usable, a
    number (s) is removed as given, ``"none"`` leaves the stamps. Replaces the tracks in place; returns
    per agent what was done (for summary.json) and appends a note per shifted or doubtful agent."""
    info: dict[str, dict] = {}
    for agent, track in list(tracks.items()):
        if config.mocap_offset == "none":
            continue
        if config.mocap_offset == "estimate":
            entry = mocap_clock_offset(track)
            applied = entry.get("offset_ms") if entry.get("usable") else None
            if "offset_ms" in entry and not entry["usable"]:
                notes.append(f"agent {agent}: mocap clock offset {entry['offset_ms']:.1f} ms not applied (gyro/mocap "
                             f"rate correlation {entry['correlation']:.2f}, second peak {entry['second_peak']}): "
                             "the truth may lag the IMU")
        else:
            applied = float(config.mocap_offset) * 1e3
            entry = {"offset_ms": applied, "given": True}
        entry["applied_ms"] = applied
        info[agent] = entry
        if applied is not None and len(track):
            tracks[agent] = replace(track, times=track.times - applied * 1e-3)
            if abs(applied) >= 1.0:
                notes.append(f"agent {agent}: mocap stamps are {applied:.1f} ms late against the IMU "
                             f"({'given' if entry.get('given') else 'estimated'}); removed before the truth")
    return info


def _no_overlap_error(table: pd.DataFrame, tracks: dict[str, BodyTrack], out: Path) -> DatasetError:
    t = table["t_ref_ns"].to_numpy(dtype=float) * NS
    spans = ", ".join(f"{a} [{tr.times[0]:.3f}, {tr.times[-1]:.3f}] s" if len(tr) else f"{a} (empty)"
                      for a, tr in tracks.items()) or "no agents"
    reason = table["reason"].dropna().iloc[0] if table["reason"].notna().any() else "unknown"
    return DatasetError(f"{out}: no solution has motion-capture truth: solutions t_ref span "
                        f"[{t.min():.3f}, {t.max():.3f}] s, mocap {spans} (first reason: {reason})")


def _evaluation_arrow(table: pd.DataFrame) -> pa.Table:
    schema = load_table_schema("evaluation")
    cols = [c for c in schema.names if c in table.columns]
    arrow = schema.conform(pa.Table.from_pandas(table[cols], preserve_index=False))
    for c in table.columns:
        if c.startswith("window_") and c not in schema.names:
            arrow = arrow.append_column(pa.field(c, pa.float64(), nullable=True),
                                        pa.array(table[c].to_numpy(dtype=float), type=pa.float64(), from_pandas=True))
    return arrow.replace_schema_metadata(schema.arrow().metadata)


def _simulator_truth(out: Path) -> tuple[pd.DataFrame, str] | None:
    """The simulator's exact truth for this dataset: ``OUT/truth.parquet``, else the ``truth.parquet`` that
    ``vifuse simulate`` writes next to the recording (found through the manifest's inputs)."""
    if (out / "truth.parquet").exists():
        return read_table(out, "truth").to_pandas(), str(out / "truth.parquet")
    try:
        manifest = json.loads((out / "manifest.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    for item in manifest.get("inputs", []) if isinstance(manifest, dict) else []:
        path = item.get("path") if isinstance(item, dict) else None
        if not path:
            continue
        source = Path(path)
        candidate = (source if source.is_dir() else source.parent) / "truth.parquet"
        if candidate.exists():  # a file, or a folder partitioned by agent
            try:
                return read_table(candidate.parent, "truth").to_pandas(), str(candidate)
            except (OSError, pa.ArrowInvalid, DatasetError) as exc:
                logger.warning("evaluate: %s: cannot read the simulator truth (%s); no truth check", candidate, exc)
                return None
    return None


def _simulator_check(out: Path, table: pd.DataFrame, gravity: float) -> dict | None:
    """When the dataset is a simulator recording (it has a ``truth`` table), check the mocap truth against it."""
    found = _simulator_truth(out)
    if found is None:
        return None
    truth, source = found
    needed = {"agent", "t_ns", "px", "py", "pz", "vx", "vy", "vz", "ax", "ay", "az", "qx", "qy", "qz", "qw"}
    if not needed <= set(truth.columns):
        logger.warning("evaluate: %s lacks %s; no truth check", source, ", ".join(sorted(needed - set(truth.columns))))
        return None
    simulator = {}
    for agent, rows in truth.groupby("agent", sort=False):
        def fn(t_query, rows=rows, agent=agent):
            return sampled_truth_at(str(agent), rows["t_ns"], rows[["px", "py", "pz"]], rows[["vx", "vy", "vz"]],
                                    rows[["ax", "ay", "az"]], rows[["qx", "qy", "qz", "qw"]], t_query)
        simulator[str(agent)] = fn
    return {"source": source, **truth_check(table, simulator, gravity)}


def truth_uncertainty(table: pd.DataFrame) -> dict:
    """Medians over rows with truth of the truth's predicted 1-sigma (per axis): coop P in mm, coop R and
    single R_W_B in deg (None when there are no such rows)."""
    def med(rows: pd.DataFrame, col: str, scale: float) -> float | None:
        v = rows[col].to_numpy(dtype=float)
        v = v[np.isfinite(v)]
        return float(np.median(v) * scale) if v.size else None

    with_truth = table[table["has_truth"]]
    coop, single = with_truth[with_truth["solver"] == "coop"], with_truth[with_truth["solver"] == "single"]
    return {"coop_position_mm_median": med(coop, "truth_position_sigma_m", 1e3),
            "coop_rotation_deg_median": med(coop, "truth_rotation_sigma_deg", 1.0),
            "single_rotation_deg_median": med(single, "truth_rotation_sigma_deg", 1.0)}


def _num(x: float | None) -> str:
    return "-" if x is None else f"{x:.3g}"


def _best_method(summary: dict) -> str | None:
    coop = summary["solvers"].get("coop", {})
    scored = [(e["errors"]["position_m"]["median"], m) for m, e in coop.items()
              if e["errors"].get("position_m", {}).get("median") is not None]
    return min(scored)[1] if scored else (next(iter(coop)) if coop else None)


#: the files the truth is prepared from (:func:`prepare_truth`): mocap poses, gyro samples, the rig's T_B_M
TRUTH_SOURCES = ("mocap.parquet", "imu.parquet", "rig.yaml")


@dataclass
class PreparedTruth:
    """The motion-capture truth of a dataset before any solution is looked at (:func:`prepare_truth`): the body
    tracks (gyro attached, on the solutions' clock), their notes, where the gyro and the clock offsets came from,
    and the excitation grid; with what it was prepared from, so :func:`evaluate_dataset` can tell it still holds."""

    tracks: dict[str, BodyTrack]
    notes: list[str]
    gyro_info: dict[str, str]
    clock_info: dict[str, dict]
    excitation: tuple[np.ndarray, dict[str, np.ndarray]]
    config: TruthConfig
    offsets_ns: dict[str, int]  # the IMU-to-mocap clock offsets the gyro was shifted by
    sources: dict[str, tuple | None] = field(default_factory=dict)  # TRUTH_SOURCES' files (_source_stamps)


def _source_stamps(out: Path) -> dict[str, tuple | None]:
    """(name, size, mtime_ns) of each file of each of TRUTH_SOURCES (a partitioned table is a folder); None when
    missing."""
    stamps: dict[str, tuple | None] = {}
    for name in TRUTH_SOURCES:
        path = out / name
        try:
            files = sorted(q for q in path.rglob("*") if q.is_file()) if path.is_dir() else [path]
            stamps[name] = tuple((q.relative_to(out).as_posix(), q.stat().st_size, q.stat().st_mtime_ns)
                                 for q in files)
        except OSError:
            stamps[name] = None
    return stamps


def prepare_truth(out: Path | str, config: TruthConfig | None = None, rig: Rig | None = None,
                  offsets_ns: dict[str, int] | None = None) -> PreparedTruth:
    """Everything :func:`evaluate_dataset` derives from the mocap, the gyro and the rig alone: it needs no
    solution, so ``vifuse run`` prepares it in a pool worker while the window and solve stages run (0.5 s of
    CPU on a 60 s flight). ``offsets_ns``: the gyro's clock offsets to the mocap (default: the window stage's,
    :func:`window_clock_offsets`). Raises :class:`DatasetError` for an unreadable or empty mocap table."""
    out = Path(out)
    config = config or TruthConfig()
    sources = _source_stamps(out)
    rig = rig or load_dataset_rig(out)
    mocap = read_table(out, "mocap").to_pandas()
    if mocap.empty:
        raise DatasetError(f"{out / 'mocap.parquet'}: the mocap table is empty: nothing to evaluate against")
    tracks, notes = build_tracks(mocap, rig)
    offsets = window_clock_offsets(out) if offsets_ns is None else dict(offsets_ns)
    gyro_info = attach_gyro(tracks, out, offsets) if config.gyro_aided or config.mocap_offset == "estimate" else {}
    clock_info = align_mocap_clocks(tracks, config, notes)
    if not config.gyro_aided:
        gyro_info = {}
    excitation = excitation_grid(tracks, config)
    return PreparedTruth(tracks, notes, gyro_info, clock_info, excitation, config,
                         {a: int(offsets.get(a, 0)) for a in tracks}, sources)


def prepare_truth_task(task: tuple[str, TruthConfig, dict[str, int] | None]) -> PreparedTruth | None:
    """Pool task: :func:`prepare_truth` of ``(OUT, config, offsets_ns)``, None when it cannot (the evaluate stage
    then prepares the truth itself, and reports the error) or when a source changed while it ran."""
    out, config, offsets_ns = task
    try:
        prepared = prepare_truth(out, config, offsets_ns=offsets_ns)
    except (DatasetError, OSError, ValueError):
        return None
    return prepared if prepared.sources == _source_stamps(Path(out)) else None


def _still_valid(prepared: PreparedTruth | None, out: Path, config: TruthConfig) -> bool:
    """Whether ``prepared`` is what :func:`prepare_truth` would return now: same config, same source files,
    and the gyro on the clock offsets the window stage's manifest now gives."""
    if prepared is None or prepared.config != config or prepared.sources != _source_stamps(out):
        return False
    now = window_clock_offsets(out)
    return all(now.get(agent, 0) == offset for agent, offset in prepared.offsets_ns.items())


def evaluate_dataset(dataset: Path | str, methods: str | list[str] | None = "all", json_out: bool = False,
                     config: TruthConfig | None = None, plots_enabled: bool = True,
                     prepared: PreparedTruth | None = None) -> dict:
    """Evaluate ``dataset/solutions.parquet`` against ``dataset/mocap.parquet``; write ``dataset/evaluation/``.

    Returns the summary (the content of summary.json). Raises :class:`DatasetError` when a table or
    the rig is missing or no solution overlaps the motion capture, :class:`UsageError` for an unknown
    ``methods`` entry. ``prepared``: the truth :func:`prepare_truth` made earlier; used only while it still holds
    (same config, source files and clock offsets), else prepared again here.
    """
    out = Path(dataset)
    config = config or TruthConfig()
    rig = load_dataset_rig(out)
    solutions = read_table(out, "solutions").to_pandas()
    if solutions.empty:
        raise DatasetError(f"{out / 'solutions.parquet'}: no solutions to evaluate (run solve first)")
    solutions = _select_methods(solutions, methods, out / "solutions.parquet")
    if _still_valid(prepared, out, config):
        logger.debug("evaluate: using the truth prepared beside the earlier stages")
    else:
        if prepared is not None:
            logger.debug("evaluate: the truth prepared beside the earlier stages no longer holds; preparing it again")
        prepared = prepare_truth(out, config, rig)
    assert prepared is not None
    windows = _read_windows(out)
    tracks, notes = prepared.tracks, list(prepared.notes)
    gyro_info, clock_info, excitation = prepared.gyro_info, prepared.clock_info, prepared.excitation
    inputs = EvaluationInputs(solutions=solutions, tracks=tracks, agent_order=rig.agent_names, gravity=rig.gravity,
                              landmarks_w=rig.landmarks_w, windows=windows, config=config, excitation=excitation)
    table = evaluate_windows(inputs)
    if not table["has_truth"].any():
        raise _no_overlap_error(table, tracks, out)
    if windows is None:
        notes.append("windows.parquet not found: window spans, window diagnostics and excitation RMS are empty")
    n_missing = int((~table["has_truth"]).sum())
    if n_missing:
        notes.append(f"{n_missing} of {len(table)} rows have no motion-capture truth (see 'Windows without truth')")
    match = table["feature_match"].dropna()
    if (match == "track-vote").any():
        notes.append("single-agent feature ids are not rig landmark indices (detector track ids): each id was "
                     "mapped to the rig landmark it is nearest to in most windows (one mapping for the whole "
                     "dataset, see feature_landmarks in windows.parquet)")
    if match.str.startswith("rig has no landmarks").any():
        notes.append("the rig has no landmarks: single-agent distance errors are not computed")

    t0 = min((tr.times[0] for tr in tracks.values() if len(tr)), default=0.0)
    files = {"windows.parquet": "one row per window and method (schemas/evaluation.schema.json)",
             "summary.json": "counts and error statistics per solver and method (schemas/summary.jsonschema.json)",
             "report.md": "this report"}
    if (table["solver"] == "coop").any():
        files["tum/"] = ("relative poses of B2 in B1, TUM format: "
                         "evo_ape tum tum/truth_<B1>-<B2>.tum tum/coop_<method>_<B1>-<B2>.tum")
        coop_rows = table[table["solver"] == "coop"]
        solved_any = coop_rows.groupby("method")["solved"].any()
        if not solved_any.all():
            notes.append("tum/: no estimate file for coop method(s) without a solved window: "
                         + ", ".join(sorted(solved_any.index[~solved_any.to_numpy()])))
    plot_note = None
    have_mpl = plots_enabled and plots.matplotlib_available()
    if plots_enabled and not have_mpl:
        plot_note = "plots skipped: matplotlib is not installed (pip install 'vifuse[plots]')"
    elif not plots_enabled:
        plot_note = ("plots skipped (not asked for: `vifuse evaluate OUT --plots` draws them from these tables; "
                     "`vifuse run` writes them with `[evaluate] plots = true` in its pipeline.toml)")
    check = _simulator_check(out, table, rig.gravity)
    if check is not None:
        notes.append(f"simulator recording: the mocap-derived truth of {check['rows']} rows deviates from the exact "
                     f"truth ({check['source']}) by median / max {_num(check['position_mm_median'])} / "
                     f"{_num(check['position_mm_max'])} mm (P), {_num(check['velocity_cms_median'])} / "
                     f"{_num(check['velocity_cms_max'])} cm/s (V), {_num(check['rotation_deg_median'])} / "
                     f"{_num(check['rotation_deg_max'])} deg (R), {_num(check['gravity_deg_median'])} / "
                     f"{_num(check['gravity_deg_max'])} deg (gravity)")
    truth_info = config.describe()
    if gyro_info:
        truth_info["gyro"] = gyro_info
    truth_info["mocap"] = {agent: {**mocap_quality(tr, config, truth=inputs.agent_truth.get(agent)),
                                   "clock_offset": clock_info.get(agent)}
                           for agent, tr in tracks.items()}
    truth_info["uncertainty"] = truth_uncertainty(table)
    summary = build_summary(table, out, truth_info, notes, files)
    if check is not None:
        summary["truth_check"] = check
    solvers_present = list(summary["solvers"])
    plot_files: list[str] = []
    if have_mpl:
        for s in solvers_present:
            plot_files += [f"errors_vs_time_{s}.png", f"error_distribution_{s}.png"]
        if "coop" in solvers_present:
            plot_files.append("top_view.png")
        for p in plot_files:
            files[p] = "plot"
    if plot_note:
        summary["notes"].append(plot_note)
    # the instance only: jsonschema.validate() also checks the schema against its metaschema on every call (0.04 s,
    # ten times the instance's check); tests/test_evaluate_stage.py validates with it
    schema = load_json_schema("summary")
    error = jsonschema.exceptions.best_match(jsonschema.validators.validator_for(schema)(schema).iter_errors(summary))
    if error is not None:
        raise error

    with atomic_path(out / EVALUATION_DIR) as tmp:
        tmp.mkdir(parents=True)
        pq.write_table(_evaluation_arrow(table), tmp / "windows.parquet", compression="zstd")
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
        write_tum(table, tmp / "tum")
        if have_mpl:
            grid, acc = excitation
            for s in solvers_present:
                exc = None
                if s == "coop":
                    pair = table[table["solver"] == "coop"][["observer", "target"]].dropna().drop_duplicates()
                    if len(pair) and pair.iloc[0, 0] in acc and pair.iloc[0, 1] in acc:
                        exc = np.linalg.norm(acc[pair.iloc[0, 1]] - acc[pair.iloc[0, 0]], axis=1)
                else:
                    agent = table[table["solver"] == s]["observer"].dropna()
                    if len(agent) and agent.iloc[0] in acc:
                        exc = np.linalg.norm(acc[agent.iloc[0]], axis=1)
                plots.plot_errors_vs_time(table, s, grid, exc, t0, tmp / f"errors_vs_time_{s}.png")
                plots.plot_error_distribution(table, s, tmp / f"error_distribution_{s}.png")
            if "coop" in solvers_present:
                plots.plot_top_view(table, tracks, _best_method(summary), config, tmp / "top_view.png")
        report = markdown_report(table, summary, t0, plot_files, None)
        (tmp / "report.md").write_text(report, encoding="utf-8")

    if logger.isEnabledFor(logging.INFO):
        sys.stderr.write(console_table(summary))
        sys.stderr.write(f"evaluation written to {out / EVALUATION_DIR} (report.md, summary.json, windows.parquet)\n")
    if json_out:
        sys.stdout.write(json.dumps(summary, indent=2) + "\n")
    return summary
