"""`vifuse evaluate OUT/`: outputs, counts, plots, TUM files, schemas, CLI behaviour."""

from __future__ import annotations

import json

import jsonschema
import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import yaml

from tests.conftest import assert_user_error, run_cli
from vifuse_cli.errors import DatasetError, UsageError
from vifuse_cli.evaluate import evaluate_dataset
from vifuse_cli.evaluate.synthetic import synthetic_mocap
from vifuse_cli.geometry import matrix_to_quat, so3_exp, transform
from vifuse_cli.io.store import write_table
from vifuse_cli.schemas import load_json_schema
from vifuse_cli.simulate.trajectory import random_flight

T_B_M = transform(so3_exp([0.2, 0.1, -0.4]), [0.03, 0.02, 0.07])
LANDMARKS = np.array([[2.0, 0.5, 0.0], [-1.5, 2.0, 0.0], [0.5, -2.5, 1.0]])
WINDOW_TIMES = np.arange(4.0, 10.0, 0.5)  # window starts; t_ref = start + 1 s
GAP = (5.9, 6.15)  # occlusion of the second drone: the window with t_ref 6.0 s has no truth


def _rig(folder, names):
    (folder / "flight.mcap").write_bytes(b"")
    doc = {"vifuse_rig": 1, "gravity": 9.81, "agents": {}, "landmarks": LANDMARKS.tolist()}
    for n in names:
        doc["agents"][n] = {"source": "flight.mcap", "imu": {"topic": f"/{n}/imu"},
                            "mocap": {"topic": f"/mocap/{n}", "T_B_M": T_B_M.tolist()}}
    (folder / "rig.yaml").write_text(yaml.safe_dump(doc))


def _base_row(window_id, solver, method, observer, target, t_ref_ns):
    return {"window_id": window_id, "solver": solver, "method": method, "observer": observer, "target": target,
            "t_ref_ns": t_ref_ns, "status": "ok", "n_candidates": 1, "candidate_costs": [0.0],
            "residual_rms_rad": 1e-3, "condition_number": 10.0, "runtime_us": 50.0}


def _truth_table(flight, rate_hz=200.0):
    t_ns = np.round(np.arange(0.0, flight.duration, 1.0 / rate_hz) * 1e9).astype(np.int64)
    frames = []
    for name, st in flight.state(t_ns * 1e-9).items():
        q = matrix_to_quat(st.rotation)
        cols = {"agent": name, "t_ns": t_ns}
        for j, ax in enumerate("xyz"):
            cols.update({f"p{ax}": st.position[:, j], f"v{ax}": st.velocity[:, j], f"a{ax}": st.acceleration[:, j],
                         f"w{ax}": st.omega_b[:, j], f"bg{ax}": 0.0, f"ba{ax}": 0.0})
        cols.update(qx=q[:, 0], qy=q[:, 1], qz=q[:, 2], qw=q[:, 3])
        frames.append(pd.DataFrame(cols))
    return pd.concat(frames, ignore_index=True)


