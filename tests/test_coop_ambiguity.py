"""The multi-start ambiguity check of coop ml (solvers/coop_ambiguity.py): its cost model against the kinematic
truth, and its verdict on one-camera windows with and without a heading ambiguity."""

from __future__ import annotations

import numpy as np
import pytest

from vifuse_cli.geometry import rotation_error_deg, so3_exp
from vifuse_cli.simulate.trajectory import random_flight
from vifuse_cli.simulate.windows import coop_truth, exact_coop_window
from vifuse_cli.solvers import coop_ambiguity as ca
from vifuse_cli.solvers.coop import solve_coop_window
from vifuse_cli.solvers.problem import Solution

OBS, TGT = "drone0", "drone1"
TAGS = np.array([[0.0, 0.1, 0.0], [0.0, -0.1, 0.0]])  # two tags symmetric about the body origin (coop-loops rig)
CAMERA = np.array([0.05, 0.0, 0.0])
LEVER = dict(camera_centre_1=[0.06, 0.01, 0.03], camera_centre_2=[0.05, -0.02, 0.02],
             tags_1=[[0.0, 0.1, 0.03], [0.0, -0.1, 0.03]], tags_2=[[0.1, 0.0, 0.02], [-0.1, 0.0, 0.02]])
SIGMA = 1e-3


@pytest.fixture(scope="module")
def loops():
    return random_flight(np.random.default_rng(11))


@pytest.fixture(scope="module")
def spin():
    """Both drones take off and turn in place (robustness variant ``spin``): the relative acceleration is the
    difference of two vertical take-off profiles."""
    return random_flight(np.random.default_rng(3), scenario="spin")


def _one_camera(flight, t0: float, rng: np.random.Generator | None, sigma: float = SIGMA, **kw):
    return exact_coop_window(flight, OBS, TGT, t0, 3.0, rate_2=None, sigma_rad=sigma, rng=rng,
                             camera_centre_1=CAMERA, tags_1=TAGS, tags_2=TAGS, **kw)


@pytest.mark.parametrize("two", [False, True])
@pytest.mark.parametrize("bias", [None, 0.3])
def test_cost_model_exact_with_analytic_jacobian(loops, two, bias):
    """Noise-free: zero cost at the truth (lever arms, tag assignment, both cameras), the analytic Jacobian equals
    central differences, and LM from a perturbed start returns to the truth."""
    w = exact_coop_window(loops, OBS, TGT, 5.0, 3.0, rate_2=30.0 if two else None, **LEVER)
    xi, eta, rot = coop_truth(loops, OBS, TGT, 5.0)
    model = ca.ray_model(w, bias)
    assert model.n_rays == 2 * (len(w.cam1) + (len(w.cam2) if two else 0))
    assert ca.cost(model, xi, eta, rot) < 1e-16
    rng = np.random.default_rng(0)
    params = np.zeros(model.n_params)
    params[0:3], params[3:6] = xi + 0.1, eta - 0.05
    if bias is not None:
        params[9:15] = 0.5 * rng.normal(size=6)
    rot0 = so3_exp([0.02, -0.01, 0.03]) @ rot
    res, jac, assignment = ca.evaluate(model, params, rot0, jacobian=True)
    numeric = np.zeros_like(jac)
    for k in range(model.n_params):
        step = np.zeros(model.n_params)
        step[k] = 1e-6
        numeric[:, k] = (ca.evaluate(model, params + step, rot0, assignment=assignment)[0]
                         - ca.evaluate(model, params - step, rot0, assignment=assignment)[0]) / 2e-6
    assert np.max(np.abs(jac - numeric)) < 1e-6 * np.max(np.abs(jac))
    found = ca.minimize(model, xi + 0.05, eta - 0.02, so3_exp([0.01, 0.0, 0.0]) @ rot)
    assert found.cost < 1e-16
    assert np.max(np.abs(found.xi - xi)) < 1e-8 and np.max(np.abs(found.eta - eta)) < 1e-8
    assert np.radians(rotation_error_deg(found.rot, rot)) < 1e-8
    # the state at t_ref of the truth's minimum is the truth (the difference the check measures)
    p, v, r = coop_truth(loops, OBS, TGT, 8.0)
    assert np.max(np.abs(ca._state_difference(w, model, found, Solution(position=p, velocity=v, rotation=r)))) < 1e-8


