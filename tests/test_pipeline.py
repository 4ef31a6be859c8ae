"""`vifuse run` machinery: skip/rerun by content hash and parameters, locking, interruption."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from vifuse_cli.errors import LockError, UsageError
from vifuse_cli.parallel import ExecutorConfig, map_tasks
from vifuse_cli.pipeline import STAGE_DEFAULTS, RunContext, Stage, load_config, output_lock, run_stages

REPO = Path(__file__).resolve().parent.parent


def _square(x: int) -> int:
    return x * x


def _make_stages(out: Path, calls: list[str], params: dict | None = None, fail_at: str | None = None):
    src = out.parent / "input.txt"

    def writer(name: str, reads: str | None, writes: str):
        def run(_ctx):
            calls.append(name)
            if name == fail_at:
                raise KeyboardInterrupt
            data = (out / reads).read_text() if reads else src.read_text()
            tmp = out / f".tmp-{writes}"
            out.mkdir(exist_ok=True)
            tmp.write_text(data + f"|{name}{(params or {}).get(name, '')}")
            os.replace(tmp, out / writes)
        return run

    return [
        Stage("a", writer("a", None, "a.txt"), lambda _c: [src], ["a.txt"], {"p": (params or {}).get("a")}),
        Stage("b", writer("b", "a.txt", "b.txt"), lambda _c: [out / "a.txt"], ["b.txt"], {}),
        Stage("c", writer("c", "b.txt", "c.txt"), lambda _c: [out / "b.txt"], ["c.txt"],
              {"p": (params or {}).get("c")}),
    ]


def test_rerun_skips_unchanged_and_redoes_what_changed(tmp_path):
    out = tmp_path / "out"
    (tmp_path / "input.txt").write_text("v1")
    ctx = RunContext(tmp_path / "rig.yaml", out, load_config(None), 1)
    calls: list[str] = []
    reports = run_stages(ctx, _make_stages(out, calls))
    assert [r.action for r in reports] == ["ran"] * 3 and calls == ["a", "b", "c"]
    calls.clear()
    assert [r.action for r in run_stages(ctx, _make_stages(out, calls))] == ["skipped"] * 3 and not calls
    # a changed parameter of the last stage reruns only it
    run_stages(ctx, _make_stages(out, calls, params={"c": 2}))
    assert calls == ["c"]
    calls.clear()
    # a changed input reruns everything after it
    (tmp_path / "input.txt").write_text("v2")
    reports = run_stages(ctx, _make_stages(out, calls, params={"c": 2}))
    assert calls == ["a", "b", "c"] and "input changed" in reports[0].reason
    calls.clear()
    # a deleted output reruns that stage (and the rest, since its output may differ)
    (out / "b.txt").unlink()
    run_stages(ctx, _make_stages(out, calls, params={"c": 2}))
    assert calls == ["b", "c"]
    calls.clear()
    run_stages(ctx, _make_stages(out, calls, params={"c": 2}), force=True)
    assert calls == ["a", "b", "c"]


def test_changed_code_reruns_and_stage_times_are_recorded(tmp_path, monkeypatch):
    import vifuse_cli.pipeline as pipeline

    out = tmp_path / "out"
    (tmp_path / "input.txt").write_text("v1")
    ctx = RunContext(tmp_path / "rig.yaml", out, load_config(None), 1)
    calls: list[str] = []
    run_stages(ctx, _make_stages(out, calls))
    state = json.loads((out / ".vifuse" / "stages.json").read_text())
    assert state["a"]["code"] == pipeline.code_fingerprint()
    assert state["a"]["wall_s"] >= 0 and state["a"]["cpu_s"] >= 0
    calls.clear()
    # same version string, different sources: a development checkout must not trust old outputs
    monkeypatch.setattr(pipeline, "_CODE_FINGERPRINT", "0" * 64)
    reports = run_stages(ctx, _make_stages(out, calls))
    assert calls == ["a", "b", "c"] and reports[0].reason == "vifuse code changed since this stage ran"


def test_interrupted_stage_keeps_earlier_outputs_and_resumes(tmp_path):
    out = tmp_path / "out"
    (tmp_path / "input.txt").write_text("v1")
    ctx = RunContext(tmp_path / "rig.yaml", out, load_config(None), 1)
    calls: list[str] = []
    run_stages(ctx, _make_stages(out, calls))
    before = {p.name: p.read_text() for p in out.glob("*.txt")}
    (tmp_path / "input.txt").write_text("v2")
    calls.clear()
    with pytest.raises(KeyboardInterrupt):
        run_stages(ctx, _make_stages(out, calls, fail_at="b"))
    assert (out / "b.txt").read_text() == before["b.txt"] and (out / "c.txt").read_text() == before["c.txt"]
    calls.clear()
    run_stages(ctx, _make_stages(out, calls))
    assert calls == ["b", "c"]  # a finished and was recorded; b did not
    assert (out / "c.txt").read_text() == "v2|a|b|c"


def test_lock_refuses_a_second_run_and_takes_stale_locks(tmp_path):
    out = tmp_path / "out"
    with output_lock(out) as lock:
        assert json.loads(lock.read_text())["pid"] == os.getpid()
        with pytest.raises(LockError, match="holds"), output_lock(out):
            pass
    assert not lock.exists()
    # a lock left by a process that died (kill -9) is stale
    proc = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(proc.stdout)
    import socket

    lock.write_text(json.dumps({"pid": dead_pid, "host": socket.gethostname()}))
    with output_lock(out):
        pass
    assert not lock.exists()


def test_config_overrides_and_rejects_unknown_keys(tmp_path):
    cfg = tmp_path / "p.toml"
    cfg.write_text("[window]\nlength = 2\nstride = 0.5\n")
    c = load_config(cfg)
    assert c["window"]["length"] == 2.0 and c["window"]["gyro_bias"] == "static"
    cfg.write_text("[window]\nlenght = 2\n")
    with pytest.raises(UsageError, match="window.lenght"):
        load_config(cfg)
    cfg.write_text("[window]\nlength = 'long'\n")
    with pytest.raises(UsageError, match="expected float"):
        load_config(cfg)


def test_documented_pipeline_toml_lists_every_default():
    import tomllib

    doc = tomllib.loads((REPO / "pipelines" / "pipeline.toml").read_text())
    assert doc == STAGE_DEFAULTS


def test_process_pool_matches_serial():
    tasks = list(range(20))
    serial = list(map_tasks(_square, tasks, ExecutorConfig("serial")))
    pooled = list(map_tasks(_square, tasks, ExecutorConfig("process", workers=2)))
    assert serial == pooled == [t * t for t in tasks]


def test_dask_local_cluster_matches_serial():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        tasks = list(range(10))
        got = list(map_tasks(_square, tasks, ExecutorConfig("dask", scheduler=cluster.scheduler_address)))
    assert got == [t * t for t in tasks]


def test_compare_methods_config_turns_on_every_method_and_the_plots():
    c = load_config(REPO / "pipelines" / "compare_methods.toml")
    assert c["solve"] == {"coop_methods": "all", "single_methods": "all"}
    assert c["evaluate"]["plots"] is True
    assert STAGE_DEFAULTS["solve"] == {"coop_methods": "default", "single_methods": "default"}
    assert STAGE_DEFAULTS["evaluate"]["plots"] is False


def _burn(seconds: float) -> float:
    """Spend ``seconds`` of this process's CPU time; returns what it measured."""
    import time

    start = time.process_time()
    x = 0
    while time.process_time() - start < seconds:
        x += 1
    return time.process_time() - start