def make_dataset(folder, shift_mocap_s: float = 0.0, feature_ids=("landmark:2", "landmark:0")):
    """A small dataset: two drones, mocap at 120 Hz with an occlusion, windows, coop and single solutions."""
    flight = random_flight(np.random.default_rng(5), duration=12.0)
    a, b = flight.names
    _rig(folder, flight.names)
    mocap = synthetic_mocap(flight, T_B_M, rate_hz=120.0, sigma_position=1e-4,
                            sigma_rotation_rad=np.radians(0.005), rng=np.random.default_rng(2))
    write_table(_truth_table(flight), folder, "truth")  # a simulator recording carries its exact truth
    t = mocap["t_ns"] * 1e-9
    mocap = mocap[~((mocap["agent"] == b) & (t > GAP[0]) & (t < GAP[1]))]
    mocap = mocap.assign(t_ns=mocap["t_ns"] + int(shift_mocap_s * 1e9))
    write_table(mocap, folder, "mocap")
    t_start = np.round(WINDOW_TIMES * 1e9).astype(np.int64)
    t_ref = t_start + 1_000_000_000
    # like windows.parquet: one row per window and pair (mode coop) or agent (mode single), shared window_id
    ids = np.arange(len(t_start))
    common = {"window_id": ids, "t_start_ns": t_start, "t_end_ns": t_start + 2_000_000_000, "t_ref_ns": t_ref,
              "status": "ok", "status_detail": "", "imu1_rate_hz": 200.0, "cam1_bearings": [[1.0, 0.0, 0.0]] * len(ids)}
    windows = pd.concat([
        pd.DataFrame({**common, "mode": "coop", "observer": a, "target": b, "n_bearings_1": 60,
                      "rel_accel_mean_lower": 0.8}),
        pd.DataFrame({**common, "mode": "single", "observer": a, "target": None, "n_bearings_1": 33,
                      "rel_accel_mean_lower": np.nan}),
    ], ignore_index=True)
    windows.loc[(windows["mode"] == "single") & (windows["window_id"] == 0), ["status", "status_detail"]] = (
        "no_parallax", "bearing spread 0.4 deg < 1 deg")
    windows.to_parquet(folder / "windows.parquet")
    st = flight.state(t_ref * 1e-9)
    s1, s2 = st[a], st[b]
    p = np.einsum("nji,nj->ni", s1.rotation, s2.position - s1.position)
    v = np.einsum("nji,nj->ni", s1.rotation, s2.velocity - s1.velocity)
    q = matrix_to_quat(np.swapaxes(s1.rotation, 1, 2) @ s2.rotation)
    rows = []
    for i, wid in enumerate(ids):
        for method, scale in (("exact", 1.0), ("scaled", 1.02)):
            r = _base_row(wid, "coop", method, a, b, t_ref[i])
            r.update(dict(zip(["px", "py", "pz"], p[i] * scale, strict=True)),
                     **dict(zip(["vx", "vy", "vz"], v[i] * scale, strict=True)),
                     **dict(zip(["qx", "qy", "qz", "qw"], q[i], strict=True)))
            rows.append(r)
        # single agent: velocity, gravity, features 'landmark:k' in B
        rt = s1.rotation[i].T
        r = _base_row(wid, "single", "closed-form", a, None, t_ref[i])
        vel_b, chi = rt @ s1.velocity[i], rt @ np.array([0, 0, -9.81])
        feats = (LANDMARKS[[2, 0]] - s1.position[i]) @ s1.rotation[i]
        r.update(vx=vel_b[0], vy=vel_b[1], vz=vel_b[2], gx=chi[0], gy=chi[1], gz=chi[2],
                 feature_ids=list(feature_ids), features_xyz=(feats * [[1.05], [1.0]]).ravel().tolist())
        rows.append(r)
    rows[2]["status"] = "rejected: condition number 1e12"  # single, window 0
    rows[1]["status"] = "rejected: condition number 1e12"  # scaled, window 0
    write_table(pd.DataFrame(rows), folder, "solutions")
    return flight


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    folder = tmp_path_factory.mktemp("eval")
    make_dataset(folder)
    summary = evaluate_dataset(folder)
    return folder, summary


