"""Solvers: single-agent and cooperative methods (pure functions), and the ``solve`` stage."""

from vifuse_cli.solvers.dataset import solve_dataset

__all__ = ["solve_dataset"]