def test_pool_task_cpu_is_counted_and_the_fork_server_is_reaped():
    import resource

    from vifuse_cli import parallel

    def children() -> float:
        r = resource.getrusage(resource.RUSAGE_CHILDREN)
        return r.ru_utime + r.ru_stime

    parallel.shutdown()  # a fork server of an earlier test: reaped now, not inside the measurement
    before_tasks, before_children = parallel.task_cpu_seconds(), children()
    burnt = sum(map_tasks(_burn, [0.2] * 4, ExecutorConfig("process", workers=2)))
    assert burnt >= 0.8
    if "forkserver" not in __import__("multiprocessing").get_all_start_methods():
        pytest.skip("no fork server on this platform: a spawn pool's workers are reaped children")
    counted = parallel.task_cpu_seconds() - before_tasks
    assert counted == pytest.approx(burnt, rel=0.2)
    overhead = parallel.shutdown()  # the workers are the fork server's children: their CPU arrives with it
    assert overhead is not None and overhead >= 0.0
    assert children() - before_children >= 0.95 * counted
    assert parallel.shutdown() is None  # idempotent


def test_fork_server_preloads_the_task_modules(tmp_path):
    if "forkserver" not in __import__("multiprocessing").get_all_start_methods():
        pytest.skip("no fork server on this platform")
    (tmp_path / "probe_mod.py").write_text("import sys\n\ndef loaded(name):\n    return name in sys.modules\n")
    code = ("from vifuse_cli import parallel\n"
            "parallel.preload('vifuse_cli.detect.worker')\n"
            "import probe_mod\n"
            "print(list(parallel.map_tasks(probe_mod.loaded, ['vifuse_cli.detect.worker', 'vifuse_cli.evaluate.stage'],"
            " parallel.ExecutorConfig('process', 2))))\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), str(REPO)]))
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 0, p.stderr
    # preloaded in the fork server before the workers were forked; a module nobody asked for is not
    assert p.stdout.strip() == "[True, False]"


@pytest.mark.parametrize(("flag", "expected"), [([], None), (["--plots"], True), (["--no-plots"], False)])
def test_run_plots_flag_reaches_the_pipeline(monkeypatch, tmp_path, flag, expected):
    from typer.testing import CliRunner

    import vifuse_cli.pipeline as pipeline
    from vifuse_cli.cli import app

    seen: dict = {}
    monkeypatch.setattr(pipeline, "run_pipeline", lambda *a, **kw: seen.update(kw))
    result = CliRunner().invoke(app, ["run", str(tmp_path / "rig.yaml"), "--out", str(tmp_path / "out"), *flag])
    assert result.exit_code == 0, result.output
    assert seen["plots"] is expected


def test_an_input_changed_while_its_stage_ran_is_recorded_unknown_and_reruns(tmp_path):
    """A stage that runs anyway has its inputs hashed after it ran: one that changed meanwhile must not be
    recorded with its new hash (the outputs came from the old bytes), so the next run redoes the stage."""
    out = tmp_path / "out"
    src = tmp_path / "input.txt"
    src.write_text("v1")
    ctx = RunContext(tmp_path / "rig.yaml", out, load_config(None), 1)
    calls: list[str] = []
    stages = _make_stages(out, calls)
    inner = stages[0].run

    def run_and_touch(c):
        inner(c)
        src.write_text("v2, written while stage a ran")

    stages[0] = Stage("a", run_and_touch, stages[0].inputs, stages[0].outputs, stages[0].params)
    run_stages(ctx, stages)
    state = json.loads((out / ".vifuse" / "stages.json").read_text())
    assert state["a"]["inputs"] == {str(src): None}
    calls.clear()
    reports = run_stages(ctx, _make_stages(out, calls))
    assert calls == ["a", "b", "c"] and reports[0].reason == "input changed: input.txt"
    assert (out / "c.txt").read_text() == "v2, written while stage a ran|a|b|c"


def test_ingest_hashes_of_its_recordings_are_reused_only_while_they_are_unchanged(tmp_path):
    """The ingest stage's own sha256 of a recording (manifest.json inputs) is recorded instead of hashing
    the file again, for files unchanged since the stage started; anything else is hashed."""
    import hashlib

    out = tmp_path / "out"
    rec, other = tmp_path / "flight.mcap", tmp_path / "imu.csv"
    rec.write_bytes(b"recording")
    other.write_bytes(b"imu")
    claimed = "ab" * 32  # not the file's sha256: shows which hash was recorded

    def fake_ingest(_ctx):
        out.mkdir(exist_ok=True)
        (out / "manifest.json").write_text(json.dumps({"inputs": [
            {"path": str(rec), "size": rec.stat().st_size, "sha256": claimed},
            {"path": str(other), "size": 999, "sha256": claimed}]}))  # wrong size: not trusted
        (out / "imu.parquet").write_text("rows")

    ctx = RunContext(tmp_path / "rig.yaml", out, load_config(None), 1)
    stage = Stage("ingest", fake_ingest, lambda _c: [rec, other], ["imu.parquet"], {})
    run_stages(ctx, [stage])
    inputs = json.loads((out / ".vifuse" / "stages.json").read_text())["ingest"]["inputs"]
    assert inputs == {str(rec): claimed, str(other): hashlib.sha256(b"imu").hexdigest()}


def _run_python(code: str, timeout: float = 120) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=timeout)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the persistent pool is forked on Linux only")
def test_persistent_pool_is_forked_from_this_process_and_reused():
    code = (
        "import json, os\n"
        "from vifuse_cli import parallel\n"
        "from tests.test_pipeline import _burn, _pid, _ppid, _square\n"
        "started = parallel.start_pool(2, ['tests.test_pipeline'])\n"
        "cfg = parallel.ExecutorConfig('process', 2)\n"
        "parents = set(parallel.map_tasks(_ppid, list(range(6)), cfg))\n"
        "pids = set()\n"
        "for _ in range(4):\n"
        "    pids |= set(parallel.map_tasks(_pid, list(range(6)), cfg))\n"
        "t0 = parallel.task_cpu_seconds()\n"
        "burnt = sum(parallel.map_tasks(_burn, [0.2] * 4, cfg))\n"
        "counted = parallel.task_cpu_seconds() - t0\n"
        "overhead = parallel.shutdown()\n"
        "after = sorted(parallel.map_tasks(_square, [1, 2, 3], cfg))\n"  # the fork server, as before
        "parallel.shutdown()\n"
        "print(json.dumps({'started': started, 'parents': sorted(parents), 'me': os.getpid(), 'pids': sorted(pids),"
        " 'burnt': burnt, 'counted': counted, 'overhead': overhead, 'after': after}))\n"
    )
    p = _run_python(code)
    assert p.returncode == 0, p.stderr
    got = json.loads(p.stdout)
    assert got["started"] is True
    assert got["parents"] == [got["me"]]  # workers forked from the calling process, no fork server between
    assert 1 <= len(got["pids"]) <= 2  # one pool of two workers, reused by every map_tasks call
    assert got["counted"] == pytest.approx(got["burnt"], rel=0.2) and got["burnt"] >= 0.8
    assert got["overhead"] is not None and got["overhead"] >= 0.0
    assert got["after"] == [1, 4, 9]