def test_summary_counts_and_errors(evaluated):
    folder, summary = evaluated
    jsonschema.validate(summary, load_json_schema("summary"))
    on_disk = json.loads((folder / "evaluation" / "summary.json").read_text())
    jsonschema.validate(on_disk, load_json_schema("summary"))
    assert on_disk["solvers"].keys() == {"coop", "single"}
    n = len(WINDOW_TIMES)
    exact, scaled = on_disk["solvers"]["coop"]["exact"], on_disk["solvers"]["coop"]["scaled"]
    assert exact["windows"] == n and exact["no_truth"] == 1 and exact["solved"] == n
    assert scaled["solved"] == n - 1 and scaled["unsolved"] == 1 and scaled["evaluated"] == n - 2
    # the scaled method is 2 % too long: scale and speed errors are 2 %, rotation is exact
    # (speed within the mocap velocity truth's own error, ~2 mm/s on |V| of 0.3-1 m/s)
    assert scaled["errors"]["scale_pct"]["median"] == pytest.approx(2.0, abs=0.01)
    assert scaled["errors"]["position_pct"]["max"] == pytest.approx(2.0, abs=0.01)
    assert scaled["errors"]["speed_pct"]["median"] == pytest.approx(2.0, abs=0.5)
    assert scaled["errors"]["rotation_deg"]["max"] < 0.05
    assert exact["errors"]["position_m"]["max"] < 1e-3
    assert exact["errors"]["speed_pct"]["median"] < 1.0
    single = on_disk["solvers"]["single"]["closed-form"]
    assert single["unsolved"] == 1
    assert single["errors"]["speed_pct"]["median"] < 1.0 and single["errors"]["gravity_deg"]["max"] < 0.05
    # per feature: one feature 5 % too far, one exact -> half of the values near 5, half near 0
    d = single["errors"]["distance_pct"]
    assert d["n"] == 2 * single["evaluated"] and d["max"] == pytest.approx(5.0, abs=0.05)


def test_model_error_estimates_are_evaluated_inconsistent_are_not(tmp_path):
    """A closed form's ``model_error`` (residual explained by its own approximation) is its answer and is
    evaluated; ``inconsistent`` is not. The report lists the solver statuses behind the counts."""
    make_dataset(tmp_path)
    sol = pd.read_parquet(tmp_path / "solutions.parquet")
    scaled = np.flatnonzero(((sol["method"] == "scaled") & (sol["status"] == "ok")).to_numpy())
    sol.loc[scaled[:3], "status"] = "model_error: residual RMS 0.03 rad = 200 x the bearing noise (limit 20)"
    sol.loc[scaled[3:5], "status"] = "inconsistent: residual RMS 0.3 rad = 2000 x the bearing noise (limit 20)"
    write_table(sol, tmp_path, "solutions")
    summary = evaluate_dataset(tmp_path)
    entry = summary["solvers"]["coop"]["scaled"]
    n = len(WINDOW_TIMES)
    assert entry["solved"] == n - 3 and entry["unsolved"] == 3  # 1 rejected + 2 inconsistent
    assert entry["errors"]["scale_pct"]["median"] == pytest.approx(2.0, abs=0.01)
    df = pd.read_parquet(tmp_path / "evaluation" / "windows.parquet")
    rows = df[df["method"] == "scaled"]
    assert rows["solution_status"].str.startswith("model_error").sum() == 3
    assert rows.loc[rows["solution_status"].str.startswith("model_error"), "scale_pct"].notna().sum() >= 2
    assert rows.loc[rows["solution_status"].str.startswith("inconsistent"), "scale_pct"].isna().all()
    report = (tmp_path / "evaluation" / "report.md").read_text()
    assert "`scaled` 2 inconsistent, 3 model_error," in report


def test_mocap_truth_equals_simulator_truth(evaluated):
    """Issue 8 'Done when': on a simulator recording, evaluate's truth equals the exact truth within
    1 mm, 0.05 deg and 1 cm/s (here: 120 Hz mocap, 0.1 mm / 0.005 deg noise, non-identity T_B_M)."""
    _, summary = evaluated
    check = summary["truth_check"]
    assert check["rows"] == 3 * len(WINDOW_TIMES) - 2  # every row with truth, coop and single
    assert check["position_mm_max"] < 1.0 and check["velocity_cms_max"] < 1.0
    assert check["rotation_deg_max"] < 0.05 and check["gravity_deg_max"] < 0.05
    assert any(n.startswith("simulator recording") for n in summary["notes"])


