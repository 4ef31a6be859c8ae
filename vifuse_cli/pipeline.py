"""``vifuse run``: the stages chained, resumable, locked, and safe against interruption.

Each stage records, in ``OUT/.vifuse/stages.json``, the content hashes of its inputs, its
parameters and the hashes of its outputs. A re-run skips a stage whose record still matches
(same inputs, same parameters, outputs present and unchanged) and redoes the rest; ``--force``
redoes everything. A stage also reruns when the vifuse code that produced it changed (a fingerprint of
the package's source and schemas, so a development checkout with an unchanged version string is not
trusted blindly). Each record keeps the stage's wall and CPU seconds (the process and its reaped
workers), which ``--json`` reports per stage. Because every stage writes its tables atomically, an interrupted run leaves
the previous outputs intact and the next run resumes from the first stage that did not finish.

A lock file next to the output folder (``OUT.vifuse-lock``: the ingest stage replaces OUT as a
whole, so the lock cannot live inside it) refuses a second run on the same OUT while the first
is alive; a lock whose process is gone is stale and taken over with a warning.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import resource
import socket
import sys
import time
import tomllib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vifuse_cli import __version__
from vifuse_cli.errors import DatasetError, LockError, UsageError
from vifuse_cli.io.store import write_json_atomic
from vifuse_cli.log import logger
from vifuse_cli.parallel import ExecutorConfig

STATE_DIR = ".vifuse"
STATE_FILE = "stages.json"

# Every parameter `vifuse run` passes to a stage, with its default. pipelines/pipeline.toml documents
# the same table (a test keeps them equal); a --config file overrides any subset.
STAGE_DEFAULTS: dict[str, dict[str, Any]] = {
    "detect": {"enabled": True},
    "window": {"length": 3.0, "stride": 1.0, "sync_tolerance": 0.005, "gyro_bias": "static", "accel_bias": "single",
               "at": "end"},
    # the default (most accurate, measured) method of each solver: one answer per window; "all" compares every
    # method (opt-in; pipelines/pipeline.toml says what it costs, benchmarks/results/end_to_end.md measures it)
    "solve": {"coop_methods": "default", "single_methods": "default"},
    # plots are opt-in here (matplotlib's import and three figures were ~2 s of CPU per flight); report.md,
    # summary.json and the tables are complete without them, and `vifuse evaluate OUT --plots` draws them later
    "evaluate": {"methods": "all", "plots": False, "mocap_offset": "estimate"},
    "executor": {"kind": "process", "workers": 0, "scheduler": ""},
}


def load_config(path: Path | None) -> dict[str, dict[str, Any]]:
    """Stage parameters: the defaults, overridden by a pipeline.toml; unknown keys are errors."""
    config = {stage: dict(values) for stage, values in STAGE_DEFAULTS.items()}
    if path is None:
        return config
    try:
        doc = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise UsageError(f"--config {path}: file not found") from exc
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UsageError(f"--config {path}: invalid TOML ({exc})") from exc
    for stage, values in doc.items():
        if stage not in config or not isinstance(values, dict):
            raise UsageError(f"--config {path}: unknown section [{stage}]; expected one of {', '.join(config)}")
        for key, value in values.items():
            if key not in config[stage]:
                raise UsageError(f"--config {path}: unknown key {stage}.{key}; expected one of "
                                 f"{', '.join(config[stage])}")
            default = config[stage][key]
            if type(value) is not type(default) and not (isinstance(default, float) and isinstance(value, int)):
                raise UsageError(f"--config {path}: key {stage}.{key}: expected {type(default).__name__}, "
                                 f"got {value!r}")
            config[stage][key] = float(value) if isinstance(default, float) else value
    from vifuse_cli.evaluate.truth import parse_mocap_offset

    parse_mocap_offset(config["evaluate"]["mocap_offset"], f"--config {path}: key evaluate.mocap_offset")
    return config


# ----------------------------------------------------------------------------------------------- hashing

def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass
class HashCache:
    """Content hashes of files, reused while a file's (size, mtime_ns) is unchanged."""

    entries: dict[str, list[Any]] = field(default_factory=dict)

    def file(self, path: Path) -> str:
        st = path.stat()
        key = str(path.resolve())
        hit = self.entries.get(key)
        if hit and hit[0] == st.st_size and hit[1] == st.st_mtime_ns:
            return str(hit[2])
        digest = _sha256_file(path)
        self.entries[key] = [st.st_size, st.st_mtime_ns, digest]
        return digest

    def path(self, path: Path) -> str | None:
        """Hash of a file, or of a folder's files (names + contents, sorted); None if missing."""
        if path.is_file():
            return self.file(path)
        if not path.is_dir():
            return None
        h = hashlib.sha256()
        for p in sorted(q for q in path.rglob("*") if q.is_file() and not q.name.startswith(".tmp")):
            h.update(str(p.relative_to(path)).encode())
            h.update(self.file(p).encode())
        return h.hexdigest()


