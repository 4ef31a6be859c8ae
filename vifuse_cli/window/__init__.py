"""Time alignment and windowing: ``build_windows`` writes OUT/windows.parquet, ``read_windows`` streams it.

Pure building blocks (no I/O) for tests and benchmarks: :mod:`vifuse_cli.window.assemble`
(``AgentImu``, ``BearingSeries``, ``coop_window``, ``single_window``, ``iter_coop_windows``, ...),
:mod:`vifuse_cli.window.clock` and :mod:`vifuse_cli.window.bias`.
"""

from vifuse_cli.window.assemble import (
    AgentImu,
    AssembledWindow,
    BearingSeries,
    Thresholds,
    coop_window,
    iter_coop_windows,
    iter_single_windows,
    single_window,
    window_starts,
)
from vifuse_cli.window.build import build_windows
from vifuse_cli.window.table import read_window_summary, read_windows, row_to_window, window_row

__all__ = [
    "AgentImu", "AssembledWindow", "BearingSeries", "Thresholds", "build_windows", "coop_window",
    "iter_coop_windows", "iter_single_windows", "read_window_summary", "read_windows", "row_to_window",
    "single_window", "window_row", "window_starts",
]