def test_truth_uncertainty_is_the_observed_truth_error(evaluated):
    """truth_position_sigma_m (|P| sigma_B1, per axis) predicts the truth's own error: the 'exact' method
    carries the simulator's exact P, so its position error IS the mocap truth error (two axes off P)."""
    folder, summary = evaluated
    df = pd.read_parquet(folder / "evaluation" / "windows.parquet")
    exact = df[(df["method"] == "exact") & (df["status"] == "ok")]
    sigma = exact["truth_position_sigma_m"].to_numpy()
    assert np.all(sigma > 0) and np.all(sigma < 2e-4)
    ratio = np.sqrt(np.mean(exact["position_m"] ** 2)) / np.sqrt(np.mean(2 * sigma**2))
    assert 0.6 < ratio < 1.6  # ~11 windows: +-0.15 (1 sigma) around 1
    unc = summary["truth"]["uncertainty"]
    coop_sigma = df.loc[df["solver"] == "coop", "truth_position_sigma_m"].dropna()
    assert unc["coop_position_mm_median"] == pytest.approx(np.median(coop_sigma) * 1e3)
    assert unc["single_rotation_deg_median"] > 0
    assert "Truth uncertainty" in (folder / "evaluation" / "report.md").read_text()


def test_windows_table(evaluated):
    folder, _ = evaluated
    table = pq.read_table(folder / "evaluation" / "windows.parquet")
    assert table.schema.metadata[b"vifuse.schema"] == b"evaluation/1"
    df = table.to_pandas()
    assert len(df) == 3 * len(WINDOW_TIMES)
    gap = df[(df["solver"] == "coop") & df["status"].str.startswith("no_truth: ")]
    assert len(gap) == 2 and gap["reason"].str.contains("mocap gap").all()
    assert (gap["status"] == "no_truth: " + gap["reason"]).all()  # 'code: detail', like the solvers
    assert gap["scale_pct"].isna().all()  # never a silent zero
    unsolved = df[df["status"].str.startswith("unsolved: ")]
    assert set(unsolved["reason"]) == {"rejected: condition number 1e12"}
    assert set(unsolved["status"]) == {"unsolved: rejected: condition number 1e12"}
    assert set(df["status"].str.split(":").str[0]) == {"ok", "no_truth", "unsolved"}
    coop = df[df["solver"] == "coop"]
    single = df[df["solver"] == "single"]
    assert (coop["window_n_bearings_1"] == 60).all() and (single["window_n_bearings_1"] == 33).all()
    assert (coop["window_rel_accel_mean_lower"] == 0.8).all()
    assert "window_imu1_rate_hz" not in df.columns and "window_cam1_bearings" not in df.columns
    assert single.loc[single["window_id"] == 0, "window_status"].iloc[0] == "no_parallax: bearing spread 0.4 deg < 1 deg"
    assert (coop["window_status"] == "ok").all()
    assert (df["t_end_ns"] - df["t_start_ns"] == 2_000_000_000).all()
    ok = df[(df["status"] == "ok") & (df["solver"] == "coop")]
    assert (ok["accel_mps2"] > 0).all() and (ok["accel_rms_mps2"] > 0).all()
    single = df[(df["solver"] == "single") & (df["status"] == "ok")]
    assert (single["feature_match"] == "id").all()
    assert [list(x) for x in single["feature_landmarks"]][0] == [2, 0]


def test_plots_are_real_pngs(evaluated):
    import matplotlib.image as mpimg

    folder, summary = evaluated
    names = ["errors_vs_time_coop.png", "errors_vs_time_single.png", "error_distribution_coop.png",
             "error_distribution_single.png", "top_view.png"]
    for name in names:
        img = mpimg.imread(folder / "evaluation" / name)
        assert img.shape[0] >= 300 and img.shape[1] >= 300, name
        assert img[..., :3].std() > 0.01, name  # not a blank canvas
        assert name in summary["files"]