def _stamp(path: Path) -> Any:
    """(size, mtime_ns) of a file, the sorted (name, size, mtime_ns) of a folder's files, None if missing:
    what tells whether a path changed while a stage ran (as :class:`HashCache` trusts it to)."""
    try:
        st = path.stat()
    except OSError:
        return None
    if not path.is_dir():
        return (st.st_size, st.st_mtime_ns)
    return tuple(sorted((str(q.relative_to(path)), q.stat().st_size, q.stat().st_mtime_ns)
                        for q in path.rglob("*") if q.is_file() and not q.name.startswith(".tmp")))


def _seed_from_manifest(cache: HashCache, out: Path, stamps: dict[Path, Any]) -> None:
    """The ingest stage hashes each recording it reads, with the read itself (``OUT/manifest.json``
    ``inputs[].sha256``): reuse those instead of reading a recording a second time (a 60 s flight's MCAP is
    170 MB), for the input files that did not change while ingest ran."""
    try:
        listed = json.loads((out / "manifest.json").read_text()).get("inputs") or []
    except (OSError, ValueError, AttributeError):
        return
    for entry in listed:
        if not isinstance(entry, dict) or not isinstance(entry.get("path"), str):
            continue
        sha = entry.get("sha256")
        if not isinstance(sha, str) or len(sha) != 64:
            continue
        path = Path(entry["path"])
        stamp = stamps.get(path)
        if stamp is None or not path.is_file() or _stamp(path) != stamp or stamp[0] != entry.get("size"):
            continue
        cache.entries[str(path.resolve())] = [stamp[0], stamp[1], sha]


def _params_hash(params: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(params, sort_keys=True, default=str).encode()).hexdigest()


# ----------------------------------------------------------------------------------------------- lock

@contextlib.contextmanager
def output_lock(out: Path) -> Iterator[Path]:
    """Hold ``OUT.vifuse-lock`` (pid, host) for the duration; stale locks of dead processes are taken."""
    lock = out.with_name(out.name + ".vifuse-lock")
    try:
        lock.parent.mkdir(parents=True, exist_ok=True)
    except FileExistsError as exc:  # a parent of OUT is a regular file
        raise UsageError(f"--out {out}: cannot create the folder {lock.parent}: "
                         f"{Path(exc.filename or lock.parent)} is not a folder") from exc
    except OSError as exc:
        raise UsageError(f"--out {out}: cannot create the folder {lock.parent}: "
                         f"{os.strerror(exc.errno or errno.EIO)}") from exc
    me = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time()}
    for _attempt in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            holder = _read_lock(lock)
            if holder is not None and _alive(holder):
                raise LockError(f"{out}: another vifuse run (pid {holder.get('pid')} on {holder.get('host')}) "
                                f"holds {lock}; wait for it or stop it") from None
            logger.warning("removing stale lock %s (process %s is gone)", lock,
                           holder.get("pid") if holder else "?")
            with contextlib.suppress(FileNotFoundError):
                lock.unlink()
            continue
        except OSError as exc:
            raise UsageError(f"cannot create the lock {lock}: {os.strerror(exc.errno or errno.EIO)}") from exc
        with os.fdopen(fd, "w") as fh:
            json.dump(me, fh)
        break
    else:  # pragma: no cover - lost a race twice
        raise LockError(f"{out}: could not take the lock {lock}")
    try:
        yield lock
    finally:
        with contextlib.suppress(FileNotFoundError):
            if (_read_lock(lock) or {}).get("pid") == me["pid"]:
                lock.unlink()


