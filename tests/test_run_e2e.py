"""``vifuse run`` end to end on a small simulated recording (issue 9): skip / rerun, lock, interruption,
and the Dask path against a real ``distributed.LocalCluster``."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from tests.conftest import REPO, assert_user_error, run_cli

STAGES = ("ingest", "detect", "window", "solve", "evaluate")
CONFIG = '[window]\nlength = 1.5\nstride = 0.5\n[solve]\ncoop_methods = "analytic"\n[evaluate]\nmethods = "analytic"\n'


def _hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _stage_log(stderr: str) -> dict[str, str]:
    """stage -> 'skipped' / 'running' from the log lines ``vifuse: <stage>: skipped (...)``."""
    got = {}
    for line in stderr.splitlines():
        for st in STAGES:
            for action in ("skipped (inputs", "running ("):
                if line.startswith(f"vifuse: {st}: {action}"):
                    got[st] = action.split()[0]
    return got


def _popen(*args) -> subprocess.Popen:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    # SIGINT back to its default in the child: a shell that starts the test suite in the background
    # (`cmd &`, nohup) leaves it ignored, and an ignored SIGINT is inherited (Python then installs no handler)
    return subprocess.Popen([sys.executable, "-m", "vifuse_cli", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


@pytest.fixture(scope="module")
def rec(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("rec")
    result = run_cli("simulate", "--out", root / "rec", "--duration", "6", "--seed", "5", "--no-frames",
                     "--bearings")
    assert result.returncode == 0, result.stderr
    (root / "pipeline.toml").write_text(CONFIG)
    return root / "rec"


@pytest.fixture(scope="module")
def first(rec, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "out"
    result = run_cli("run", rec / "rig.yaml", "--out", out, "--workers", "1", "--config",
                     rec.parent / "pipeline.toml", "--json")
    return result, out


def test_run_finishes_and_writes_the_summary(first):
    result, out = first
    assert result.returncode == 0, result.stderr
    assert (out / "evaluation" / "summary.json").exists()
    doc = json.loads(result.stdout)
    assert [s["name"] for s in doc["stages"]] == list(STAGES)
    assert all(s["action"] == "ran" for s in doc["stages"])
    assert doc["summary"]["solvers"]["coop"]["analytic"]["windows"] > 0


def test_second_run_skips_everything_and_config_change_reruns_from_window(first, rec, tmp_path):
    import shutil

    result, good = first
    assert result.returncode == 0, result.stderr
    out = tmp_path / "moved" / "out"  # a copied (moved) OUT keeps its stage records
    shutil.copytree(good, out)
    before = _hashes(out)
    again = run_cli("run", rec / "rig.yaml", "--out", out, "--workers", "1", "--config", rec.parent / "pipeline.toml")
    assert again.returncode == 0, again.stderr
    assert _stage_log(again.stderr) == dict.fromkeys(STAGES, "skipped"), again.stderr
    assert {k: v for k, v in _hashes(out).items() if not k.startswith(".vifuse")} == \
        {k: v for k, v in before.items() if not k.startswith(".vifuse")}
    cfg = rec.parent / "pipeline-2s.toml"
    cfg.write_text(CONFIG.replace("length = 1.5", "length = 2.0"))
    changed = run_cli("run", rec / "rig.yaml", "--out", out, "--workers", "1", "--config", cfg)
    assert changed.returncode == 0, changed.stderr
    log = _stage_log(changed.stderr)
    assert log == {"ingest": "skipped", "detect": "skipped", "window": "running", "solve": "running",
                   "evaluate": "running"}, changed.stderr
    w = pd.read_parquet(out / "windows.parquet")
    assert ((w["t_end_ns"] - w["t_start_ns"]) / 1e9).round(3).eq(2.0).all()


def _wait_for(path: Path, proc: subprocess.Popen, timeout: float = 120) -> None:
    t0 = time.monotonic()
    while not path.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t0 < timeout
        time.sleep(0.05)


def test_concurrent_run_is_refused_while_the_first_holds_the_lock(rec, tmp_path):
    out = tmp_path / "out"
    lock = out.with_name("out.vifuse-lock")
    proc = _popen("run", rec / "rig.yaml", "--out", out, "--workers", "1", "--config", rec.parent / "pipeline.toml")
    try:
        _wait_for(lock, proc)
        second = run_cli("run", rec / "rig.yaml", "--out", out, "--workers", "1")
        if proc.poll() is None:  # the first still holds the lock: the second must have been refused
            assert_user_error(second, 4, str(out), "holds", str(proc.pid))
        else:
            pytest.skip("the first run finished before the second started (machine too fast)")
    finally:
        proc.wait(timeout=600)
    assert proc.returncode == 0
    assert not lock.exists()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGKILL], ids=["TERM", "INT", "KILL"])
def test_interrupted_run_keeps_earlier_outputs_and_resumes(first, rec, tmp_path, sig):
    """Interrupt a --force rerun during window/solve; the previous tables stay valid, no temp file is
    read as data, and the next run finishes with the same results."""
    import shutil

    result, good = first
    assert result.returncode == 0
    out = tmp_path / "out"
    shutil.copytree(good, out)
    cfg = rec.parent / "pipeline.toml"
    proc = _popen("run", rec / "rig.yaml", "--out", out, "--workers", "1", "--config", cfg, "--force")
    stderr = ""
    t0 = time.monotonic()
    while time.monotonic() - t0 < 300 and proc.poll() is None:  # wait until ingest finished
        state = out / ".vifuse" / "stages.json"
        try:
            if state.exists() and json.loads(state.read_text()).get("ingest", {}).get("finished_unix", 0) > \
                    json.loads((good / ".vifuse" / "stages.json").read_text())["evaluate"]["finished_unix"]:
                break
        except ValueError:
            pass
        time.sleep(0.05)
    signalled_unix = time.time()
    proc.send_signal(sig)
    _out, stderr = proc.communicate(timeout=120)
    if proc.returncode == 0:  # a race or a swallowed signal: the stage records tell which
        finished = json.loads((out / ".vifuse" / "stages.json").read_text())["evaluate"]["finished_unix"]
        assert finished <= signalled_unix, f"the run went on after the signal: {stderr}"
        # the rerun is a few seconds; on a loaded machine this loop may see the ingest record only after it ended
        pytest.skip("the rerun finished before the signal was sent (machine too fast or this test descheduled)")
    if sig == signal.SIGKILL:
        assert proc.returncode == -signal.SIGKILL
    else:
        assert proc.returncode in (130, 143, -sig), (proc.returncode, stderr)
        assert "Traceback" not in stderr, stderr
    for name in ("imu.parquet", "windows.parquet", "solutions.parquet"):
        if (out / name).exists():
            pd.read_parquet(out / name)  # a complete table, never half-written
    resumed = run_cli("run", rec / "rig.yaml", "--out", out, "--workers", "1", "--config", cfg)
    assert resumed.returncode == 0, resumed.stderr
    assert _stage_log(resumed.stderr)["ingest"] == "skipped", resumed.stderr  # resumes after ingest
    assert not [p for p in out.rglob(".tmp*")], "temporary files left after the resumed run"
    pd.testing.assert_frame_equal(
        pd.read_parquet(out / "solutions.parquet").drop(columns=["runtime_us"]),
        pd.read_parquet(good / "solutions.parquet").drop(columns=["runtime_us"]))


def test_dask_executor_matches_serial(first, rec, tmp_path):
    """`--executor dask`: detect tasks (frames row-group ranges) and solve tasks (windows.parquet row groups)
    run on the cluster's workers, by path; the results equal the serial run's."""
    distributed = pytest.importorskip("distributed")
    result, good = first
    assert result.returncode == 0
    out = tmp_path / "out"
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        r = run_cli("run", rec / "rig.yaml", "--out", out, "--config", rec.parent / "pipeline.toml",
                    "--executor", "dask", "--scheduler", cluster.scheduler_address)
        assert r.returncode == 0, r.stderr
        transitions = cluster.scheduler.transition_counter
    assert transitions > 0, "no task reached the dask cluster"
    pd.testing.assert_frame_equal(
        pd.read_parquet(out / "solutions.parquet").drop(columns=["runtime_us"]),
        pd.read_parquet(good / "solutions.parquet").drop(columns=["runtime_us"]))


def test_two_worker_run_matches_one_worker_and_records_the_recordings_true_hash(first, rec, tmp_path):
    """`--workers 2` (the run's persistent pool, forked once) writes the tables of the `--workers 1` run, value for
    value; the recordings' hashes it records (taken over from the ingest stage's own) are their real sha256, and
    so are the hashes of ingest's outputs (taken in its forked child). The evaluation used the truth a pool worker
    prepared beside the window stage (and is the `--workers 1` run's, which prepared it in the evaluate stage)."""
    from vifuse_cli.pipeline import HashCache

    result, good = first
    assert result.returncode == 0, result.stderr
    out = tmp_path / "out"
    two = run_cli("run", rec / "rig.yaml", "--out", out, "--workers", "2", "--config", rec.parent / "pipeline.toml",
                  "--verbose")
    assert two.returncode == 0, two.stderr
    assert "evaluate: using the truth prepared beside the earlier stages" in two.stderr
    for table in ("imu.parquet", "bearings.parquet", "windows.parquet", "solutions.parquet",
                  "evaluation/windows.parquet"):  # all but the solvers' measured run times
        pd.testing.assert_frame_equal(pd.read_parquet(out / table).drop(columns=["runtime_us"], errors="ignore"),
                                      pd.read_parquet(good / table).drop(columns=["runtime_us"], errors="ignore"))
    state = json.loads((out / ".vifuse" / "stages.json").read_text())
    recorded = {k: v for k, v in state["ingest"]["inputs"].items() if not k.startswith("OUT/")}
    files = [Path(k) for k in recorded if Path(k).is_file()]
    assert rec / "flight.mcap" in files
    for path in files:
        assert recorded[str(path)] == hashlib.sha256(path.read_bytes()).hexdigest(), path
    assert state["_pool"]["cpu_s"] >= 0.0  # the pool ran (solve tasks) and its start-up was recorded
    outputs = state["ingest"]["outputs"]
    assert outputs and outputs == {name: HashCache().path(out / name) for name in outputs}


def test_one_agent_without_landmarks_says_there_is_nothing_to_solve(rec, tmp_path):
    """One drone and no static tag: neither solver applies. Before, the run went on with no windows and
    ended in evaluate with "table 'solutions' not found"; now the window stage names the reason (exit 3)
    and keeps what ingest and detect wrote."""
    import yaml

    doc = yaml.safe_load((rec / "rig.yaml").read_text())
    first = next(iter(doc["agents"]))
    doc["agents"] = {first: doc["agents"][first]}
    doc.pop("landmarks", None)
    doc.pop("bearings", None)  # the recording's external bearings name the other drone
    rig = rec / "solo-no-landmarks.yaml"  # beside the recording: its relative paths stay valid
    rig.write_text(yaml.safe_dump(doc))
    out = tmp_path / "out"
    result = run_cli("run", rig, "--out", out, "--workers", "1")
    assert_user_error(result, 3, "nothing to solve", first, "no landmarks")
    assert (out / "imu.parquet").exists() and not (out / "solutions.parquet").exists()
