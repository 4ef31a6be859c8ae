"""Simulator (docstring completed below in a later step)."""

from __future__ import annotations

from pathlib import Path

from vifuse_cli.simulate.options import SimulationOptions, check_arguments, parse_seconds_list


def run_simulation(out: Path | str, scenario: str = "loops", n_agents: int = 2, duration: float = 12.0,
                   seed: int = 0, fmt: str = "mcap", options: SimulationOptions | None = None) -> Path:
    """Simulate and write one recording (see :func:`vifuse_cli.simulate.run.run_simulation`).

    Arguments are checked before the heavy modules load, so a bad command fails at once.
    """
    options = options or SimulationOptions()
    check_arguments(Path(out).expanduser(), scenario, n_agents, duration, seed, fmt, options)
    from vifuse_cli.simulate.run import run_simulation as _run

    return _run(out, scenario, n_agents, duration, seed, fmt, options)


__all__ = ["SimulationOptions", "check_arguments", "parse_seconds_list", "run_simulation"]