def _read_lock(lock: Path) -> dict[str, Any] | None:
    try:
        return json.loads(lock.read_text())
    except (OSError, ValueError):
        return None


def _alive(holder: dict[str, Any]) -> bool:
    if holder.get("host") != socket.gethostname():
        return True  # cannot check another machine's processes: assume alive
    pid = holder.get("pid")
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


# ----------------------------------------------------------------------------------------------- stages

@dataclass
class Stage:
    """One pipeline step: ``run(ctx)`` does the work; inputs/outputs are paths relative to OUT
    (inputs may also be absolute paths outside OUT, e.g. the recordings)."""

    name: str
    run: Callable[[RunContext], None]
    inputs: Callable[[RunContext], list[Path]]
    outputs: list[str]
    params: dict[str, Any]
    worker_modules: tuple[str, ...] = ()  # what its pool tasks import (preloaded by the fork server)
    #: may run in a child forked from this process while this process imports the task modules and forks the
    #: pool (run_stages): only for a stage that runs before any pool task and shares no state in memory
    overlaps_pool_start: bool = False
    #: what ``run`` imports in this process (the stage's own module, pandas, scipy ...): imported by run_stages
    #: while a stage that overlaps the pool start runs in its child, not one after the other with it
    modules: tuple[str, ...] = ()


@dataclass
class RunContext:
    rig_path: Path
    out: Path
    config: dict[str, dict[str, Any]]
    workers: int
    quiet: bool = False

    @property
    def executor(self) -> ExecutorConfig:
        e = self.config["executor"]
        return ExecutorConfig(e["kind"], self.workers, e["scheduler"] or None)


def _rig_inputs(ctx: RunContext) -> list[Path]:
    from vifuse_cli.io.rig import load_rig

    rig = load_rig(ctx.rig_path)
    paths = [rig.path]
    for a in rig.agents.values():
        paths.append(a.source)
        paths += [p for p in (a.imu.kalibr, a.imu.file) if p is not None]
        if a.camera is not None:
            paths += [p for p in (a.camera.camchain, a.camera.folder) if p is not None]
        if a.mocap is not None and a.mocap.file is not None:
            paths.append(a.mocap.file)
    if rig.bearings is not None:
        paths.append(rig.bearings)
    return list(dict.fromkeys(paths))


def _dataset_rig(ctx: RunContext) -> Any:
    from vifuse_cli.io.rig import load_dataset_rig

    return load_dataset_rig(ctx.out)


def _has_cameras(rig: Any) -> bool:
    return rig.bearings is None and any(a.camera is not None for a in rig.agents.values())


def _has_landmark_bearings(out: Path) -> bool:
    import pyarrow.compute as pc

    from vifuse_cli.io.store import read_table, table_path

    if not table_path(out, "bearings").exists():
        return False
    targets = read_table(out, "bearings", columns=["target", "status"])
    landmark = pc.starts_with(targets["target"], "landmark:")
    return bool(pc.any(pc.and_(landmark, pc.equal(targets["status"], "ok"))).as_py())


