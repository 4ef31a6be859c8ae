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
(``multiprocessing`` ``forkserver`` context): one clean process, started once per ``vifuse``
process, that imports the task modules once (:func:`preload`) and forks each worker from that state
(copy-on-write: milliseconds per worker). The fork server is stopped and reaped at exit
(:func:`shutdown`, also registered with ``atexit``), so its CPU and its workers' CPU count in the
process tree's resource usage like the workers of a spawn pool.

A process that runs several stages (``vifuse run``) already imports most of what the workers need
(numpy, pyarrow, pandas, OpenCV): the fork server imported all of it a second time (1.1 s of CPU on a
60 s flight, a fifth of the imdecode floor). :func:`start_pool` therefore forks one persistent pool
straight from the calling process, once, *before* it has done any work that starts threads (Arrow's
I/O and compute thread pools, OpenCV's, a multi-threaded BLAS), and every later :func:`map_tasks`
of a ``process`` executor with at most that many workers reuses it. ``fork`` is unsafe only with
other threads alive (their locks are copied held): the pool is forked only when the process has no
other OS thread except jemalloc's background purger, which Arrow starts on import and whose
allocator locks jemalloc's own ``pthread_atfork`` handlers take and release around a fork (the fork
server forks its workers with the same thread alive); otherwise, and on platforms without ``fork``
(or without ``/proc`` to check), the fork server is used as before.

CPU accounting. The workers are the fork server's children, not this process's, so
``RUSAGE_CHILDREN`` of this process does not see them until the fork server is reaped. Each task
therefore measures its own CPU time in the worker (``RUSAGE_SELF`` before and after) and
:func:`task_cpu_seconds` sums what came back (process and dask executors): a stage's CPU is its own
process's plus that (see :mod:`vifuse_cli.pipeline`).
"""

from __future__ import annotations

import atexit
import contextlib
import gc
import importlib
import os
import resource
import sys
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeVar

from vifuse_cli.errors import UsageError

if TYPE_CHECKING:  # imported where a pool starts: `vifuse --help` and the CLI's start-up need neither
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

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


#: glibc malloc thresholds set by :func:`tune_malloc` (bytes): M_MMAP_THRESHOLD, M_TRIM_THRESHOLD
MALLOC_MMAP_THRESHOLD = 16 << 20
MALLOC_TRIM_THRESHOLD = 32 << 20
_MALLOC_TUNED = [False]


def tune_malloc() -> bool:
    """Fixed glibc malloc thresholds for this process (``mallopt``; elsewhere, or when the user's environment
    sets ``MALLOC_MMAP_THRESHOLD_`` / ``MALLOC_TRIM_THRESHOLD_``, nothing). Returns True when set.

    With glibc's default (dynamic) thresholds the detector's per-frame buffers - the decoded 640x480 frame
    (0.9 MB) and full-frame temporaries of similar size - went back to the kernel and came back as fresh pages
    frame after frame: ~55 page faults per frame (measured: 190,000-230,000 minor faults on 1,400 frames of the
    60 s benchmark flight, 1,900-6,900 with these thresholds) and 12-20 % more CPU in the detect tasks. Buffers
    below 16 MiB now come from the heap and up to 32 MiB of free heap top is kept for the next frame; larger
    buffers are still mapped and unmapped as before. Called by the detect tasks (wherever they run: pool
    worker, dask worker, or this process with one worker); the solve workers and the stages that run in the
    main process were measured unchanged by it (CPU and page faults within the noise, peak RSS +2-12 MB), so
    they keep glibc's defaults.
    """
    if _MALLOC_TUNED[0]:
        return True
    if not sys.platform.startswith("linux") or any(k in os.environ for k in ("MALLOC_MMAP_THRESHOLD_",
                                                                               "MALLOC_TRIM_THRESHOLD_")):
        return False
    try:
        if not os.confstr("CS_GNU_LIBC_VERSION"):
            return False
        import ctypes

        mallopt = ctypes.CDLL(None).mallopt
    except (ValueError, OSError, AttributeError):  # not glibc
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
    _MALLOC_TUNED[0] = bool(mallopt(m_mmap_threshold, MALLOC_MMAP_THRESHOLD)) and bool(
        mallopt(m_trim_threshold, MALLOC_TRIM_THRESHOLD))
    return _MALLOC_TUNED[0]


def pin_threads() -> None:
    """Worker initializer: one BLAS / OpenCV thread per worker process, and (Linux) the worker ends with its
    parent: a ``vifuse`` killed by a signal (SIGTERM, SIGKILL) left its idle pool workers behind forever."""
    for key in THREAD_ENV:
        os.environ[key] = "1"
    _die_with_parent()
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover - cv2 is a dependency
        pass


def _die_with_parent() -> None:
    """``prctl(PR_SET_PDEATHSIG, SIGTERM)`` (Linux; elsewhere nothing): SIGTERM, at its default action, when
    the process that forked this one ends; a parent gone before the call ends this process at once."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

    parent = os.getppid()
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(1, int(signal.SIGTERM), 0, 0, 0) != 0:  # PR_SET_PDEATHSIG
            return
    except (OSError, AttributeError):
        return
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if os.getppid() != parent:  # the parent ended before the request was in place
        os._exit(1)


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
_FORK_POOL: dict[str, Any] = {"pool": None, "workers": 0}  # the persistent pool of start_pool()
#: OS threads that may be alive when the persistent pool is forked (see the module docstring)
FORK_SAFE_THREADS = ("jemalloc_bg_thd",)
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
    import multiprocessing as mp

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


