"""``vifuse solve``: every window of a dataset through the chosen methods -> OUT/solutions.parquet.

Windows come from ``vifuse_cli.window.read_windows(dataset, mode)`` (mode ``coop`` or ``single``).
They are spread over a process pool (``workers``; BLAS pinned to one thread per worker so the pool
does not oversubscribe the cores); each (window, method) gives one row of the ``solutions`` table
(schemas/solutions.schema.json). A one-line summary per method goes to stderr. Within one task the coop
windows' analytic solutions (method ``analytic``, ml's analytic start) are solved together
(:class:`BatchedAnalytic`: 12 ms per window in batches of 4, 6 ms in one of 57, against 19 ms alone, on a
detected 60 s flight), and so are the single-agent closed forms (:func:`solve_single_windows`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from vifuse_cli.errors import DatasetError, UsageError
from vifuse_cli.geometry import matrix_to_quat, roll_pitch_from_gravity
from vifuse_cli.log import Progress, logger
from vifuse_cli.parallel import ExecutorConfig, map_tasks
from vifuse_cli.schemas import load_table_schema
from vifuse_cli.solvers.problem import CoopWindow, SingleWindow, Solution

SOLVERS = ("coop", "single")

#: What a solve task imports (most of it lazily): the pool's fork server imports these once
#: (:func:`vifuse_cli.parallel.preload`) instead of every worker on its first task (~1 s of CPU each, scipy).
WORKER_MODULES = (
    "vifuse_cli.solvers.dataset", "vifuse_cli.solvers.coop", "vifuse_cli.solvers.coop_analytic",
    "vifuse_cli.solvers.single_agent", "vifuse_cli.solvers.single_batch", "vifuse_cli.window.table",
    "vifuse_cli.window.bias",
)


def _single_methods() -> tuple[dict[str, Callable[[SingleWindow], Solution]], str]:
    try:
        from vifuse_cli.solvers.single_agent import DEFAULT_SINGLE_METHOD, SINGLE_METHODS
    except ImportError as exc:
        raise UsageError("--solver single: the single-agent solvers are not installed in this build") from exc
    return dict(SINGLE_METHODS), DEFAULT_SINGLE_METHOD


def available_methods(solver: str) -> tuple[list[str], str]:
    """(method names in report order, default method) for ``solver``."""
    if solver == "coop":
        from vifuse_cli.solvers.coop import DEFAULT_COOP_METHOD, coop_methods

        return list(coop_methods()), DEFAULT_COOP_METHOD
    if solver == "single":
        methods, default = _single_methods()
        return list(methods), default
    raise UsageError(f"--solver {solver!r}: expected one of {', '.join(SOLVERS)}")


def parse_methods(solver: str, methods: str | Sequence[str]) -> list[str]:
    """``default``, ``all`` or a comma-separated list -> validated method names (UsageError otherwise)."""
    names, default = available_methods(solver)
    items = [m.strip() for m in (methods.split(",") if isinstance(methods, str) else methods) if m.strip()]
    if not items:
        raise UsageError(f"--method is empty; expected default, all, or some of {', '.join(names)}")
    out: list[str] = []
    for item in items:
        chosen = names if item == "all" else [default] if item == "default" else [item]
        for name in chosen:
            if name not in names:
                raise UsageError(f"--method {item!r}: unknown {solver} method; expected default, all, "
                                 f"or some of {', '.join(names)}")
            if name not in out:
                out.append(name)
    return out


def _nan_to_none(x: Any) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if np.isfinite(x) else None


def solution_row(window: CoopWindow | SingleWindow, solver: str, method: str, sol: Solution) -> dict[str, Any]:
    """One row of the solutions table (schema column names) from a Solution."""
    row: dict[str, Any] = {
        "window_id": int(window.window_id), "solver": solver, "method": method,
        "t_ref_ns": int(window.t_ref_ns), "status": sol.status,
        "n_candidates": len(sol.candidate_costs), "candidate_costs": [float(c) for c in sol.candidate_costs],
        "residual_rms_rad": _nan_to_none(sol.residual_rms_rad),
        "n_outliers": int(sol.extra["outliers"]) if sol.extra.get("outliers") is not None else None,
        "covariance": None if sol.covariance is None else [float(c) for c in np.asarray(sol.covariance).ravel()],
        "condition_number": _nan_to_none(sol.condition_number),
        "runtime_us": float(sol.extra.get("runtime_us", 0.0)),
    }
    if isinstance(window, CoopWindow):
        row["observer"], row["target"] = window.observer, window.target
    else:
        row["observer"], row["target"] = window.agent, None
        row["feature_ids"] = list(window.feature_ids) if sol.features is not None else None
    for prefix, vec in (("p", sol.position), ("v", sol.velocity), ("g", sol.gravity), ("ba", sol.accel_bias),
                        ("bg", sol.gyro_bias)):
        if vec is not None:
            for axis, value in zip("xyz", np.asarray(vec, float), strict=True):
                row[prefix + axis] = float(value)
    if sol.rotation is not None:
        for axis, value in zip(("qx", "qy", "qz", "qw"), matrix_to_quat(sol.rotation), strict=True):
            row[axis] = float(value)
    if sol.gravity is not None:
        roll, pitch = roll_pitch_from_gravity(sol.gravity)
        row["roll"], row["pitch"] = float(roll), float(pitch)
    if sol.features is not None:
        row["features_xyz"] = [float(x) for x in np.asarray(sol.features, float).ravel()]
    return row


def solve_window(window: CoopWindow | SingleWindow, solver: str, methods: list[str],
                 precomputed: dict[str, Solution] | None = None,
                 coop_initializers: dict[str, Callable[[CoopWindow], Solution]] | None = None) -> list[dict[str, Any]]:
    """All rows of one window (pure apart from timing). A window the window stage marked as not ok
    (gap_in_imu, too_few_bearings, ...) gets one row per method carrying that status, so every window
    is counted downstream and none silently disappears. ``precomputed``: single-agent solutions of this
    window already computed by method name (the batched paths, :func:`solve_single_windows`,
    :func:`solve_coop_windows`); ``coop_initializers``: closed forms ml runs lazily, by name
    (:func:`vifuse_cli.solvers.coop.solve_coop_window`)."""
    import time

    if window.status != "ok":
        detail = window.diagnostics.get("status_detail") if window.diagnostics else None
        status = window.status + (f": {detail} (window stage)" if detail else ": (window stage)")
        return [solution_row(window, solver, name, Solution(status=status)) for name in methods]

    if solver == "coop":
        from vifuse_cli.solvers.coop import solve_coop_window

        sols = solve_coop_window(window, methods, precomputed=precomputed,  # type: ignore[arg-type]
                                 initializers=coop_initializers)
        return [solution_row(window, solver, name, sol) for name, sol in sols.items()]
    table, _ = _single_methods()
    rows = []
    for name in methods:
        if precomputed and name in precomputed:
            rows.append(solution_row(window, solver, name, precomputed[name]))
            continue
        start = time.perf_counter()
        try:
            sol = table[name](window)  # type: ignore[arg-type]
        except (np.linalg.LinAlgError, FloatingPointError, ValueError) as exc:
            sol = Solution(status=f"solver_failed: {type(exc).__name__}: {exc}")
        sol.extra["runtime_us"] = (time.perf_counter() - start) * 1e6
        rows.append(solution_row(window, solver, name, sol))
    return rows


# single-agent methods with a batched path (constrain_gravity of single_batch.solve_batch)
BATCHED_SINGLE_METHODS = {"closed-form": False, "constrained": True}


def solve_single_windows(windows: list[SingleWindow], methods: list[str], batch: bool = True) -> list[dict[str, Any]]:
    """Rows of several single-agent windows: ``closed-form`` and ``constrained`` through the batched path
    (:func:`vifuse_cli.solvers.single_batch.solve_batch`: the same estimator and statuses, windows it must not
    take solved by the single-window function) when there are two or more solvable windows, the other methods
    window by window. ``runtime_us`` of a batched row is the batch's time divided by its windows."""
    import time

    solvable = [w for w in windows if w.status == "ok"]
    pre: dict[int, dict[str, Solution]] = {id(w): {} for w in solvable}
    if batch and len(solvable) > 1:
        from vifuse_cli.solvers.single_batch import solve_batch

        for name in methods:
            if name not in BATCHED_SINGLE_METHODS:
                continue
            start = time.perf_counter()
            try:
                res = solve_batch(solvable, BATCHED_SINGLE_METHODS[name])
            except (np.linalg.LinAlgError, FloatingPointError, ValueError) as exc:  # the per-window path says why
                logger.debug("solve single/%s: batched path failed (%s), window by window", name, exc)
                continue
            share = (time.perf_counter() - start) * 1e6 / len(solvable)
            for i, w in enumerate(solvable):
                sol = res.solution(i)
                sol.extra["runtime_us"] = share
                pre[id(w)][name] = sol
    return [row for w in windows for row in solve_window(w, "single", methods, pre.get(id(w)))]


