"""Logging and progress on stderr (stdout is reserved for ``--json`` output)."""

from __future__ import annotations

import logging
import sys
import time

logger = logging.getLogger("vifuse")


def setup_logging(quiet: bool = False, verbose: bool = False) -> None:
    level = logging.WARNING if quiet else (logging.DEBUG if verbose else logging.INFO)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("vifuse: %(message)s"))
    logger.handlers[:] = [handler]
    logger.setLevel(level)
    logger.propagate = False


class Progress:
    """A minimal progress line on stderr, redrawn at most every 0.2 s; silent when not a TTY or ``--quiet``."""

    def __init__(self, label: str, total: int | None = None, enabled: bool | None = None):
        self.label, self.total, self.count = label, total, 0
        if enabled is None:
            enabled = sys.stderr.isatty() and logger.getEffectiveLevel() <= logging.INFO
        self.enabled = enabled
        self._last = 0.0
        self._start = time.perf_counter()

    def update(self, n: int = 1) -> None:
        self.count += n
        now = time.perf_counter()
        if self.enabled and now - self._last > 0.2:
            self._last = now
            of = f"/{self.total}" if self.total else ""
            sys.stderr.write(f"\r{self.label}: {self.count}{of}")
            sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            dt = time.perf_counter() - self._start
            sys.stderr.write(f"\r{self.label}: {self.count} in {dt:.1f} s\n")
            sys.stderr.flush()
