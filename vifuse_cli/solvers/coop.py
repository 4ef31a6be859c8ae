"""The cooperative methods by name, and running several of them on one window.

``linear``    the paper's closed form C (coop_linear.solve_linear)
``analytic``  the paper's analytic solution A (coop_analytic.solve_analytic, when available)
``separated`` Property 2: SO(3) Procrustes + angular-weighted linear solve (coop_separated)
``ml``        maximum likelihood on bearing angles, lever arms exact (coop_ml.solve_ml)

The default is ``ml``: the most accurate in benchmarks/results/coop_loops.md.

After ``ml``, :func:`solve_coop_window` checks an ``ok`` ml answer whose relative rotation is not fixed by
synchronized ray pairs (one camera, or camera 2 unsynchronized) for other minima the data allow
(coop_ambiguity.ambiguity_check): a distinct minimum within the chi-square profile-likelihood limit but outside
the reported covariance's region turns the status into ``ambiguous: ...`` (covariance withheld).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np

from vifuse_cli.solvers.coop_ambiguity import ambiguity_check
from vifuse_cli.solvers.coop_common import count_status, finish
from vifuse_cli.solvers.coop_linear import solve_linear
from vifuse_cli.solvers.coop_ml import default_initializers, solve_ml
from vifuse_cli.solvers.coop_separated import solve_separated
from vifuse_cli.solvers.problem import CoopWindow, Solution

DEFAULT_COOP_METHOD = "ml"


def _analytic() -> Callable[[CoopWindow], Solution] | None:
    try:
        from vifuse_cli.solvers.coop_analytic import solve_analytic
    except ImportError:
        return None
    return solve_analytic


def coop_methods() -> dict[str, Callable[[CoopWindow], Solution]]:
    """Every available cooperative method, in report order."""
    methods: dict[str, Callable[[CoopWindow], Solution]] = {"linear": solve_linear}
    analytic = _analytic()
    if analytic is not None:
        methods["analytic"] = analytic
    methods["separated"] = solve_separated
    methods["ml"] = solve_ml
    return methods


def _timed(fn: Callable[[CoopWindow], Solution], window: CoopWindow) -> Solution:
    start = time.perf_counter()
    try:
        sol = fn(window)
    except (np.linalg.LinAlgError, FloatingPointError, ValueError) as exc:
        sol = Solution(status=f"solver_failed: {type(exc).__name__}: {exc}")
    sol.extra["runtime_us"] = (time.perf_counter() - start) * 1e6
    return sol


def solve_coop_window(window: CoopWindow, methods: list[str], ml_options: dict | None = None,
                      precomputed: dict[str, Solution] | None = None,
                      initializers: dict[str, Callable[[CoopWindow], Solution]] | None = None,
                      check_ambiguity: bool = True) -> dict[str, Solution]:
    """Run ``methods`` on one window. ``ml`` starts from the closed forms computed for the other methods
    (shared) and runs the others it needs itself; its ``runtime_us`` includes the shared ones.
    ``ml_options``: keyword arguments of :func:`coop_ml.solve_ml` (e.g. ``accel_bias``, ``accel_bias_prior_sigma``).
    ``precomputed``: solutions of this window already computed by method name (e.g. a batched analytic,
    with its ``runtime_us`` share), used instead of running those methods. ``initializers``: closed forms
    ml runs lazily when it needs them, by name (:func:`coop_ml.solve_ml`); the ``runtime_us`` their
    solutions carry is added to ml's (a batch's share, not the time of a cache lookup). ``check_ambiguity``:
    run :func:`coop_ambiguity.ambiguity_check` on ml's answer (its time is part of ml's ``runtime_us`` and is
    ``extra["ambiguity_us"]``; its numbers are ``extra["ambiguity"]``)."""
    table = coop_methods()
    out: dict[str, Solution] = {}
    status = count_status(window)
    if status is not None:  # the same verdict for every method, none run
        return {name: Solution(status=status, extra={"method": name, "runtime_us": 0.0}) for name in methods}
    for name in methods:
        if name != "ml":
            out[name] = precomputed[name] if precomputed and name in precomputed else _timed(table[name], window)
    if "ml" in methods:
        # the closed forms computed for the other methods are ml's first starts; the rest it runs lazily,
        # cheapest first, only when none of these is close (its runtime_us includes the shared ones)
        inits = {name: out[name] for name in default_initializers() if name in out}
        init_us = sum(sol.extra.get("runtime_us", 0.0) for sol in inits.values())
        lazy_us: list[float] = []
        counted = None
        if initializers:
            def counted_run(fn: Callable[[CoopWindow], Solution]) -> Callable[[CoopWindow], Solution]:
                def run(w: CoopWindow) -> Solution:
                    start = time.perf_counter()
                    sol = fn(w)
                    # the call's own time (a lookup, or the whole batch for the first window) is replaced by
                    # the solution's runtime_us (its share of the batch)
                    lazy_us.append(float(sol.extra.get("runtime_us", 0.0)) - (time.perf_counter() - start) * 1e6)
                    return sol
                return run

            counted = {name: counted_run(fn) for name, fn in initializers.items()}
        options = dict(ml_options or {})
        if counted:
            options["initializers"] = counted
        ml = _timed(lambda w: solve_ml(w, initial=inits, **options), window)
        ml.extra["runtime_us"] += init_us + sum(lazy_us)
        if check_ambiguity:
            _check_ambiguity(window, ml, {name: sol for name, sol in out.items() if name != "ml"}, options)
        out["ml"] = ml
    return {name: out[name] for name in methods}


def _check_ambiguity(window: CoopWindow, ml: Solution, closed_forms: dict[str, Solution],
                     ml_options: dict | None = None) -> None:
    """coop_ambiguity.ambiguity_check on ``ml`` (in place): its numbers in ``extra``, its verdict in the status.

    When the check found a minimum that fits better than ml's by more than the check's own limit (ml stopped in
    a local minimum the data reject: :attr:`AmbiguityReport.lower`), ml is solved again from it
    (``ml_options`` as for the first solve); the new answer replaces the old one only if it is ``ok`` and passes
    the check itself (``extra["restarted_from"]`` says so), else the window keeps the ``ambiguous`` verdict.

    An ``ok`` answer whose rotation is a reflection (determinant -1: ml refined a start outside SO(3)) is
    ``solver_failed`` instead: no check of it is meaningful."""
    start = time.perf_counter()
    if ml.status == "ok" and ml.rotation is not None and float(np.linalg.det(ml.rotation)) < 0.0:
        ml.status = (f"solver_failed: rotation is a reflection (determinant {np.linalg.det(ml.rotation):.3g}, "
                     f"start {ml.extra.get('start')})")
        ml.covariance = None
        ml.extra["ambiguity_us"] = 0.0
        return
    try:
        report = ambiguity_check(window, ml, closed_forms)
    except (np.linalg.LinAlgError, FloatingPointError, ValueError) as exc:  # the check failed: say so, keep ml
        ml.extra["ambiguity"] = {"error": f"{type(exc).__name__}: {exc}"}
        report = None
    elapsed = (time.perf_counter() - start) * 1e6
    ml.extra["ambiguity_us"] = elapsed
    ml.extra["runtime_us"] += elapsed
    if report is None:
        return
    ml.extra["ambiguity"] = report.summary()
    if report.status is not None and report.lower and report.alternative is not None:
        retried = _restart_from_alternative(window, report, closed_forms, ml_options)
        ml.extra["ambiguity_us"] += (time.perf_counter() - start) * 1e6 - elapsed
        ml.extra["runtime_us"] += (time.perf_counter() - start) * 1e6 - elapsed
        if retried is not None:
            first = {"status": report.status, "ambiguity": ml.extra["ambiguity"]}
            runtime, ambiguity_us = ml.extra["runtime_us"], ml.extra["ambiguity_us"]
            for f in dataclasses.fields(Solution):
                setattr(ml, f.name, getattr(retried, f.name))
            ml.extra.update(runtime_us=runtime, ambiguity_us=ambiguity_us, restarted_from=first)
            return
    if report.status is not None:
        ml.status = report.status
        ml.covariance = None  # it describes one of the minima only


def _restart_from_alternative(window: CoopWindow, report, closed_forms: dict[str, Solution],
                              ml_options: dict | None) -> Solution | None:
    """ml solved from the ambiguity check's better minimum; None unless that answer is ``ok``, a rotation,
    and passes :func:`coop_ambiguity.ambiguity_check` itself."""
    xi_a, eta_a, rot_a = report.alternative
    start = finish(window, xi_a, eta_a, rot_a, "ambiguity-alternative")
    options = {k: v for k, v in (ml_options or {}).items() if k != "initial"}
    try:
        retried = solve_ml(window, initial={"ambiguity-alternative": start}, **options)
        if retried.status != "ok" or retried.rotation is None or float(np.linalg.det(retried.rotation)) < 0.0:
            return None
        second = ambiguity_check(window, retried, closed_forms)
    except (np.linalg.LinAlgError, FloatingPointError, ValueError):
        return None
    if second is None or second.status is not None:
        return None
    retried.extra["ambiguity"] = second.summary()
    return retried