def _nothing_to_solve(out: Path, rig: Any) -> DatasetError:
    """One agent and no static tag seen: neither solver has anything to work on (the error, not an empty run
    that ends in evaluate with 'no solutions table')."""
    import pyarrow.compute as pc

    from vifuse_cli.io.store import read_table, table_path

    seen = "there is no bearings table"
    if getattr(rig, "landmarks_w", None) is None:
        seen = "the rig lists no landmarks"
    elif table_path(out, "bearings").exists():
        rows = read_table(out, "bearings", columns=["target", "status"])
        landmark = pc.starts_with(rows["target"], "landmark:")
        counts = pc.value_counts(pc.filter(rows["status"], landmark)).to_pylist()
        found = ", ".join(f"{c['values']} {c['counts']}" for c in counts) or "none"
        seen = f"bearings.parquet has no ok landmark bearing (landmark rows by status: {found})"
    names = ", ".join(str(a) for a in rig.agents)
    return DatasetError(f"{out}: nothing to solve: the rig has one agent ({names}; coop needs two) and {seen}: "
                        "the single-agent solver needs the camera to see the rig's static tags (landmarks)")


def _prepare_truth_task(task: tuple[str, Any, dict[str, int] | None]) -> Any:
    from vifuse_cli.evaluate.stage import prepare_truth_task

    return prepare_truth_task(task)


def _collect(started: dict[str, Callable[[], Any] | None]) -> Any:
    """The result of a task started with :func:`vifuse_cli.parallel.submit`, once; None if none was started or
    it failed (the stage then does the work itself)."""
    result = started.pop("result", None)
    if result is None:
        return None
    try:
        return result()
    except Exception as exc:  # noqa: BLE001 - a worker's failure only costs the head start
        logger.debug("background task failed (%s: %s); the stage does the work itself", type(exc).__name__, exc)
        return None


