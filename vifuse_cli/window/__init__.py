"""Time alignment and windowing: ``build_windows`` writes OUT/windows.parquet, ``read_windows`` streams it.

Pure building blocks (no I/O) for tests and benchmarks: :mod:`vifuse_cli.window.assemble`
(``AgentImu``, ``BearingSeries``, ``coop_window``, ``single_window``, ``iter_coop_windows``, ...),
:mod:`vifuse_cli.window.clock` and :mod:`vifuse_cli.window.bias`.

The names are imported lazily (PEP 562): a solve worker needs only :mod:`.table` and :mod:`.bias`,
not :mod:`.build` and its pandas (0.5 s of CPU per process).
"""

from __future__ import annotations

import importlib
from typing import Any

_WHERE = {
    "AgentImu": "assemble", "AssembledWindow": "assemble", "BearingSeries": "assemble", "Thresholds": "assemble",
    "coop_window": "assemble", "iter_coop_windows": "assemble", "iter_single_windows": "assemble",
    "single_window": "assemble", "window_starts": "assemble", "build_windows": "build",
    "read_window_summary": "table", "read_windows": "table", "row_to_window": "table", "window_row": "table",
}

__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{module}"), name)
