"""The solve stage: method parsing, rows conforming to the solutions schema, process pool, summary."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from vifuse_cli.errors import DatasetError, UsageError
from vifuse_cli.geometry import quat_to_matrix, rotation_error_deg
from vifuse_cli.io.store import read_table
from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.simulate.windows import coop_truth, exact_coop_window
from vifuse_cli.solvers import solve_dataset
from vifuse_cli.solvers.dataset import parse_methods, rows_table, solve_windows, summarize


@pytest.fixture(scope="module")
def windows():
    flight = random_flight(np.random.default_rng(7))
    rng = np.random.default_rng(8)
    out = [exact_coop_window(flight, "drone0", "drone1", 4.0 + k, 2.0, rate_1=15.0, rate_2=15.0, sigma_rad=1e-3,
                             rng=rng, window_id=k,
                             tags_1=[[0, 0.1, 0], [0, -0.1, 0]], tags_2=[[0.1, 0, 0], [-0.1, 0, 0]])
           for k in range(4)]
    return flight, out


def test_parse_methods():
    assert parse_methods("coop", "default") == ["ml"]
    assert parse_methods("coop", "linear, ml,linear") == ["linear", "ml"]
    assert set(parse_methods("coop", "all")) >= {"linear", "separated", "ml"}
    with pytest.raises(UsageError, match="'fancy': unknown coop method; expected default, all, or some of linear"):
        parse_methods("coop", "fancy")
    with pytest.raises(UsageError, match="--solver 'both'"):
        parse_methods("both", "default")


def test_rows_conform_and_match_truth(windows):
    flight, ws = windows
    rows = solve_windows(ws, "coop", ["linear", "separated", "ml"], workers=1)
    table = rows_table(rows)
    assert table.num_rows == 3 * len(ws)
    df = table.to_pandas()
    ml = df[df.method == "ml"]
    assert (ml.status == "ok").all() and (ml.solver == "coop").all()
    for _, r in ml.iterrows():
        p, v, rot = coop_truth(flight, "drone0", "drone1", r.t_ref_ns / 1e9)
        assert np.linalg.norm([r.px - p[0], r.py - p[1], r.pz - p[2]]) / np.linalg.norm(p) < 0.02
        assert rotation_error_deg(quat_to_matrix([r.qx, r.qy, r.qz, r.qw]), rot) < 0.5
        assert len(r.covariance) == 81 and r.n_candidates >= 1 and r.runtime_us > 0
    lines = summarize(rows, "coop", ["linear", "ml"])
    assert len(lines) == 2 and lines[1].startswith("solve coop/ml: 4 windows, 4 ok (100.0%), median residual")


def test_process_pool_gives_the_same_rows(windows):
    _, ws = windows
    serial = solve_windows(ws, "coop", ["separated"], workers=1)
    pooled = solve_windows(ws * 2, "coop", ["separated"], workers=2)
    assert [r["window_id"] for r in pooled] == sorted([r["window_id"] for r in serial] * 2)
    assert pooled[0]["px"] == pytest.approx(serial[0]["px"], rel=1e-12)


def test_solve_dataset_writes_table(tmp_path, caplog):
    """A real windows table (window stage) solved task by task, each task a row range read by path; a pool of
    two gives the same rows as one worker."""
    from tests.test_window_build import make_dataset
    from vifuse_cli.window import build_windows, read_windows

    flight = random_flight(np.random.default_rng(11), scenario="loops", duration=9.0, t_static=1.0, t_takeoff=2.0)
    make_dataset(tmp_path, flight)
    build_windows(tmp_path, length=2.0, stride=1.0, mode="coop", gyro_bias="zero", accel_bias="zero")
    n_ok = sum(1 for _ in read_windows(tmp_path, "coop"))
    assert n_ok >= 3
    logger = logging.getLogger("vifuse")
    logger.propagate = True
    with caplog.at_level(logging.INFO, logger="vifuse"):
        path = solve_dataset(tmp_path, solver="coop", methods="linear,ml", workers=1)
    assert path.exists()
    table = read_table(tmp_path, "solutions")
    assert table.num_rows == 2 * n_ok
    assert sum("solve coop/" in m for m in caplog.messages) == 2
    pooled = tmp_path / "pooled"
    import shutil

    shutil.copytree(tmp_path, pooled, ignore=shutil.ignore_patterns("pooled"))
    # several tasks per flight, so the pool really has work
    from vifuse_cli.window.table import WINDOWS_PER_ROW_GROUP, window_row_ranges

    ranges = window_row_ranges(pooled, "coop", WINDOWS_PER_ROW_GROUP)
    assert len(ranges) >= 2 and sum(b - a for _, a, b in ranges) >= n_ok
    assert window_row_ranges(pooled, "single", WINDOWS_PER_ROW_GROUP) == []
    solve_dataset(pooled, solver="coop", methods="linear,ml", workers=2)
    # same rows; floats equal to rounding (a worker's single-threaded BLAS and array alignment change the
    # last bits of reductions, nothing more)
    serial, pool = table.to_pandas(), read_table(pooled, "solutions").to_pandas()
    assert list(pool.columns) == list(serial.columns)
    for col in serial.columns.drop("runtime_us"):
        a, b = serial[col], pool[col]
        if a.dtype.kind == "f":
            np.testing.assert_allclose(b.to_numpy(), a.to_numpy(), rtol=1e-9, atol=1e-15, err_msg=col)
        elif a.dtype == object and len(a) and isinstance(a.dropna().iloc[0] if a.notna().any() else None,
                                                              (list, np.ndarray)):
            for u, v in zip(a, b, strict=True):
                if u is None or v is None:
                    assert u is None and v is None, col
                else:
                    np.testing.assert_allclose(np.asarray(v, float), np.asarray(u, float), rtol=1e-9, atol=1e-15,
                                               err_msg=col)
        else:
            assert a.tolist() == b.tolist(), col
    with pytest.raises(DatasetError, match="not a dataset folder"):
        solve_dataset(tmp_path / "missing")


def test_window_stage_status_is_carried_as_code_colon_detail(windows):
    """A window the window stage rejected: one row per method, status ``<window code>: <detail> (window stage)``,
    so summaries count it under the same code the window table uses."""
    import dataclasses

    _, ws = windows
    bad = dataclasses.replace(ws[0], status="gap_in_imu",
                              diagnostics={**(ws[0].diagnostics or {}), "status_detail": "IMU gap of 0.250 s"})
    rows = solve_windows([bad], "coop", parse_methods("coop", "linear,ml"), workers=1)
    assert [r["status"] for r in rows] == ["gap_in_imu: IMU gap of 0.250 s (window stage)"] * 2
    assert all("px" not in r and "qw" not in r for r in rows)  # no estimate, not a zero


def test_single_solver_rows_dispatch_to_single_agent():
    from vifuse_cli.simulate.windows import exact_single_window
    from vifuse_cli.solvers.single_agent import SINGLE_METHODS

    flight = random_flight(np.random.default_rng(3))
    landmarks = np.array([[3.0, 1.0, 0.2], [-2.0, 2.5, 1.8], [1.0, -3.0, 0.5]])
    w = exact_single_window(flight, "drone0", landmarks, 5.0, 2.0, rate=10.0)
    first = next(iter(SINGLE_METHODS))
    rows = solve_windows([w], "single", parse_methods("single", first), workers=1)
    assert [r["method"] for r in rows] == [first] and rows[0]["observer"] == "drone0"
    table = rows_table(rows)
    assert table.column("solver").to_pylist() == ["single"] and table.column("target").to_pylist() == [None]


def test_cli_solve_errors(tmp_path):
    from conftest import assert_user_error, run_cli

    assert_user_error(run_cli("solve", str(tmp_path), "--method", "fancy"), 2, "--method 'fancy'", "linear")
    assert_user_error(run_cli("solve", str(tmp_path / "missing")), 3, "missing", "not a dataset folder")


def test_batched_analytic_rows_match_window_by_window(windows):
    """The analytic rows (and ml, which may start from them) of a batch agree with the window-by-window path."""
    from vifuse_cli.solvers.dataset import solve_coop_windows

    _, ws = windows
    batched = solve_coop_windows(ws, ["analytic", "ml"], batch=True)
    alone = solve_coop_windows(ws, ["analytic", "ml"], batch=False)
    assert [(r["window_id"], r["method"], r["status"]) for r in batched] == [
        (r["window_id"], r["method"], r["status"]) for r in alone]
    for b, a in zip(batched, alone, strict=True):
        for key in ("px", "py", "pz", "vx", "vy", "vz", "qx", "qy", "qz", "qw"):
            assert b[key] == pytest.approx(a[key], rel=1e-6, abs=1e-9), (b["method"], key)
        assert b["runtime_us"] > 0


def test_ml_runs_a_supplied_closed_form_lazily_and_counts_its_time(windows):
    """solve_coop_window passes ``initializers`` to ml: run only when ml needs that start (here: separated
    gives none), and the runtime_us the start carries is counted in ml's."""
    from vifuse_cli.solvers.coop import solve_coop_window
    from vifuse_cli.solvers.coop_analytic import solve_analytic
    from vifuse_cli.solvers.problem import Solution

    _, ws = windows
    calls = []

    def analytic(w):
        calls.append(w)
        sol = solve_analytic(w)
        sol.extra["runtime_us"] = 5e6  # a batch share, far above the window's own solve time
        return sol

    ml = solve_coop_window(ws[0], ["ml"], initializers={"analytic": analytic})["ml"]
    assert ml.status == "ok" and calls == []  # separated is a close start: analytic never needed
    no_start = {"separated": lambda w: Solution(status="no start"), "analytic": analytic}
    ml = solve_coop_window(ws[0], ["ml"], initializers=no_start)["ml"]
    assert calls == [ws[0]] and ml.status == "ok" and ml.extra["start"] == "analytic"
    assert 5e6 < ml.extra["runtime_us"] < 5e6 + 6e7