def build_stages(ctx: RunContext) -> list[Stage]:
    """The stage list for this rig (what the rig allows: coop needs two agents, single needs landmarks).

    Each stage imports its module when it runs (``Stage.modules``): the ingest stage's child is forked before
    this process imports pandas, scipy, OpenCV and the other stages' code (0.8 s of CPU), which it then does
    while the child reads the recording (:func:`run_stages`)."""
    from vifuse_cli.solvers.dataset import WORKER_MODULES as SOLVE_WORKER_MODULES

    c = ctx.config
    out = ctx.out
    tables = ["imu.parquet", "frames.parquet", "camera_info.parquet", "mocap.parquet", "rig.yaml"]

    def rel(*names: str) -> Callable[[RunContext], list[Path]]:
        return lambda _ctx: [out / n for n in names]

    known_rigs: dict[Any, Any] = {}

    def dataset_rig() -> Any:
        """OUT/rig.yaml, parsed and validated once while it is unchanged (each parse is ~0.03 s of CPU: YAML)."""
        key = _stamp(out / "rig.yaml")
        if key not in known_rigs:
            known_rigs.clear()
            known_rigs[key] = _dataset_rig(ctx)
        return known_rigs[key]

    def run_ingest(_ctx: RunContext) -> None:
        from vifuse_cli.io.ingest import ingest

        ingest(ctx.rig_path, out)

    def run_detect(_ctx: RunContext) -> None:
        from vifuse_cli.detect.dataset import detect_dataset

        if not c["detect"]["enabled"] or not _has_cameras(dataset_rig()):
            logger.info("detect: skipped (%s)", "disabled in config" if not c["detect"]["enabled"]
                        else "the rig gives external bearings or no agent has a camera")
            return
        detect_dataset(out, workers=ctx.workers, overlay=None, every=10, executor=ctx.executor)

    w = c["window"]

    known_modes: dict[Any, list[str]] = {}

    def modes(_ctx: RunContext) -> list[str]:
        """coop needs two agents; single needs bearings to static tags (landmark tracks). The window and the
        solve stage ask the same question of the same files: answered once while they are unchanged."""
        key = (_stamp(out / "rig.yaml"), _stamp(out / "bearings.parquet"))
        if key not in known_modes:
            found = []
            if len(dataset_rig().agents) >= 2:
                found.append("coop")
            if _has_landmark_bearings(out):
                found.append("single")
            known_modes.clear()
            known_modes[key] = found
        return list(known_modes[key])

    # the evaluation's truth (mocap tracks, gyro, clock offsets, excitation) needs no solution: prepared in a pool
    # worker beside the window stage (one core's work: the other was idle) when the clock offsets are known
    # before it (clock: common, all 0), else beside the solve stage; the evaluate stage takes it while it holds
    truth: dict[str, Callable[[], Any] | None] = {}

    def start_truth(offsets_ns: dict[str, int] | None) -> None:
        from vifuse_cli import parallel
        from vifuse_cli.evaluate.truth import truth_config

        if "result" not in truth:
            task = (str(out), truth_config(mocap_offset=c["evaluate"]["mocap_offset"]), offsets_ns)
            truth["result"] = parallel.submit(_prepare_truth_task, task)

    def run_window(_ctx: RunContext) -> None:
        from vifuse_cli.window.build import build_windows

        if not modes(_ctx):
            raise _nothing_to_solve(out, dataset_rig())
        if dataset_rig().clock != "per-agent":
            start_truth({a: 0 for a in dataset_rig().agents})
        for mode in modes(_ctx):
            build_windows(out, length=w["length"], stride=w["stride"], mode=mode,
                          sync_tolerance=w["sync_tolerance"], gyro_bias=w["gyro_bias"],
                          accel_bias=w["accel_bias"], at=w["at"])

    def run_solve(_ctx: RunContext) -> None:
        from vifuse_cli.solvers.dataset import solve_dataset

        start_truth(None)  # the window stage's offsets, from its manifest
        for mode in modes(_ctx):
            solve_dataset(out, solver=mode, methods=c["solve"][f"{mode}_methods"], workers=ctx.workers,
                          executor=ctx.executor)

    def run_evaluate(_ctx: RunContext) -> None:
        from vifuse_cli.evaluate.stage import evaluate_dataset
        from vifuse_cli.evaluate.truth import truth_config

        evaluate_dataset(out, methods=c["evaluate"]["methods"], json_out=False, plots_enabled=c["evaluate"]["plots"],
                         config=truth_config(mocap_offset=c["evaluate"]["mocap_offset"]), prepared=_collect(truth))

    return [
        Stage("ingest", run_ingest, _rig_inputs, tables, {}, overlaps_pool_start=True,
              modules=("vifuse_cli.io.ingest", "pandas")),
        # pandas: pyarrow imports it on a process's first pa.array (0.3 s of CPU in every detect worker);
        # scipy.spatial.transform: the rotation conversions of vifuse_cli.geometry in every solve worker
        Stage("detect", run_detect, rel("frames.parquet", "camera_info.parquet", "rig.yaml"),
              ["bearings.parquet"], dict(c["detect"]), ("vifuse_cli.detect.worker", "pandas"),
              modules=("vifuse_cli.detect.dataset",)),
        Stage("window", run_window, rel("imu.parquet", "bearings.parquet", "mocap.parquet", "rig.yaml"),
              ["windows.parquet"], dict(w), modules=("vifuse_cli.window.build",)),
        Stage("solve", run_solve, rel("windows.parquet"), ["solutions.parquet"], dict(c["solve"]),
              (*SOLVE_WORKER_MODULES, "scipy.spatial.transform"), modules=("vifuse_cli.solvers.dataset",)),
        # scipy.optimize, scipy.linalg: the truth's mocap clock offset and smoothing (imported on first use); its
        # pool task: the truth prepared beside the window and solve stages (start_truth)
        Stage("evaluate", run_evaluate, rel("solutions.parquet", "windows.parquet", "mocap.parquet", "rig.yaml"),
              ["evaluation"], dict(c["evaluate"]), ("vifuse_cli.evaluate.stage", "scipy.optimize", "scipy.linalg"),
              modules=("vifuse_cli.evaluate.stage", "scipy.optimize", "scipy.linalg")),
    ]


# ----------------------------------------------------------------------------------------------- runner

@dataclass
class StageReport:
    name: str
    action: str  # ran | skipped
    reason: str
    seconds: float
    cpu_seconds: float = 0.0


