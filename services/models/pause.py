"""A store's writes the disk refuses (full, read-only), reported once per pause: the label store's and
the model store's."""
from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable

log = logging.getLogger(__name__)


class WriteRefused(Exception):
    """A write the disk refused (the label store's, a model save); `first`: a pause to report
    (WritePause). Its text is what to report."""

    def __init__(self, error: str, first: bool):
        super().__init__(error)
        self.first = first


class WritePause:
    """A store's writes the disk refuses, seen as pauses: `refuse` makes the WriteRefused to raise,
    `first` only for the first refusal of a pause; the pause ends (one log line, `succeeded`) at
    the first write that succeeds QUIET_S after the last refusal, not at any success: a nearly
    full disk lets small writes through between refused ones, which would otherwise start a new
    pause, and a BusError, per dialog again."""

    QUIET_S = 5.0

    def __init__(self, what: str, consequence: str, clock: Callable[[], float] = time.monotonic):
        self.what, self.consequence, self.clock = what, consequence, clock
        self.paused: str | None = None  # why writes were refused, until the pause ends
        self.refused = 0  # writes refused in this pause
        self._last_refused = -math.inf

    def refuse(self, exc: Exception) -> WriteRefused:
        first = self.paused is None
        self.paused, self.refused, self._last_refused = str(exc), self.refused + 1, self.clock()
        return WriteRefused(f"{self.what} paused: {exc}; {self.consequence}", first)

    def succeeded(self) -> None:
        if self.paused is not None and self.clock() - self._last_refused >= self.QUIET_S:
            log.warning("%s: writes succeed again (%d refused: %s)", self.what, self.refused, self.paused)
            self.paused, self.refused = None, 0