def test_spin_take_off_one_camera_is_ambiguous(spin):
    """One camera, both drones climbing while turning in place, symmetric tags, biases unknown: the half turn of
    R_A about gravity changes neither the (vertical) relative acceleration nor the tag pattern; ml is `ok` with a
    covariance of a few tenths of a degree, the check finds the mirror minimum at the same cost."""
    w = _one_camera(spin, 0.5, np.random.default_rng(5))
    sol = solve_coop_window(w, ["ml"], ml_options={"accel_bias": True})["ml"]
    assert sol.status.startswith("ambiguous:"), sol.status
    assert sol.covariance is None
    rep = sol.extra["ambiguity"]
    assert rep["status"] == sol.status
    assert abs(rep["best_alternative_cost"] - rep["ml_cost"]) < rep["cost_limit"]
    assert rep["mahalanobis"] ** 2 > ca.CHI2_STATE
    assert rep["rotation_deg"] > 90.0  # the mirror: a half turn about gravity
    # the same window without the check: the confident answer this prevents
    plain = solve_coop_window(w, ["ml"], ml_options={"accel_bias": True}, check_ambiguity=False)["ml"]
    assert plain.status == "ok" and plain.covariance is not None
    assert np.degrees(np.sqrt(np.max(np.linalg.eigvalsh(plain.covariance[6:9, 6:9])))) < 5.0


def test_spin_take_off_noise_free_is_exactly_ambiguous(spin):
    """Noise-free bearings (a stated sigma): ml may land on the truth, the mirror fits exactly as well."""
    w = _one_camera(spin, 0.5, None)
    sol = solve_coop_window(w, ["ml"], ml_options={"accel_bias": True})["ml"]
    assert sol.status.startswith("ambiguous:"), sol.status
    rep = sol.extra["ambiguity"]
    assert rep["ml_cost"] < 1e-12 and rep["best_alternative_cost"] < 1e-12
    assert rep["rotation_deg"] > 90.0


def test_well_excited_one_camera_stays_ok(loops):
    """Looping flight, one camera, noisy bearings, biases unknown: every other minimum is far above the limit."""
    w = _one_camera(loops, 5.0, np.random.default_rng(7))
    sol = solve_coop_window(w, ["ml"], ml_options={"accel_bias": True})["ml"]
    assert sol.status == "ok", sol.status
    assert sol.covariance is not None
    rep = sol.extra["ambiguity"]
    assert rep["status"] is None and rep["starts"] >= 2
    if rep["best_alternative_cost"] is not None:
        assert rep["best_alternative_cost"] - rep["ml_cost"] > rep["cost_limit"]
    p, v, r = coop_truth(loops, OBS, TGT, 8.0)
    assert rotation_error_deg(sol.rotation, r) < 2.0
    assert np.linalg.norm(sol.position - p) / np.linalg.norm(p) < 0.05


def test_noise_free_well_excited_exact_and_ok(loops):
    """Noise-free bearings with a stated sigma: ml exact, the check runs and keeps `ok`."""
    w = _one_camera(loops, 5.0, None)
    sol = solve_coop_window(w, ["ml"])["ml"]
    assert sol.status == "ok", sol.status
    assert sol.extra["ambiguity"]["status"] is None
    assert sol.extra["ambiguity"]["ml_cost"] < 1e-12
    p, v, r = coop_truth(loops, OBS, TGT, 8.0)
    assert np.linalg.norm(sol.position - p) / np.linalg.norm(p) < 1e-8
    assert np.linalg.norm(sol.velocity - v) / np.linalg.norm(v) < 1e-8
    assert np.radians(rotation_error_deg(sol.rotation, r)) < 1e-8