_CODE_FINGERPRINT: str | None = None
_POOL_START_CPU = [0.0]  # CPU this process spent starting the persistent worker pool (run_stages)


def code_fingerprint() -> str:
    """sha256 over the vifuse package's Python sources and the table schemas (paths and bytes)."""
    global _CODE_FINGERPRINT
    if _CODE_FINGERPRINT is None:
        from vifuse_cli.schemas import schema_dir

        package = Path(__file__).resolve().parent
        digest = hashlib.sha256()
        for root, pattern in ((package, "*.py"), (schema_dir(), "*.json")):
            for path in sorted(root.rglob(pattern)):
                digest.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
        _CODE_FINGERPRINT = digest.hexdigest()
    return _CODE_FINGERPRINT


def _cpu_seconds() -> float:
    """User + system CPU of this process, of its reaped children, and of the pool tasks run in workers
    (the fork server's workers are not this process's children: :func:`vifuse_cli.parallel.task_cpu_seconds`)."""
    from vifuse_cli.parallel import task_cpu_seconds

    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime + task_cpu_seconds()


def _load_state(out: Path) -> dict[str, Any]:
    try:
        return json.loads((out / STATE_DIR / STATE_FILE).read_text())
    except (OSError, ValueError):
        return {}


def _save_state(out: Path, state: dict[str, Any]) -> None:
    write_json_atomic(out / STATE_DIR / STATE_FILE, state)


def _input_key(path: Path, out: Path) -> str:
    """Inputs inside OUT are recorded relative to it, so a moved or copied OUT keeps its records."""
    try:
        return "OUT/" + Path(path).relative_to(out).as_posix()
    except ValueError:
        return str(path)


def _run_and_hash_outputs(stage: Stage, ctx: RunContext) -> dict[str, list[Any]]:
    """A stage run in a forked child (:func:`run_stages`): run it, then hash its outputs there too (the 160 MB
    frames table of a 60 s flight: 0.14 s of CPU that this process, importing meanwhile, then need not spend
    before the next stage). Returns the :class:`HashCache` entries; the parent trusts them, like its own,
    only while each file's (size, mtime_ns) is unchanged."""
    stage.run(ctx)
    cache = HashCache()
    for name in stage.outputs:
        cache.path(ctx.out / name)
    return cache.entries


def _import_all(modules: Iterable[str]) -> None:
    import importlib

    for name in dict.fromkeys(modules):
        importlib.import_module(name)