def _pid(_task: int) -> int:
    return os.getpid()


def _ppid(_task: int) -> int:
    return os.getppid()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the persistent pool is forked on Linux only")
def test_persistent_pool_is_not_forked_while_another_thread_runs():
    code = (
        "import threading\n"
        "from vifuse_cli import parallel\n"
        "from tests.test_pipeline import _square\n"
        "stop = threading.Event()\n"
        "t = threading.Thread(target=stop.wait, name='busy'); t.start()\n"
        "started = parallel.start_pool(2)\n"
        "got = list(parallel.map_tasks(_square, [1, 2, 3], parallel.ExecutorConfig('process', 2)))\n"
        "stop.set(); t.join(); parallel.shutdown()\n"
        "print(started, got)\n"
    )
    p = _run_python(code)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split("\n")[0] == "False [1, 4, 9]"  # refused; the fork server ran the tasks


def _still_running(pids: list[int], timeout: float = 30.0) -> list[int]:
    """The processes of ``pids`` still running (not gone, not zombies) after waiting up to ``timeout`` s."""
    import time

    deadline = time.monotonic() + timeout
    while True:
        alive = []
        for pid in pids:
            with contextlib.suppress(FileNotFoundError, ProcessLookupError):
                if "zombie" not in Path(f"/proc/{pid}/status").read_text().lower():
                    alive.append(pid)
        if not alive or time.monotonic() >= deadline:
            return alive
        time.sleep(0.1)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_pool_workers_end_when_the_run_is_killed():
    import signal

    code = (
        "import os, signal, sys\n"
        "from vifuse_cli import parallel\n"
        "from tests.test_pipeline import _pid\n"
        "assert parallel.start_pool(2)\n"
        "print(' '.join(map(str, sorted(set(parallel.map_tasks(_pid, list(range(8)),"
        " parallel.ExecutorConfig('process', 2)))))), flush=True)\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    p = _run_python(code)
    assert p.returncode == -signal.SIGKILL, p.stderr
    workers = [int(x) for x in p.stdout.split()]
    assert workers
    alive = _still_running(workers)
    assert not alive, f"pool workers {alive} outlived the killed run"


def _forked_probe(seconds: float) -> tuple[int, float]:
    """The pid it ran in and the CPU it spent (see :func:`_burn`)."""
    return os.getpid(), _burn(seconds)


def _forked_failure(kind: str) -> None:
    from vifuse_cli.errors import DatasetError

    if kind == "dataset":
        raise DatasetError("frames.parquet: row group 3: cannot read frames")
    raise ValueError("a bug in the forked stage")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="fork_call forks on Linux only")
