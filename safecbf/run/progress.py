"""Progress of a long run or sweep on stderr, by time, never by step count."""

from __future__ import annotations

import os
import sys
import time

__all__ = ["Progress"]

class Progress:
    """Progress on stderr, by time: first after :attr:`FIRST` s, then every :attr:`EVERY` s.

    In a terminal the line is rewritten in place; otherwise (``progress=True`` with stderr
    redirected) each report is a line of its own.
    """

    FIRST, EVERY = 1.0, 2.0

    def __init__(self, total: int, label: str, enabled: bool | None):
        tty = sys.stderr.isatty()
        if enabled is None:
            enabled = tty and not os.environ.get("CI") and "PYTEST_CURRENT_TEST" not in os.environ
        self.enabled, self.total, self.label, self.tty = bool(enabled) and total > 0, total, \
            label, tty
        self.shown = False
        self.start = time.perf_counter()
        self.next = self.start + self.FIRST

    def update(self, k: int) -> None:
        """Report ``k`` completed steps if the time has come (cheap otherwise)."""
        if not self.enabled:
            return
        now = time.perf_counter()
        if now < self.next:
            return
        self.next = now + self.EVERY
        elapsed = now - self.start
        left = elapsed * (self.total - k) / k if k else float("nan")
        self._print(f"{self.label}: step {k} of {self.total} ({100 * k / self.total:.0f}%), "
                    f"{elapsed:.0f} s, about {left:.0f} s left")

    def _print(self, msg: str, final: bool = False) -> None:
        if self.tty:
            print(f"\r{msg:<78}", end="\n" if final else "", file=sys.stderr, flush=True)
        else:
            print(msg, file=sys.stderr, flush=True)
        self.shown = not final

    def close(self, completed: bool = True) -> None:
        """End the progress line: "done" after a complete run, just a newline otherwise."""
        if not (self.enabled and self.shown):
            return
        if completed:
            self._print(f"{self.label}: done in {time.perf_counter() - self.start:.1f} s",
                        final=True)
        elif self.tty:
            print(file=sys.stderr, flush=True)
        self.shown = False