def run_stages(ctx: RunContext, stages: list[Stage], force: bool = False) -> list[StageReport]:
    """Run or skip each stage in order; a stage reruns if it, or anything it reads, changed."""
    from vifuse_cli import parallel

    state = _load_state(ctx.out)
    cache = HashCache(state.get("_hash_cache", {}))
    reports: list[StageReport] = []
    dirty = force
    pool_tried = False
    for k, stage in enumerate(stages):
        t0, cpu0 = time.perf_counter(), _cpu_seconds()
        paths = stage.inputs(ctx)
        params = _params_hash(stage.params)
        record = state.get(stage.name)
        inputs: dict[str, str | None] | None = None  # hashed here only when the decision needs them
        reason = ""
        if dirty:
            reason = "--force" if force else "an earlier stage ran"
        elif record is None:
            reason = "never ran"
        elif record.get("params") != params:
            reason = "parameters changed"
        else:
            inputs = {_input_key(p, ctx.out): cache.path(p) for p in paths}
            outputs_now = {o: cache.path(ctx.out / o) for o in stage.outputs}
            if record.get("inputs") != inputs:
                changed = [k for k in inputs if record.get("inputs", {}).get(k) != inputs[k]]
                reason = f"input changed: {Path(changed[0]).name}" if changed else "inputs changed"
            elif record.get("outputs") != outputs_now:
                reason = "an output is missing or was modified"
            elif record.get("version") != __version__:
                reason = f"vifuse version changed ({record.get('version')} -> {__version__})"
            elif record.get("code") != code_fingerprint():
                reason = "vifuse code changed since this stage ran"
        if not reason:
            reports.append(StageReport(stage.name, "skipped", "inputs and parameters unchanged", 0.0))
            logger.info("%s: skipped (inputs and parameters unchanged)", stage.name)
            continue
        logger.info("%s: running (%s)", stage.name, reason)
        # a stage that runs anyway has its inputs hashed after it ran (ingest: reusing its own hashes), and
        # an input that changed meanwhile is recorded as unknown, so that the next run redoes the stage
        stamps = {p: _stamp(p) for p in paths} if inputs is None else {}
        # every later stage reruns too: their task modules are imported once, by the pool's parent
        later_modules = [m for later in stages[k:] for m in later.worker_modules]
        parallel.preload(*later_modules)
        forked = None
        if not pool_tried and later_modules and ctx.executor.kind == "process":
            # before this process does any work that starts threads (see vifuse_cli.parallel.start_pool); its
            # CPU (importing the task modules here, forking) is the pool's start-up, not this stage's. A stage
            # that allows it (ingest) runs meanwhile in a forked child, on the other core: the two were
            # 0.8-1.2 s of wall clock each, one after the other, on a 60 s flight
            pool_tried = True
            forked = None
            if stage.overlaps_pool_start:
                # what both the child and this process need is imported once, before the fork (pandas: pyarrow
                # imports it on ingest's first pa.array, and the detect workers and evaluate need it: 0.3 s of
                # CPU when the child imported it again); what only the child needs, the child imports
                later_needs = {m for later in stages[k + 1:] for m in (*later.modules, *later.worker_modules)}
                w1, c1 = time.perf_counter(), _cpu_seconds()
                _import_all(m for m in stage.modules if m in later_needs)
                t0, cpu0 = t0 + time.perf_counter() - w1, cpu0 + _cpu_seconds() - c1  # the run's, not the stage's
                forked = parallel.fork_call(_run_and_hash_outputs, stage, ctx, label=stage.name)
            w0, c0 = time.perf_counter(), _cpu_seconds()
            try:
                parallel.start_pool(ctx.workers, later_modules)
                started_cpu = _cpu_seconds() - c0  # the child is not reaped yet: its CPU is not in here
                _POOL_START_CPU[0] += started_cpu
                cpu0 += started_cpu
                if forked is not None:
                    # and what the later stages import in this process (pandas, scipy, each stage's module:
                    # 0.8 s of CPU that ran before the first stage): the run's, not this stage's
                    c1 = _cpu_seconds()
                    _import_all(m for later in stages[k + 1:] for m in later.modules)
                    cpu0 += _cpu_seconds() - c1
            except BaseException:
                if forked is not None:
                    forked.cancel()
                raise
            if forked is None:
                t0 += time.perf_counter() - w0
        if forked is not None:
            try:
                cache.entries.update(forked.result())  # its exception, if any, raised here
            except BaseException:
                forked.cancel()
                raise
        else:
            stage.run(ctx)
        dirty = True
        if inputs is None:
            if stage.name == "ingest":
                _seed_from_manifest(cache, ctx.out, stamps)
            inputs = {_input_key(p, ctx.out): cache.path(p) if _stamp(p) == stamps[p] else None for p in paths}
        wall, cpu = time.perf_counter() - t0, _cpu_seconds() - cpu0
        state = _load_state(ctx.out) if stage.name == "ingest" else state  # ingest replaces OUT
        state[stage.name] = {
            "params": params, "inputs": inputs, "version": __version__, "code": code_fingerprint(),
            "outputs": {o: cache.path(ctx.out / o) for o in stage.outputs},
            "finished_unix": time.time(), "wall_s": round(wall, 3), "cpu_s": round(cpu, 3),
        }
        state["_hash_cache"] = cache.entries
        _save_state(ctx.out, state)
        logger.info("%s: done in %.1f s (CPU %.1f s)", stage.name, wall, cpu)
        reports.append(StageReport(stage.name, "ran", reason, wall, cpu))
    return reports