class BatchedAnalytic:
    """Method A (coop_analytic) of several coop windows solved together by ``solve_analytic_batch`` (the same
    estimator vectorized over windows: P, V, R agree with the window-by-window ``solve_analytic`` to ~1e-8
    relative, the tolerance of its refinement), the first time one of them is asked for. A window outside the
    batch, or all of them when the batch raises, is solved alone. Each batched solution's ``runtime_us`` is the
    batch's time divided by its windows."""

    def __init__(self, windows: Sequence[CoopWindow]) -> None:
        self._windows = [w for w in windows if w.status == "ok"]
        self._solutions: dict[int, Solution] | None = None

    def _solve_all(self) -> dict[int, Solution]:
        from vifuse_cli.solvers.coop_analytic import solve_analytic_batch

        try:
            sols = solve_analytic_batch(self._windows) if len(self._windows) > 1 else []
        except (np.linalg.LinAlgError, FloatingPointError, ValueError) as exc:  # each window alone says why
            logger.debug("solve coop/analytic: batched path failed (%s), window by window", exc)
            sols = []
        return {id(w): sol for w, sol in zip(self._windows, sols, strict=False)}

    def __call__(self, window: CoopWindow) -> Solution:
        if self._solutions is None:
            self._solutions = self._solve_all()
        sol = self._solutions.get(id(window))
        if sol is None:
            from vifuse_cli.solvers.coop import _timed
            from vifuse_cli.solvers.coop_analytic import solve_analytic

            return _timed(solve_analytic, window)
        return sol


