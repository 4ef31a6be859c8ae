"""Executors that spread independent tasks (frame batches, window batches) over workers.

``serial`` runs in-process; ``process`` (the default) uses a spawn-context process pool whose
workers pin BLAS and OpenCV to one thread each (N workers x M threads would oversubscribe the
cores); ``dask`` submits the same tasks to an existing ``dask.distributed`` scheduler (optional
extra ``vifuse[dask]``). Tasks are module-level functions with small, picklable arguments —
typically paths to Parquet partitions and row-group indices, never the data itself — so the
same task runs unchanged on a laptop pool or a cluster worker that mounts the same file system.
Results come back in task order whatever the executor.
"""

from __future__ import annotations

import multiprocessing as mp
import os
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


def map_tasks(fn: Callable[[T], R], tasks: Sequence[T], config: ExecutorConfig | None = None,
              ) -> Iterator[R]:
    """Apply ``fn`` to every task; yields results in task order, streaming as they complete in order.

    One task or one worker runs serially in-process (no pool start-up cost).
    """
    config = config or ExecutorConfig()
    if config.kind == "dask":
        yield from _dask_map(fn, tasks, config.scheduler or "")
        return
    workers = min(resolve_workers(config.workers), max(1, len(tasks)))
    if config.kind == "serial" or workers == 1 or len(tasks) <= 1:
        for task in tasks:
            yield fn(task)
        return
    saved = {k: os.environ.get(k) for k in THREAD_ENV}
    try:
        for k in THREAD_ENV:  # inherited by spawned workers before numpy loads its BLAS
            os.environ[k] = "1"
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=pin_threads) as pool:
            # bounded look-ahead keeps memory flat in the number of tasks
            yield from _bounded_map(pool, fn, tasks, depth=4 * workers)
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