def _record_pool_overhead(out: Path) -> None:
    """Reap the pool's fork server (so its CPU counts in this process tree) and record the CPU it spent
    outside the stages' tasks (imports once, forks) as ``_pool`` in the stage records."""
    from vifuse_cli import parallel

    overhead = parallel.shutdown()
    started, _POOL_START_CPU[0] = _POOL_START_CPU[0], 0.0
    if overhead is None or not (out / STATE_DIR / STATE_FILE).exists():
        return
    overhead += started
    state = _load_state(out)
    state["_pool"] = {"cpu_s": round(overhead, 3), "what": "process pool start-up outside the stages' tasks: "
                      "importing the task modules once (in this process before it forks its persistent pool, or in "
                      "the fork server), forking and idle workers"}
    _save_state(out, state)
    logger.info("process pool start-up (importing the task modules once, forks): CPU %.1f s", overhead)


def run_pipeline(rig: Path, out: Path, config: Path | None = None, force: bool = False, workers: int = 0,
                 executor: str | None = None, scheduler: str | None = None,
                 json_out: bool = False, plots: bool | None = None) -> list[StageReport]:
    """Everything from the recording to the evaluation table, skipping what is up to date.

    ``plots``: write the evaluation's PNG plots (overrides ``[evaluate] plots`` of the config; None = the config's).
    """
    cfg = load_config(config)
    if plots is not None:
        cfg["evaluate"]["plots"] = bool(plots)
    if workers:
        cfg["executor"]["workers"] = workers
    if executor:
        cfg["executor"]["kind"] = executor
    if scheduler:
        cfg["executor"]["scheduler"] = scheduler
    ExecutorConfig(cfg["executor"]["kind"], cfg["executor"]["workers"], cfg["executor"]["scheduler"] or None)
    out = Path(out).absolute()
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a folder")
    ctx = RunContext(Path(rig).absolute(), out, cfg, cfg["executor"]["workers"])
    with output_lock(out):
        try:
            reports = run_stages(ctx, build_stages(ctx), force=force)
        finally:
            _record_pool_overhead(out)
    if json_out:
        summary_path = out / "evaluation" / "summary.json"
        doc = {
            "vifuse": __version__, "out": str(out),
            "stages": [r.__dict__ for r in reports],
            "summary": json.loads(summary_path.read_text()) if summary_path.exists() else None,
        }
        sys.stdout.write(json.dumps(doc, indent=2) + "\n")
    return reports


def combine_summaries(outs: list[Path], summary_path: Path) -> dict[str, Any]:
    """One JSON across flights: each flight's evaluation summary, keyed by its folder name, plus the
    pooled per-method medians of each error (median of the flights' medians)."""
    import statistics

    flights: dict[str, Any] = {}
    missing = []
    for out in outs:
        path = Path(out) / "evaluation" / "summary.json"
        try:
            flights[Path(out).name] = json.loads(path.read_text())
        except (OSError, ValueError):
            missing.append(str(out))
    pooled: dict[str, dict[str, list[float]]] = {}
    for doc in flights.values():
        for key, method in _iter_methods(doc):
            for metric, stats in method.get("errors", {}).items():
                if isinstance(stats, dict) and isinstance(stats.get("median"), int | float):
                    pooled.setdefault(key, {}).setdefault(metric, []).append(float(stats["median"]))
    combined = {
        "vifuse": __version__, "flights": flights, "missing": missing,
        "median_of_flight_medians": {k: {m: statistics.median(v) for m, v in d.items()} for k, d in pooled.items()},
    }
    write_json_atomic(summary_path, combined)
    return combined


def _iter_methods(doc: dict[str, Any]) -> Iterator[tuple[str, dict[str, Any]]]:
    for solver, methods in (doc.get("solvers") or {}).items():
        if isinstance(methods, dict):
            for name, method in methods.items():
                if isinstance(method, dict):
                    yield f"{solver}/{name}", method