def solve_coop_windows(windows: list[CoopWindow], methods: list[str], batch: bool = True) -> list[dict[str, Any]]:
    """Rows of several coop windows. With ``batch`` the analytic solutions (method ``analytic``, and ml's
    analytic start when it needs one) come from one :class:`BatchedAnalytic` of the windows, computed the
    first time one is needed; everything else window by window (:func:`solve_window`)."""
    from vifuse_cli.solvers.coop import _analytic

    batched = BatchedAnalytic(windows) if batch and _analytic() is not None and (
        "analytic" in methods or "ml" in methods) else None
    rows = []
    for w in windows:
        pre = {"analytic": batched(w)} if batched is not None and "analytic" in methods and w.status == "ok" else None
        rows += solve_window(w, "coop", methods, pre, {"analytic": batched} if batched is not None else None)
    return rows


def _solve_list(windows: list, solver: str, methods: list[str]) -> list[dict[str, Any]]:
    if solver == "single":
        return solve_single_windows(windows, methods)
    return solve_coop_windows(windows, methods)


def _solve_chunk(args: tuple[list, str, list[str]]) -> list[dict[str, Any]]:
    windows, solver, methods = args
    return _solve_list(windows, solver, methods)


def solve_windows(windows: Iterable[CoopWindow | SingleWindow], solver: str, methods: list[str],
                  workers: int = 1) -> list[dict[str, Any]]:
    """Rows for every window and method of in-memory windows; ``workers > 1`` spreads chunks of windows
    over a process pool (BLAS threads pinned to 1, see vifuse_cli.parallel)."""
    windows = list(windows)
    config = ExecutorConfig("process", workers)  # validates workers (0 = all cores)
    n_chunks = min(len(windows), 4 * max(1, workers))
    chunks = [(windows[i::n_chunks], solver, methods) for i in range(n_chunks)]
    rows = [r for part in map_tasks(_solve_chunk, chunks, config) for r in part]
    rows.sort(key=lambda r: (r["window_id"], r["observer"], r["target"] or "", methods.index(r["method"])))
    return rows