def test_synchronized_two_camera_windows_are_not_checked(loops):
    """Property 2 fixes R_A from the antiparallel pairs: the check does not apply (and costs nothing)."""
    w = exact_coop_window(loops, OBS, TGT, 5.0, 3.0, sigma_rad=SIGMA, rng=np.random.default_rng(1),
                          camera_centre_1=CAMERA, camera_centre_2=CAMERA, tags_1=TAGS, tags_2=TAGS)
    assert not ca.applies(w)
    sol = solve_coop_window(w, ["ml"])["ml"]
    assert sol.status == "ok"
    assert "ambiguity" not in sol.extra
    assert ca.ambiguity_check(w, sol) is None


def test_reflection_is_not_ok(spin):
    """ml can refine a start outside SO(3) (here ``linear`` on a noise-free one-camera spin window) into an `ok`
    answer with determinant -1; solve_coop_window reports it as a solver failure."""
    w = _one_camera(spin, 1.0, None)
    sol = solve_coop_window(w, ["ml"], ml_options={"accel_bias": True})["ml"]
    plain = solve_coop_window(w, ["ml"], ml_options={"accel_bias": True}, check_ambiguity=False)["ml"]
    if plain.status == "ok" and np.linalg.det(plain.rotation) < 0:
        assert sol.status.startswith("solver_failed: rotation is a reflection"), sol.status
    assert not (sol.status == "ok" and np.linalg.det(sol.rotation) < 0)


def test_local_minimum_is_restarted_from_the_better_alternative():
    """coop-loops, one camera (benchmarks/bench_coop_loops.make_trial, seed 1, first trial): ml alone stops in a
    local minimum ~159 deg off; the check finds a minimum that fits better by more than its limit, ml restarted
    from it passes the check, and that answer replaces the first (within a few degrees of the truth)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
    from bench_coop_loops import make_trial

    window, truth, _ = make_trial(np.random.default_rng(1), length=3.0, two_cameras=False)
    methods = ["linear", "analytic", "ml"]
    plain = solve_coop_window(window, methods, check_ambiguity=False)["ml"]
    checked = solve_coop_window(window, methods)["ml"]
    assert plain.status == "ok" and rotation_error_deg(plain.rotation, truth[2]) > 90.0
    assert checked.status == "ok" and "restarted_from" in checked.extra, checked.status
    assert checked.extra["restarted_from"]["status"].startswith("ambiguous")
    assert rotation_error_deg(checked.rotation, truth[2]) < 5.0
    assert checked.covariance is not None


@pytest.mark.parametrize("two", [False, True])
@pytest.mark.parametrize("bias", [None, 0.3])
def test_profile_rotations_exact_noise_free(loops, two, bias):
    """Noise-free: at the true rotation the batched profile of the linear unknowns (translation, biases) returns
    the truth's from a perturbed start (cost ~0), and at other rotations it never costs less than the full LM from
    that rotation with the linear unknowns free (it is that minimization restricted to the rotation given)."""
    w = exact_coop_window(loops, OBS, TGT, 5.0, 3.0, rate_2=30.0 if two else None, **LEVER)
    xi, eta, rot = coop_truth(loops, OBS, TGT, 5.0)
    model = ca.ray_model(w, bias)
    n_lin = model.n_params - 3
    x0 = np.zeros(n_lin)
    x0[0:3], x0[3:6] = xi + np.array([0.3, -0.2, 0.1]), eta + 0.05
    if bias is not None:
        x0[6:] = 0.2
    truth = np.zeros(model.n_params)
    truth[0:3], truth[3:6] = xi, eta
    rots = np.stack([rot, so3_exp([0.0, 0.0, 0.3]) @ rot])
    params, costs = ca.profile_rotations(model, rots, ca._ray_lengths(model, truth, rot), passes=8, x0=x0)
    assert costs[0] < 1e-14
    assert np.max(np.abs(params[0, 0:3] - xi)) < 1e-8 and np.max(np.abs(params[0, 3:6] - eta)) < 1e-8
    if bias is not None:
        assert np.max(np.abs(params[0, 9:])) < 1e-7
    # the costs are the model's own at the returned unknowns
    for p, r, c in zip(params, rots, costs, strict=True):
        assert c == pytest.approx(ca.cost(model, p[0:3], p[3:6], r, p[9:] if bias is not None else None), rel=1e-10)
    assert costs[1] > 1.0  # a 17 deg heading error does not fit noise-free rays


def _bench_trials(n: int, **kw):
    """The first ``n`` windows of benchmarks/bench_coop_ambiguity.py's one-camera variants (seed 1)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
    from bench_coop_loops import make_trial

    rng = np.random.default_rng(1)
    return [make_trial(rng, length=3.0, two_cameras=False, **kw)[:2] for _ in range(n)]