def other_threads() -> list[str] | None:
    """Names of this process's OS threads other than the calling one (Linux ``/proc``); None where unknown."""
    try:
        me = str(_gettid())
        names = []
        for tid in os.listdir("/proc/self/task"):
            if tid != me:
                with open(f"/proc/self/task/{tid}/comm", encoding="utf-8", errors="replace") as fh:
                    names.append(fh.read().strip())
        return names
    except (OSError, AttributeError):
        return None


def _gettid() -> int:
    return int(getattr(os, "gettid", os.getpid)())


def _noop(value: int) -> int:
    return value


# ----------------------------------------------------------------------------------------------- forked call

class ForkedCall:
    """A call running in a child process forked by :func:`fork_call`; :meth:`result` waits for it."""

    def __init__(self, pid: int, conn: Any, label: str):
        self._pid, self._conn, self._label = pid, conn, label
        self._status: int | None = None

    def _reap(self, block: bool = True) -> int | None:
        if self._status is None:
            pid, status = os.waitpid(self._pid, 0 if block else os.WNOHANG)
            if pid:
                self._status = os.waitstatus_to_exitcode(status)
        return self._status

    def result(self) -> Any:
        """The call's return value, or its exception raised here (an internal error carries the child's
        traceback as a note). Reaps the child, so its CPU counts in this process's ``RUSAGE_CHILDREN`` from
        here on (and not before: no one else waits for it)."""
        import pickle

        try:
            ok, value = pickle.loads(self._conn.recv_bytes())
        except (EOFError, OSError):
            raise RuntimeError(f"{self._label}: the forked process ended without a result "
                               f"(exit code {self._reap()})") from None
        finally:
            self._conn.close()
            self._reap()
        if ok:
            return value
        raise value

    def cancel(self) -> None:
        """Stop the child (SIGTERM) if it still runs, and reap it."""
        import signal

        if self._reap(block=False) is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self._pid, signal.SIGTERM)
            self._reap()
        self._conn.close()


def fork_call(fn: Callable[..., Any], *args: Any, label: str = "call") -> ForkedCall | None:
    """Run ``fn(*args)`` in a child forked from this process now (nothing is pickled but the result), so that
    this process can do other work meanwhile - ``vifuse run`` imports the task modules and forks its pool while
    the ingest stage reads the recording. Same conditions as :func:`start_pool`: Linux with ``fork`` and no
    other OS thread alive but jemalloc's; otherwise None (the caller runs ``fn`` itself). The child ends with
    this process (``PR_SET_PDEATHSIG``); only :class:`ForkedCall` reaps it (a ``multiprocessing`` child would
    be reaped by the next ``Process.start``, e.g. the pool's, and its CPU counted there)."""
    from multiprocessing.connection import Connection

    if not sys.platform.startswith("linux") or not hasattr(os, "fork"):
        return None
    threads = other_threads()
    if threads is None or any(t not in FORK_SAFE_THREADS for t in threads):
        return None
    read_fd, write_fd = os.pipe()
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    pid = os.fork()
    if pid == 0:  # the child: never returns
        status = 1
        try:
            os.close(read_fd)
            _forked_main(Connection(write_fd, readable=False), fn, args)
            status = 0
        finally:
            for stream in (sys.stdout, sys.stderr):
                with contextlib.suppress(Exception):
                    stream.flush()
            os._exit(status)
    os.close(write_fd)
    return ForkedCall(pid, Connection(read_fd, writable=False), label)


def _forked_main(conn: Any, fn: Callable[..., Any], args: tuple[Any, ...]) -> None:
    """Child side of :func:`fork_call`: run, send ``(True, value)`` or ``(False, exception)``."""
    import pickle
    import traceback

    _die_with_parent()
    try:
        payload: tuple[bool, Any] = (True, fn(*args))
    except BaseException as exc:  # noqa: BLE001 - every outcome goes back to the parent, KeyboardInterrupt too
        from vifuse_cli.errors import VifuseError

        if not isinstance(exc, VifuseError | KeyboardInterrupt | SystemExit):
            exc.add_note("".join(traceback.format_exception(exc)).rstrip())
        payload = (False, exc)
    try:
        data = pickle.dumps(payload)
    except Exception:  # noqa: BLE001 - an unpicklable result or exception: its text
        data = pickle.dumps((False, RuntimeError("".join(traceback.format_exception(payload[1]))
                                                 if not payload[0] else "unpicklable result")))
    conn.send_bytes(data)
    conn.close()