def rows_table(rows: list[dict[str, Any]]) -> pa.Table:
    """The solutions table (schema order and types) from row dicts."""
    schema = load_table_schema("solutions").arrow()
    return pa.Table.from_pylist(rows, schema=schema)


def summarize(rows: list[dict[str, Any]], solver: str, methods: list[str]) -> list[str]:
    """One line per method: windows, ok share, median residual, median runtime, main failure reasons."""
    lines = []
    for name in methods:
        mine = [r for r in rows if r["method"] == name]
        ok = [r for r in mine if r["status"] == "ok"]
        res = [r["residual_rms_rad"] for r in ok if r["residual_rms_rad"] is not None]
        rt = [r["runtime_us"] for r in mine]
        reasons: dict[str, int] = {}
        for r in mine:
            if r["status"] != "ok":
                key = r["status"].split(":")[0]
                reasons[key] = reasons.get(key, 0) + 1
        share = 100.0 * len(ok) / len(mine) if mine else 0.0
        line = (f"solve {solver}/{name}: {len(mine)} windows, {len(ok)} ok ({share:.1f}%)"
                + (f", median residual {1e3 * float(np.median(res)):.3g} mrad" if res else "")
                + (f", median {float(np.median(rt)):.0f} us/window" if rt else ""))
        if reasons:
            line += "; " + ", ".join(f"{v} {k}" for k, v in sorted(reasons.items(), key=lambda kv: -kv[1]))
        lines.append(line)
    return lines




def _solve_row_group(task: tuple[str, int, int, int, str, list[str]]) -> list[dict[str, Any]]:
    """One task: read rows ``start:stop`` of one row group of windows.parquet by path, solve those windows
    (runs on any executor)."""
    from vifuse_cli.window.table import read_windows_row_group

    dataset, index, start, stop, solver, methods = task
    windows = read_windows_row_group(dataset, index, solver, only_ok=False, rows=(start, stop))
    if solver == "single":
        segments = static_segments(dataset)
        windows = [with_static_segment(w, segments.get(w.agent)) for w in windows]
    return _solve_list(windows, solver, methods)