def test_stopped_short_in_the_bias_valley_is_ambiguous():
    """coop-loops, one camera, unknown accelerometer biases (the benchmark's third variant, seed 1, 13th window): ml
    ends 35 deg off, `ok`, with a covariance that puts the truth 60 sigma away; its joint stage stopped along the
    flat tilt-bias-heading valley. Re-minimized from ml's answer, the check's model walks 32 deg along it to a point
    within 3 deg of the truth that fits better by more than the limit, outside the reported covariance: the window
    is `ambiguous` (ml restarted from that point returns to its first answer, so no restart replaces it)."""
    window, truth = _bench_trials(13, accel_bias_std=0.05)[12]
    methods = ["linear", "analytic", "ml"]
    options = {"accel_bias": True}
    plain = solve_coop_window(window, methods, ml_options=options, check_ambiguity=False)["ml"]
    assert plain.status == "ok" and rotation_error_deg(plain.rotation, truth[2]) > 20.0
    checked = solve_coop_window(window, methods, ml_options=options)["ml"]
    assert checked.status.startswith("ambiguous:"), checked.status
    rep = checked.extra["ambiguity"]
    assert rep["alternative_start"] == "reported"
    assert rep["ml_cost"] - rep["best_alternative_cost"] > rep["cost_limit"]
    assert rep["mahalanobis"] ** 2 > ca.CHI2_COVARIANCE
    report = ca.ambiguity_check(window, plain)
    true_start = ca.start_unknowns(window, Solution(position=truth[0], velocity=truth[1], rotation=truth[2]))
    assert rotation_error_deg(report.alternative[2], true_start[2]) < 5.0


def test_ml_finds_the_mirror_basin_itself(monkeypatch):
    """coop-loops, one camera (the benchmark's second variant, seed 1, 7th window): the first consistent basin ml
    reaches is the mirror, 125 deg off; ml refines its half turn about gravity too and keeps the better fit, so
    without the check it returns the right answer (switched off, the old behaviour: the mirror)."""
    from vifuse_cli.solvers import coop_ml

    window, truth = _bench_trials(7)[6]
    methods = ["linear", "analytic", "ml"]
    found = solve_coop_window(window, methods, check_ambiguity=False)["ml"]
    assert found.status == "ok" and rotation_error_deg(found.rotation, truth[2]) < 5.0, found.extra.get("start")
    assert "flipped up" in found.extra["start"]
    monkeypatch.setattr(coop_ml, "EXPLORE_ONE_CAMERA", False)
    mirror = solve_coop_window(window, methods, check_ambiguity=False)["ml"]
    # switched off, ml stays in the mirror: 125 deg off and `ok` before the IMU-noise test of coop ml; that test
    # now rejects the stated IMU noise there and the scale check with the larger noise says Property 1
    assert rotation_error_deg(mirror.rotation, truth[2]) > 90.0
    assert mirror.status == "ok" or mirror.status.startswith("no_relative_acceleration"), mirror.status