def start_pool(workers: int, modules: Sequence[str] = ()) -> bool:
    """Fork the persistent worker pool of this process now (module docstring): import ``modules`` (the
    task modules of the work to come) here, then fork ``workers`` processes from this state. Later
    :func:`map_tasks` calls with a ``process`` executor of at most ``workers`` workers run on it;
    :func:`shutdown` stops it.

    Returns True when the pool runs (already or now); False, changing nothing but the imports, when it
    cannot be forked safely (another thread is alive, no ``fork`` or no ``/proc``) or ``workers`` resolves
    to one - :func:`map_tasks` then uses the fork server as before.
    """
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    n = resolve_workers(workers)
    if _FORK_POOL["pool"] is not None:
        return n <= _FORK_POOL["workers"]
    if n <= 1 or not sys.platform.startswith("linux") or "fork" not in mp.get_all_start_methods():
        return False
    saved = {k: os.environ.get(k) for k in THREAD_ENV}
    try:
        for k in THREAD_ENV:
            os.environ[k] = "1"
        for name in modules:
            importlib.import_module(name)
        threads = other_threads()
        if threads is None or any(t not in FORK_SAFE_THREADS for t in threads):
            from vifuse_cli.log import logger

            logger.debug("worker pool: %s alive, not forking from this process (fork server instead)",
                         ", ".join(threads) if threads else "unknown threads")
            return False
        gc.freeze()  # the workers' garbage collector leaves the inherited objects (and their pages) alone
        try:
            pool = ProcessPoolExecutor(max_workers=n, mp_context=mp.get_context("fork"), initializer=pin_threads)
            # a fork context starts all its workers at the first submit, before its manager thread: now
            pool.submit(_noop, 0).result()
        finally:
            gc.unfreeze()
    finally:
        _restore_env(saved)
    _FORK_POOL.update(pool=pool, workers=n)
    return True


def _restore_env(saved: dict[str, str | None]) -> None:
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def shutdown() -> float | None:
    """Stop and reap the persistent pool (:func:`start_pool`) and the fork server (if this process started
    them): their CPU and that of the workers they reaped then count in this process's ``RUSAGE_CHILDREN``.
    Idempotent; registered with ``atexit``.

    Returns the pools' start-up CPU seconds not already counted by :func:`task_cpu_seconds` (the fork
    server's imports and forks, the workers' start and idle time), or None when neither ran."""
    global _STARTED_FORKSERVER
    pool = _FORK_POOL["pool"]
    if not _STARTED_FORKSERVER and pool is None:
        return None
    before = _children_cpu()
    if pool is not None:
        _FORK_POOL.update(pool=None, workers=0)
        pool.shutdown(wait=True, cancel_futures=True)
    if _STARTED_FORKSERVER:
        from multiprocessing import forkserver

        stop = getattr(forkserver._forkserver, "_stop", None)  # CPython >= 3.9
        if stop is not None:
            try:
                stop()
            except OSError:  # its listener socket file already removed (multiprocessing's own exit clean-up)
                pass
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


def submit(fn: Callable[[T], R], task: T) -> Callable[[], R] | None:
    """Start ``fn(task)`` on the persistent pool (:func:`start_pool`) now, beside whatever this process does next
    (``vifuse run`` prepares the evaluation's truth while the window and solve stages run). Returns a function that
    waits for the result (the task's exception raised there; its CPU counted like a :func:`map_tasks` task's when
    it is collected), or None when no persistent pool runs: the caller then does the work itself when it needs it.
    A task never collected is cancelled or finished by :func:`shutdown`."""
    pool = _FORK_POOL["pool"]
    if pool is None:
        return None
    try:
        future = pool.submit(_measured, (fn, task))
    except RuntimeError:  # broken or shut down
        return None

    def result() -> R:
        value, cpu = future.result()
        _TASK_CPU[0] += cpu
        _POOL_TASK_CPU[0] += cpu
        return value

    return result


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
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    pool = _FORK_POOL["pool"]
    if pool is not None and resolve_workers(config.workers) <= _FORK_POOL["workers"]:
        try:
            yield from _unwrap(_bounded_map(pool, _measured, ((fn, t) for t in tasks), depth=4 * workers),
                               _TASK_CPU, _POOL_TASK_CPU)
        except BrokenProcessPool:
            _FORK_POOL.update(pool=None, workers=0)  # a worker died: later calls start a new pool
            raise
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
        _restore_env(saved)


def _bounded_map(pool: ProcessPoolExecutor, fn: Callable[[T], R], tasks: Iterable[T], depth: int
                 ) -> Iterator[R]:
    """Results in task order with at most ``depth`` tasks submitted ahead; tasks not started yet are
    cancelled when the caller stops early (an error, an interrupt), so a persistent pool is left idle."""
    from collections import deque

    pending: deque[Any] = deque()
    try:
        for task in tasks:
            pending.append(pool.submit(fn, task))
            if len(pending) >= depth:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()
    finally:
        for fut in pending:
            fut.cancel()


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
