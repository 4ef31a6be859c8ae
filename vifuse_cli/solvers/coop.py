"""The cooperative methods by name, and running several of them on one window.

``linear``    the paper's closed form C (coop_linear.solve_linear)
``analytic``  the paper's analytic solution A (coop_analytic.solve_analytic, when available)
``separated`` Property 2: SO(3) Procrustes + angular-weighted linear solve (coop_separated)
``ml``        maximum likelihood on bearing angles, lever arms exact (coop_ml.solve_ml)

The default is ``ml``: the most accurate in benchmarks/results/coop_loops.md.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from vifuse_cli.solvers.coop_common import count_status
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


def solve_coop_window(window: CoopWindow, methods: list[str], ml_options: dict | None = None) -> dict[str, Solution]:
    """Run ``methods`` on one window. ``ml`` starts from the closed forms computed for the other methods
    (shared) and runs the others it needs itself; its ``runtime_us`` includes the shared ones.
    ``ml_options``: keyword arguments of :func:`coop_ml.solve_ml` (e.g. ``accel_bias``, ``accel_bias_prior_sigma``)."""
    table = coop_methods()
    out: dict[str, Solution] = {}
    status = count_status(window)
    if status is not None:  # the same verdict for every method, none run
        return {name: Solution(status=status, extra={"method": name, "runtime_us": 0.0}) for name in methods}
    for name in methods:
        if name != "ml":
            out[name] = _timed(table[name], window)
    if "ml" in methods:
        # the closed forms computed for the other methods are ml's first starts; the rest it runs lazily,
        # cheapest first, only when none of these is close (its runtime_us includes the shared ones)
        inits = {name: out[name] for name in default_initializers() if name in out}
        init_us = sum(sol.extra.get("runtime_us", 0.0) for sol in inits.values())
        ml = _timed(lambda w: solve_ml(w, initial=inits, **(ml_options or {})), window)
        ml.extra["runtime_us"] += init_us
        out["ml"] = ml
    return {name: out[name] for name in methods}