def static_segments(dataset: Path | str) -> dict[str, dict[str, Any]]:
    """Per agent, the window stage's static segment (manifest.json ``window.agents.<a>.bias.static_segment``) as
    the diagnostics ``single_closed_form.STATIC_DIAGNOSTICS`` (suffix ``_1``), its middle on the windows' clock
    (plus the agent's clock offset); agents without one are left out."""
    import json

    try:
        manifest = json.loads((Path(dataset) / "manifest.json").read_text())
    except (OSError, ValueError):
        return {}
    out: dict[str, dict[str, Any]] = {}
    agents = (manifest.get("window") or {}).get("agents") or {}
    for agent, info in agents.items():
        seg = ((info or {}).get("bias") or {}).get("static_segment")
        if not seg:
            continue
        offset = int(((info or {}).get("clock_offset") or {}).get("offset_ns") or 0)
        out[agent] = {"static_accel_mean_1": [float(x) for x in seg["accel_mean"]],
                      "static_duration_s_1": float(seg["duration_s"]),
                      "static_mid_ns_1": (int(seg["start_ns"]) + int(seg["end_ns"])) // 2 + offset}
    return out


def with_static_segment(window: SingleWindow, segment: dict[str, Any] | None) -> SingleWindow:
    """The window with the static segment in its diagnostics, when its subtracted accelerometer bias is that
    segment's component along gravity (``accel=static``: the manifest describes the segment these windows used;
    else unchanged, and the solvers' accelerometer-bias prior stays isotropic)."""
    from dataclasses import replace

    from vifuse_cli.window.bias import accel_bias_along_gravity

    diag = window.diagnostics or {}
    subtracted = diag.get("accel_bias_1")
    if segment is None or subtracted is None or "accel=static" not in str(diag.get("bias_source_1") or ""):
        return window
    expected = accel_bias_along_gravity(segment["static_accel_mean_1"], window.gravity)
    if not np.allclose(np.asarray(subtracted, float), expected, rtol=0, atol=1e-9):
        return window
    return replace(window, diagnostics={**diag, **segment})


def solve_dataset(dataset: Path | str, solver: str = "coop", methods: str | Sequence[str] = "default",
                  workers: int = 0, executor: ExecutorConfig | None = None) -> Path:
    """Solve every window of ``dataset`` with ``methods``; write ``dataset/solutions.parquet``; return its path.

    Existing rows of the *other* solver are kept, so ``--solver coop`` and ``--solver single`` runs add up.
    Work is spread by the row groups of windows.parquet (the window stage writes ``WINDOWS_PER_ROW_GROUP``
    windows per group; an older table's large groups are cut into row ranges of that size): each task carries
    the dataset path, a row-group index and a row range, never window data, so the same tasks run on the
    local process pool or a Dask cluster.
    """
    from vifuse_cli.io.store import read_table, table_path, write_table

    if solver not in SOLVERS:
        raise UsageError(f"--solver {solver!r}: expected one of {', '.join(SOLVERS)}")
    names = parse_methods(solver, methods)
    dataset = Path(dataset)
    if not dataset.is_dir():
        raise DatasetError(f"{dataset}: not a dataset folder (run vifuse window first)")
    from vifuse_cli.window.table import WINDOWS_PER_ROW_GROUP, window_row_ranges

    config = executor or ExecutorConfig("process", workers)
    from vifuse_cli.parallel import preload

    preload(*WORKER_MODULES)
    tasks = [(str(dataset.absolute()), i, a, b, solver, names)
             for i, a, b in window_row_ranges(dataset, solver, WINDOWS_PER_ROW_GROUP)]
    progress = Progress(f"solve {solver}: windows")
    rows = []
    for part in map_tasks(_solve_row_group, tasks, config):
        rows.extend(part)
        progress.update(len({(r["window_id"], r["observer"], r["target"]) for r in part}))
    progress.close()
    rows.sort(key=lambda r: (r["window_id"], r["observer"], r["target"] or "", names.index(r["method"])))
    table = rows_table(rows)
    if table_path(dataset, "solutions").exists():
        old = read_table(dataset, "solutions")
        keep = old.filter(pc.not_equal(old["solver"], solver))
        if keep.num_rows:
            table = pa.concat_tables([keep, table.cast(keep.schema)])
    path = write_table(table, dataset, "solutions")
    if not rows:
        logger.warning("solve %s: %s has no %s windows; wrote an empty solutions table", solver, dataset, solver)
    for line in summarize(rows, solver, names):
        logger.info(line)
    return path