def test_tum_files_and_report(evaluated):
    folder, _ = evaluated
    tum = folder / "evaluation" / "tum"
    files = sorted(p.name for p in tum.iterdir())
    assert files == ["coop_exact_drone0-drone1.tum", "coop_scaled_drone0-drone1.tum", "truth_drone0-drone1.tum"]
    est = np.loadtxt(tum / "coop_scaled_drone0-drone1.tum")
    truth = np.loadtxt(tum / "truth_drone0-drone1.tum")
    assert est.shape[1] == 8 and truth.shape[0] == len(WINDOW_TIMES) - 1
    common, i, j = np.intersect1d(est[:, 0], truth[:, 0], return_indices=True)
    assert len(common) == len(est) - 1  # every solved estimate with truth has a matching truth stamp
    ratio = np.linalg.norm(est[i, 1:4], axis=1) / np.linalg.norm(truth[j, 1:4], axis=1)
    assert np.allclose(ratio, 1.02, atol=1e-3)
    assert np.allclose(np.linalg.norm(est[:, 4:], axis=1), 1.0)
    report = (folder / "evaluation" / "report.md").read_text()
    assert "| `scaled` |" in report and "Worst" in report and "Windows without truth" in report
    assert "mocap gap of N ms" in report
    assert "| `scaled` | `rejected` | 1 | rejected: condition number 1e12 |" in report  # grouped by status code
    # the comparison table: one row per method with median / p90 of every error
    assert "| method | windows | solved | no truth | evaluated | scale % | position m | position % |" in report
    # worst windows with their diagnostics (excitation, residual, window-stage numbers)
    worst = report[report.index("### Worst"):]
    assert "accel_rms_mps2" in worst and "residual_rms_rad" in worst and "n_bearings_1" in worst


TUM_LINE = r"^\d+\.\d{9}( -?\d+\.\d{9}){7}$"


def test_tum_lines_are_strict_tum(evaluated):
    """Every TUM line: 'timestamp tx ty tz qx qy qz qw', 8 columns, timestamp = t_ref in seconds (all nine
    decimals of the ns stamp), a unit quaternion in the order x y z w of R = R_B1_B2."""
    import re

    from scipy.spatial.transform import Rotation

    folder, _ = evaluated
    df = pd.read_parquet(folder / "evaluation" / "windows.parquet")
    coop = df[(df["solver"] == "coop") & df["has_truth"]].drop_duplicates("t_ref_ns").sort_values("t_ref_ns")
    lines = (folder / "evaluation" / "tum" / "truth_drone0-drone1.tum").read_text().splitlines()
    assert len(lines) == len(coop)
    for line, (_, row) in zip(lines, coop.iterrows(), strict=True):
        assert re.match(TUM_LINE, line), line
        cols = line.split(" ")
        assert len(cols) == 8
        t_ns = int(row["t_ref_ns"])
        assert cols[0] == f"{t_ns // 1_000_000_000}.{t_ns % 1_000_000_000:09d}"
        values = np.array(cols[1:], dtype=float)
        assert np.allclose(values[:3], row[["true_px", "true_py", "true_pz"]].to_numpy(dtype=float), atol=1e-9)
        assert np.linalg.norm(values[3:]) == pytest.approx(1.0, abs=1e-8)
    # order x y z w: rebuilding R from the columns 5-8 as scipy's (x, y, z, w) gives the exact relative rotation
    flight = random_flight(np.random.default_rng(5), duration=12.0)
    st = flight.state(coop["t_ref_ns"].to_numpy() * 1e-9)
    r_true = np.swapaxes(st["drone0"].rotation, 1, 2) @ st["drone1"].rotation
    quats = np.array([line.split(" ")[4:] for line in lines], dtype=float)
    from vifuse_cli.geometry import rotation_error_deg

    assert rotation_error_deg(Rotation.from_quat(quats).as_matrix(), r_true).max() < 0.05
    w_first = Rotation.from_quat(np.roll(quats, 1, axis=1)).as_matrix()  # the wrong (w x y z) reading
    assert rotation_error_deg(w_first, r_true).max() > 1.0


