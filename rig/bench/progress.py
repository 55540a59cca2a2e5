"""Status lines of the benchmark on stderr."""

from __future__ import annotations

import sys
import time


class Progress:
    """Status lines on stderr: a live line with a bar on a terminal, else a line now and then."""

    def __init__(self, stream=None, quiet: bool = False, prefix: str = ""):
        self.stream = stream or sys.stderr
        self.prefix = prefix
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.quiet = quiet
        self.phase = ""
        self._last = 0.0
        self._t0 = time.monotonic()

    def _w(self, text: str) -> None:
        if not self.quiet:
            self.stream.write(text)
            self.stream.flush()

    def start(self, phase: str) -> None:
        self.phase = self.prefix + phase
        phase = self.phase
        self._last = self._t0 = time.monotonic()
        self._w(f"\r\x1b[K{phase} ..." if self.tty else f"bench: {phase} ...\n")

    def update(self, what: str, force: bool = False) -> None:
        now = time.monotonic()
        if self.tty:
            if force or now - self._last >= 0.1:
                self._last = now
                self._w(f"\r\x1b[K{self.phase} {what}")
        elif force or now - self._last >= 30.0:
            self._last = now
            self._w(f"bench: {self.phase}: {what}\n")

    def bar(self, done_s: float, total_s: float, what: str = "") -> None:
        """A progress bar of ``done_s`` of ``total_s`` seconds, then ``what``."""
        frac = 0.0 if total_s <= 0 else min(1.0, max(0.0, done_s / total_s))
        n = int(round(20 * frac))
        self.update(f"[{'#' * n}{'-' * (20 - n)}] {done_s:5.0f}/{total_s:g} s  {what}")

    def done(self, what: str) -> None:
        self._w(f"\r\x1b[K{self.phase}: {what}\n" if self.tty else f"bench: {self.phase}: {what}\n")
