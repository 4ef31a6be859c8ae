"""Executors that spread independent tasks (frame batches, window batches) over workers.

``serial`` runs in-process; ``process`` (the default) uses a local process pool whose workers
pin BLAS and OpenCV to one thread each (N workers x M threads would oversubscribe the cores);
``dask`` submits the same tasks to an existing ``dask.distributed`` scheduler (optional extra
``vifuse[dask]``). Tasks are module-level functions with small, picklable arguments — typically
paths to Parquet partitions and row-group indices, never the data itself — so the same task runs
unchanged on a laptop pool or a cluster worker that mounts the same file system. Results come back
in task order whatever the executor.

Pool start-up. A spawned worker imports numpy, OpenCV, pyarrow and the task's module itself:
measured 0.6 s of CPU per detect worker and 1.6 s per solve worker (scipy), paid by every worker of
every pool - on a 60 s flight that was 4.5 s of the run's 26 CPU seconds. Where the platform has it
(Linux, macOS), the pool's workers are therefore forked from a *fork server*
(``multiprocessing`` ``forkserver`` context): one clean, single-threaded process, started once per
``vifuse`` process, that imports the task modules once (:func:`preload`) and forks each worker from
that state (copy-on-write: milliseconds per worker). Workers are never forked from the main process
itself, whose Arrow and OpenCV thread pools make ``fork`` unsafe. The fork server is stopped and
reaped at exit (:func:`shutdown`, also registered with ``atexit``), so its CPU and its workers' CPU
count in the process tree's resource usage like the workers of a spawn pool.

CPU accounting. The workers are the fork server's children, not this process's, so
``RUSAGE_CHILDREN`` of this process does not see them until the fork server is reaped. Each task
therefore measures its own CPU time in the worker (``RUSAGE_SELF`` before and after) and
:func:`task_cpu_seconds` sums what came back (process and dask executors): a stage's CPU is its own
process's plus that (see :mod:`vifuse_cli.pipeline`).
"""

from __future__ import annotations

import atexit
import multiprocessing as mp
import os
import resource
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any, TypeVar

from vifuse_cli.errors import UsageError

T = TypeVar("T")
R = TypeVar("R")

THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS",
              "VECLIB_MAXIMUM_THREADS", "BLIS_NUM_THREADS")
EXECUTORS = ("serial", "process", "dask")


