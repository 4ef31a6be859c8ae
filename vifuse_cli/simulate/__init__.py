"""Simulator (docstring completed below in a later step)."""

from vifuse_cli.simulate.run import SimulationOptions, parse_seconds_list, run_simulation

__all__ = ["SimulationOptions", "parse_seconds_list", "run_simulation"]