def test_evo_ape_runs_on_the_tum_files(evaluated, tmp_path):
    """The real evo_ape (not a project dependency) on our TUM files: its APE RMSE of the translation and
    of the rotation angle equal our position_m and rotation_deg RMSE for the same method (evo associates
    the files by timestamp)."""
    import os
    import re
    import shutil
    import subprocess

    exe = shutil.which("evo_ape")
    if exe is None:
        pytest.skip("evo_ape is not on PATH (pip install evo in a separate venv and put its bin/ on PATH)")
    folder, summary = evaluated
    tum = folder / "evaluation" / "tum"
    env = {**os.environ, "HOME": str(tmp_path), "MPLBACKEND": "Agg"}  # evo writes ~/.evo/settings.json
    for method in ("exact", "scaled"):
        for relation, key in (("trans_part", "position_m"), ("angle_deg", "rotation_deg")):
            res = subprocess.run([exe, "tum", str(tum / "truth_drone0-drone1.tum"),
                                  str(tum / f"coop_{method}_drone0-drone1.tum"), "-r", relation],
                                 capture_output=True, text=True, env=env, timeout=120)
            assert res.returncode == 0, res.stderr + res.stdout
            rmse = float(re.search(r"^\s*rmse\s+(\S+)", res.stdout, re.M).group(1))
            ours = summary["solvers"]["coop"][method]["errors"][key]["rmse"]
            assert rmse == pytest.approx(ours, rel=1e-4, abs=2e-6), (method, relation)


def test_methods_filter_and_errors(tmp_path):
    make_dataset(tmp_path)
    summary = evaluate_dataset(tmp_path, methods="scaled", plots_enabled=False)
    assert list(summary["solvers"]) == ["coop"] and list(summary["solvers"]["coop"]) == ["scaled"]
    with pytest.raises(UsageError, match="unknown method"):
        evaluate_dataset(tmp_path, methods="nope")
    # without windows.parquet: still evaluated, window spans unknown and said so
    (tmp_path / "windows.parquet").unlink()
    summary = evaluate_dataset(tmp_path, methods="closed-form", plots_enabled=False)
    assert summary["solvers"]["single"]["closed-form"]["evaluated"] == len(WINDOW_TIMES) - 1
    assert any("windows.parquet not found" in n for n in summary["notes"])
    df = pd.read_parquet(tmp_path / "evaluation" / "windows.parquet")
    assert df["t_start_ns"].isna().all() and df["accel_rms_mps2"].isna().all() and df["accel_mps2"].notna().all()
    assert not (tmp_path / "evaluation" / "tum").exists()


def _rewrite_mocap(folder, mocap):
    import shutil

    shutil.rmtree(folder / "mocap.parquet")  # partitioned by agent: a folder
    write_table(mocap, folder, "mocap")


def test_missing_body_and_partial_overlap_give_no_truth_with_reasons(tmp_path):
    """No mocap at all for the second drone: coop rows are no_truth naming it, single rows (first drone)
    are still evaluated. Mocap ending at 8 s: later windows are no_truth 'outside the mocap time range'."""
    make_dataset(tmp_path)
    mocap = pd.read_parquet(tmp_path / "mocap.parquet")
    _rewrite_mocap(tmp_path, mocap[mocap["agent"].astype(str) == "drone0"])
    summary = evaluate_dataset(tmp_path, plots_enabled=False)
    df = pd.read_parquet(tmp_path / "evaluation" / "windows.parquet")
    coop = df[df["solver"] == "coop"]
    assert (coop["status"] == "no_truth: no motion capture for agent drone1").all()
    assert coop["scale_pct"].isna().all()
    assert summary["solvers"]["coop"]["exact"]["no_truth"] == len(WINDOW_TIMES)
    assert summary["solvers"]["single"]["closed-form"]["evaluated"] == len(WINDOW_TIMES) - 1

    t = mocap["t_ns"].to_numpy() * 1e-9
    _rewrite_mocap(tmp_path, mocap[t < 8.0])
    evaluate_dataset(tmp_path, methods="exact", plots_enabled=False)
    df = pd.read_parquet(tmp_path / "evaluation" / "windows.parquet")
    late = df[df["t_ref_ns"] * 1e-9 > 8.0]
    assert len(late) and late["status"].str.startswith("no_truth: t_ref outside the mocap time range").all()
    early = df[(df["t_ref_ns"] * 1e-9 < 7.5) & df["has_truth"]]
    assert (early["status"] == "ok").all() and early["position_m"].notna().all()


