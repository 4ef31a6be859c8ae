"""Shared fixtures: run the CLI as a user would (a subprocess, exit code + stderr)."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from vifuse_cli.parallel import THREAD_ENV

# BLAS / OpenMP at one thread unless the environment says otherwise, as `vifuse` itself sets before numpy
# loads (cli.main): the in-process stage calls of the tests then compute what the CLI and its pool workers
# compute (a 2-thread OpenBLAS sums in another order: serial vs pool solutions differed by 2e-8 relative)
for _key in THREAD_ENV:
    os.environ.setdefault(_key, "1")

REPO = Path(__file__).resolve().parent.parent
SHARED = REPO.parent / "shared"
# the rig format users write (shared/examples); a vendored copy keeps the tests runnable without shared/
EXAMPLE_RIG = (SHARED / "examples" / "rig.example.yaml") if (SHARED / "examples" / "rig.example.yaml").exists() \
    else REPO / "tests" / "data" / "rig.example.yaml"


@dataclass
class CliResult:
    returncode: int
    stdout: str
    stderr: str


def run_cli(*args: str | os.PathLike, cwd: Path | None = None, timeout: float = 600) -> CliResult:
    """Run ``python -m vifuse_cli ARGS`` against this source tree."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run([sys.executable, "-m", "vifuse_cli", *map(str, args)], capture_output=True,
                          text=True, cwd=cwd, env=env, timeout=timeout)
    return CliResult(proc.returncode, proc.stdout, proc.stderr)


@pytest.fixture
def cli():
    return run_cli


def assert_user_error(result: CliResult, code: int, *fragments: str) -> None:
    """A user error: the documented exit code, one line on stderr, no traceback, naming what is wrong."""
    assert result.returncode == code, (result.returncode, result.stderr)
    assert "Traceback" not in result.stderr, result.stderr
    lines = [ln for ln in result.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) >= 1
    last = lines[-1]
    for f in fragments:
        assert f in last, f"{f!r} not in {last!r}"


@pytest.fixture(autouse=True)
def _vifuse_logger_as_found():
    """Each test starts with the ``vifuse`` logger unconfigured (propagating, no handler): a test that runs
    the CLI in-process sets it up on pytest's captured stderr, which later tests must not write to (and
    whose ``propagate = False`` would hide their records from ``caplog``)."""
    import logging

    log = logging.getLogger("vifuse")
    saved = (log.handlers[:], log.level, log.propagate)
    log.handlers[:], log.propagate = [], True
    log.setLevel(logging.NOTSET)
    yield
    log.handlers[:], log.propagate = saved[0], saved[2]
    log.setLevel(saved[1])