def test_fork_call_returns_the_result_raises_the_childs_error_and_counts_its_cpu_when_reaped():
    code = (
        "import json, os, resource\n"
        "from vifuse_cli import parallel\n"
        "os.environ.update(dict.fromkeys(parallel.THREAD_ENV, '1'))\n"  # as vifuse's main: no BLAS threads
        "from vifuse_cli.errors import DatasetError\n"
        "from tests.test_pipeline import _forked_failure, _forked_probe\n"
        "children = lambda: sum(resource.getrusage(resource.RUSAGE_CHILDREN)[:2])\n"
        "errors = []\n"
        "for kind in ('dataset', 'bug'):\n"
        "    try:\n"
        "        parallel.fork_call(_forked_failure, kind).result()\n"
        "    except (DatasetError, ValueError) as exc:\n"
        "        errors.append([type(exc).__name__, str(exc), '\\n'.join(getattr(exc, '__notes__', []))])\n"
        "before = children()\n"
        "call = parallel.fork_call(_forked_probe, 0.3, label='probe')\n"
        "parallel.start_pool(2)\n"  # forks (and multiprocessing reaps what it knows) while the call runs
        "pid, burnt = call.result()\n"
        "counted = children() - before\n"
        "parallel.shutdown()\n"
        "print(json.dumps({'me': os.getpid(), 'pid': pid, 'burnt': burnt, 'counted': counted, 'errors': errors}))\n"
    )
    p = _run_python(code)
    assert p.returncode == 0, p.stderr
    got = json.loads(p.stdout)
    assert got["pid"] != got["me"] and got["burnt"] >= 0.3
    # the child's CPU arrives with result() (it is not reaped by the pool's start), all of it
    assert got["counted"] >= 0.95 * got["burnt"]
    (name, message, notes), (bug_name, bug_message, bug_notes) = got["errors"]
    assert (name, message, notes) == ("DatasetError", "frames.parquet: row group 3: cannot read frames", "")
    assert (bug_name, bug_message) == ("ValueError", "a bug in the forked stage")
    assert "Traceback" in bug_notes and "_forked_failure" in bug_notes  # where the bug was, for the report


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the persistent pool is forked on Linux only")
def test_a_stage_overlapping_the_pool_start_runs_in_a_child_is_recorded_and_then_skipped(tmp_path):
    """run_stages runs a stage with overlaps_pool_start in a forked child while it starts the pool: the stage's
    outputs and records are those of an in-process run, its CPU includes the child's, its error is raised."""
    code = (
        "import json, os, sys\n"
        "from pathlib import Path\n"
        "from vifuse_cli import parallel\n"
        "os.environ.update(dict.fromkeys(parallel.THREAD_ENV, '1'))\n"
        "from vifuse_cli.errors import DatasetError\n"
        "from vifuse_cli.pipeline import RunContext, Stage, load_config, run_stages\n"
        "from tests.test_pipeline import _burn\n"
        f"out = Path({str(tmp_path / 'out')!r}); src = out.parent / 'input.txt'; src.write_text('v1')\n"
        "def first(_ctx):\n"
        "    _burn(0.3)\n"
        "    out.mkdir(exist_ok=True)\n"
        "    (out / 'a.txt').write_text(src.read_text() + f'|a in {os.getpid()}')\n"
        "    if os.environ.get('FAIL'):\n"
        "        raise DatasetError('input.txt: invalid')\n"
        "def second(_ctx):\n"
        "    (out / 'b.txt').write_text((out / 'a.txt').read_text() + '|b')\n"
        "def stages():\n"
        "    return [Stage('a', first, lambda _c: [src], ['a.txt'], {}, overlaps_pool_start=True),\n"
        "            Stage('b', second, lambda _c: [out / 'a.txt'], ['b.txt'], {}, ('tests.test_pipeline',))]\n"
        "ctx = RunContext(src.parent / 'rig.yaml', out, load_config(None), 2)\n"
        "try:\n"
        "    reports = run_stages(ctx, stages())\n"
        "except DatasetError as exc:\n"
        "    print(json.dumps({'error': str(exc)})); sys.exit(0)\n"
        "finally:\n"
        "    parallel.shutdown()\n"
        "again = run_stages(ctx, stages())\n"
        "print(json.dumps({'me': os.getpid(), 'b': (out / 'b.txt').read_text(),\n"
        "                  'ran': [[r.name, r.action, r.cpu_seconds] for r in reports],\n"
        "                  'again': [r.action for r in again],\n"
        "                  'state': json.loads((out / '.vifuse' / 'stages.json').read_text())['a']['inputs']}))\n"
    )
    p = _run_python(code)
    assert p.returncode == 0, p.stderr
    got = json.loads(p.stdout)
    data, child = got["b"].rsplit("|a in ", 1)
    assert data == "v1" and child.endswith("|b") and int(child[: -len("|b")]) != got["me"]
    (a, a_action, a_cpu), (b, b_action, _) = got["ran"]
    assert (a, a_action, b, b_action) == ("a", "ran", "b", "ran") and a_cpu >= 0.3
    assert got["again"] == ["skipped", "skipped"]
    assert list(got["state"].values()) != [None]  # the input hashed after the child finished
    env_fail = dict(os.environ, FAIL="1", PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    (tmp_path / "out").joinpath(".vifuse", "stages.json").unlink()
    failed = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env_fail, timeout=120)
    assert failed.returncode == 0, failed.stderr
    assert json.loads(failed.stdout) == {"error": "input.txt: invalid"}
    assert not (tmp_path / "out" / ".vifuse" / "stages.json").exists()  # nothing recorded for the failed stage


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_forked_call_ends_when_the_run_is_killed():
    import signal

    code = (
        "import os, signal, time\n"
        "from vifuse_cli import parallel\n"
        "os.environ.update(dict.fromkeys(parallel.THREAD_ENV, '1'))\n"
        "from tests.test_pipeline import _forked_probe\n"
        "call = parallel.fork_call(_forked_probe, 600.0)\n"
        "print(call._pid, flush=True)\n"
        "time.sleep(0.5)\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    p = _run_python(code)
    assert p.returncode == -signal.SIGKILL, p.stderr
    child = int(p.stdout.split()[0])
    assert not _still_running([child]), f"forked call {child} outlived the killed run"