def test_no_overlap_cli_exit_3(tmp_path):
    make_dataset(tmp_path, shift_mocap_s=100.0)
    res = run_cli("evaluate", tmp_path, "--no-plots")
    assert_user_error(res, 3, "no solution has motion-capture truth", "mocap", "t_ref")


def test_no_overlap_is_a_clear_error_and_keeps_previous_output(tmp_path):
    make_dataset(tmp_path, shift_mocap_s=100.0)
    (tmp_path / "evaluation").mkdir()
    (tmp_path / "evaluation" / "old.txt").write_text("keep")
    with pytest.raises(DatasetError, match="no solution has motion-capture truth"):
        evaluate_dataset(tmp_path)
    assert (tmp_path / "evaluation" / "old.txt").read_text() == "keep"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]


def test_cli_json_and_console_table(tmp_path):
    make_dataset(tmp_path)
    res = run_cli("evaluate", tmp_path, "--json", "--methods", "exact,scaled", "--no-plots")
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)
    jsonschema.validate(summary, load_json_schema("summary"))
    assert summary == json.loads((tmp_path / "evaluation" / "summary.json").read_text())
    assert "scale % (med)" in res.stderr and "scaled" in res.stderr
    assert "plots skipped" in (tmp_path / "evaluation" / "report.md").read_text()
    assert not list((tmp_path / "evaluation").glob("*.png"))
    bad = run_cli("evaluate", tmp_path, "--methods", "bogus")
    assert_user_error(bad, 2, "--methods", "bogus", "exact")
    bad = run_cli("evaluate", tmp_path, "--truth-window", "-5")
    assert_user_error(bad, 2, "--truth-window", "-5")
    with pytest.raises(DatasetError, match="nowhere: dataset folder not found"):
        evaluate_dataset(tmp_path / "nowhere")
    import shutil

    shutil.rmtree(tmp_path / "mocap.parquet")
    with pytest.raises(DatasetError, match="mocap"):
        evaluate_dataset(tmp_path)


def test_without_matplotlib_plots_are_skipped_and_said_so(tmp_path, monkeypatch):
    from vifuse_cli.evaluate import plots

    make_dataset(tmp_path)
    monkeypatch.setattr(plots, "matplotlib_available", lambda: False)
    summary = evaluate_dataset(tmp_path, methods="exact")
    assert any("matplotlib is not installed" in n for n in summary["notes"])
    assert not list((tmp_path / "evaluation").glob("*.png"))
    assert "plots skipped: matplotlib is not installed" in (tmp_path / "evaluation" / "report.md").read_text()


def test_truth_options(tmp_path):
    from vifuse_cli.evaluate import TruthConfig, truth_config

    make_dataset(tmp_path)
    cfg = truth_config(truth_window_ms=100, rotation_window_ms=0, max_gap_ms=20)
    assert (cfg.half_width, cfg.rotation, cfg.max_gap) == (0.05, "slerp", 0.02)
    summary = evaluate_dataset(tmp_path, methods="exact", plots_enabled=False, config=cfg)
    assert summary["truth"]["rotation"].startswith("SLERP between the bracketing mocap samples")
    assert summary["truth"]["max_gap_ms"] == 20.0
    with pytest.raises(UsageError, match="--rotation-window"):
        truth_config(rotation_window_ms=-1)
    default = truth_config()
    assert (default.rotation, default.rotation_half_width) == ("adaptive", 0.75) and default == TruthConfig()
    fixed = truth_config(rotation_window_ms=600, rotation_adaptive=False)
    assert (fixed.rotation, fixed.rotation_half_width) == ("smoothed", 0.3)