def default_workers() -> int:
    """Cores this process may use (respects CPU affinity, e.g. under a cluster scheduler)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - macOS
        return max(1, os.cpu_count() or 1)


def resolve_workers(workers: int) -> int:
    if workers < 0:
        raise UsageError(f"--workers must be >= 0 (0 = number of cores), got {workers}")
    return workers or default_workers()


def pin_threads() -> None:
    """Worker initializer: one BLAS / OpenCV thread per worker process."""
    for key in THREAD_ENV:
        os.environ[key] = "1"
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover - cv2 is a dependency
        pass


@dataclass(frozen=True)
class ExecutorConfig:
    """How a stage runs its tasks: ``kind`` in EXECUTORS, ``workers`` (0 = cores), dask ``scheduler``."""

    kind: str = "process"
    workers: int = 0
    scheduler: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in EXECUTORS:
            raise UsageError(f"--executor must be one of {', '.join(EXECUTORS)}, got {self.kind!r}")
        if self.kind == "dask" and not self.scheduler:
            raise UsageError("--executor dask needs --scheduler tcp://HOST:PORT")
        if self.workers < 0:
            raise UsageError(f"--workers must be >= 0 (0 = number of cores), got {self.workers}")


# ----------------------------------------------------------------------------------------------- pool start-up

_PRELOAD: list[str] = []
_STARTED_FORKSERVER = False
_TASK_CPU = [0.0]  # tasks run in workers that are not this process's children (fork server, dask)
_POOL_TASK_CPU = [0.0]  # the fork server's workers' tasks since it started


def preload(*modules: str) -> None:
    """Modules the pool workers need (task functions' modules and what they import lazily): the fork
    server imports them once, before it forks any worker. Must be called before the first pool of this
    process starts (later calls take effect only if the fork server is not running yet); a module
    missing from the list is imported by each worker on its first task, as with spawn."""
    for name in modules:
        if name not in _PRELOAD:
            _PRELOAD.append(name)


def _mp_context() -> mp.context.BaseContext:
    global _STARTED_FORKSERVER
    if "forkserver" not in mp.get_all_start_methods():  # pragma: no cover - Windows
        return mp.get_context("spawn")
    ctx = mp.get_context("forkserver")
    if not _STARTED_FORKSERVER:
        from multiprocessing import forkserver

        ctx.set_forkserver_preload(list(_PRELOAD))
        forkserver.ensure_running()  # with this process's (pinned) thread environment
        _STARTED_FORKSERVER = True
    return ctx


def shutdown() -> float | None:
    """Stop and reap the fork server (if this process started one): its CPU and that of the workers it
    reaped then count in this process's ``RUSAGE_CHILDREN``. Idempotent; registered with ``atexit``.

    Returns the pool's start-up CPU seconds not already counted by :func:`task_cpu_seconds` (the fork
    server's imports and forks, the workers' start and idle time), or None when no fork server ran."""
    global _STARTED_FORKSERVER
    if not _STARTED_FORKSERVER:
        return None
    from multiprocessing import forkserver

    before = _children_cpu()
    stop = getattr(forkserver._forkserver, "_stop", None)  # CPython >= 3.9
    if stop is not None:
        stop()
    _STARTED_FORKSERVER = False
    overhead = max(_children_cpu() - before - _POOL_TASK_CPU[0], 0.0)
    _POOL_TASK_CPU[0] = 0.0
    return overhead


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


atexit.register(shutdown)


def task_cpu_seconds() -> float:
    """CPU seconds (user + system) that tasks spent in workers which are not this process's children (the
    fork server's, dask's), summed over this process's :func:`map_tasks` calls so far. (A spawn pool's
    workers are children: their CPU is in ``RUSAGE_CHILDREN`` once the pool is shut down.)"""
    return _TASK_CPU[0]


def _self_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _measured(call: tuple[Callable[[T], R], T]) -> tuple[R, float]:
    """Worker side: run one task and return its result with the CPU seconds it took in this worker."""
    fn, task = call
    start = _self_cpu()
    result = fn(task)
    return result, _self_cpu() - start


def _unwrap(results: Iterable[tuple[R, float]], *counters: list[float]) -> Iterator[R]:
    for result, cpu in results:
        for counter in counters:
            counter[0] += cpu
        yield result


def map_tasks(fn: Callable[[T], R], tasks: Sequence[T], config: ExecutorConfig | None = None,
              ) -> Iterator[R]:
    """Apply ``fn`` to every task; yields results in task order, streaming as they complete in order.

    One task or one worker runs serially in-process (no pool start-up cost).
    """
    config = config or ExecutorConfig()
    if config.kind == "dask":
        yield from _unwrap(_dask_map(_measured, [(fn, t) for t in tasks], config.scheduler or ""), _TASK_CPU)
        return
    workers = min(resolve_workers(config.workers), max(1, len(tasks)))
    if config.kind == "serial" or workers == 1 or len(tasks) <= 1:
        for task in tasks:
            yield fn(task)
        return
    saved = {k: os.environ.get(k) for k in THREAD_ENV}
    try:
        for k in THREAD_ENV:  # inherited by the fork server (or spawned workers) before numpy loads its BLAS
            os.environ[k] = "1"
        preload(fn.__module__)
        ctx = _mp_context()
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=pin_threads) as pool:
            # bounded look-ahead keeps memory flat in the number of tasks
            counters = (_TASK_CPU, _POOL_TASK_CPU) if ctx.get_start_method() == "forkserver" else ()
            yield from _unwrap(_bounded_map(pool, _measured, ((fn, t) for t in tasks), depth=4 * workers),
                               *counters)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _bounded_map(pool: ProcessPoolExecutor, fn: Callable[[T], R], tasks: Iterable[T], depth: int
                 ) -> Iterator[R]:
    from collections import deque

    pending: deque[Any] = deque()
    for task in tasks:
        pending.append(pool.submit(fn, task))
        if len(pending) >= depth:
            yield pending.popleft().result()
    while pending:
        yield pending.popleft().result()


def _dask_map(fn: Callable[[T], R], tasks: Sequence[T], scheduler: str) -> Iterator[R]:
    try:
        from distributed import Client
    except ImportError as exc:
        raise UsageError("--executor dask needs the optional extra: pip install 'vifuse[dask]'") from exc
    try:
        client = Client(scheduler, timeout="10s")
    except (OSError, TimeoutError) as exc:
        raise UsageError(f"cannot reach the dask scheduler at {scheduler}: {exc}") from exc
    try:
        client.run(pin_threads)
        futures = client.map(fn, list(tasks), pure=False)
        for fut in futures:
            yield fut.result()
    finally:
        client.close()