def test_detector_track_ids_are_mapped_by_vote(tmp_path):
    """Track ids 0 and 1 are rig landmarks 2 and 0: mapped once for the dataset, errors as planted."""
    make_dataset(tmp_path, feature_ids=("landmark:0", "landmark:1"))
    summary = evaluate_dataset(tmp_path, methods="closed-form", plots_enabled=False)
    d = summary["solvers"]["single"]["closed-form"]["errors"]["distance_pct"]
    assert d["max"] == pytest.approx(5.0, abs=0.05) and d["median"] == pytest.approx(2.5, abs=0.05)
    assert any("detector track ids" in n for n in summary["notes"])
    df = pd.read_parquet(tmp_path / "evaluation" / "windows.parquet")
    ok = df[df["status"] == "ok"]
    assert (ok["feature_match"] == "track-vote").all()
    assert all(list(x) == [2, 0] for x in ok["feature_landmarks"])


def test_truth_check_finds_the_truth_next_to_the_recording(tmp_path):
    """vifuse simulate writes truth.parquet next to the recording (sample_data/ does): evaluate finds it
    through the manifest's inputs when the dataset has no truth table of its own."""
    import shutil

    data = tmp_path / "data"
    data.mkdir()
    make_dataset(data)
    recording = tmp_path / "recording"
    recording.mkdir()
    (recording / "flight.mcap").write_bytes(b"")
    shutil.move(data / "truth.parquet", recording / "truth.parquet")
    (data / "manifest.json").write_text(json.dumps({"vifuse_manifest": 1, "inputs": [
        {"path": str(recording / "flight.mcap"), "kind": "mcap"}]}))
    summary = evaluate_dataset(data, methods="exact", plots_enabled=False)
    check = summary["truth_check"]
    assert check["source"] == str(recording / "truth.parquet") and check["rows"] == len(WINDOW_TIMES) - 1
    assert check["position_mm_median"] <= check["position_mm_max"] < 1.0
    (data / "manifest.json").write_text(json.dumps({"vifuse_manifest": 1, "inputs": []}))
    assert "truth_check" not in evaluate_dataset(data, methods="exact", plots_enabled=False)


def test_truth_prepared_earlier_is_used_only_while_it_holds(tmp_path):
    """`vifuse run` prepares the truth in a pool worker before the solutions exist (prepare_truth_task): the
    evaluation with it is the evaluation without it; a prepared truth whose config, mocap or clock offsets no
    longer match the dataset is prepared again (a marker note shows which one was used)."""
    from vifuse_cli.evaluate import TruthConfig, truth_config
    from vifuse_cli.evaluate.stage import prepare_truth, prepare_truth_task

    flight = make_dataset(tmp_path)
    evaluate_dataset(tmp_path, plots_enabled=False)
    direct = pd.read_parquet(tmp_path / "evaluation" / "windows.parquet").drop(columns=["runtime_us"])

    def marked(prepared):
        assert prepared is not None
        prepared.notes.append("marker: prepared earlier")
        return prepared

    used = evaluate_dataset(tmp_path, plots_enabled=False,
                            prepared=marked(prepare_truth_task((str(tmp_path), TruthConfig(), None))))
    assert "marker: prepared earlier" in used["notes"]
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "evaluation" / "windows.parquet")
                                  .drop(columns=["runtime_us"]), direct)
    other_config = evaluate_dataset(tmp_path, plots_enabled=False, config=truth_config(max_gap_ms=20),
                                    prepared=marked(prepare_truth(tmp_path)))
    assert "marker: prepared earlier" not in other_config["notes"]
    # the window stage's manifest names no offset (0): a truth shifted by 5 ms is not the dataset's
    shifted = marked(prepare_truth(tmp_path, offsets_ns={name: 5_000_000 for name in flight.names}))
    assert "marker: prepared earlier" not in evaluate_dataset(tmp_path, plots_enabled=False, prepared=shifted)["notes"]
    stale = marked(prepare_truth(tmp_path))
    _rewrite_mocap(tmp_path, pd.read_parquet(tmp_path / "mocap.parquet").iloc[::2])
    assert "marker: prepared earlier" not in evaluate_dataset(tmp_path, plots_enabled=False, prepared=stale)["notes"]
