"""Progress of a long phase: a tqdm bar on a terminal; elsewhere (a pipe, a log file, CI) one line
when the phase ends, so piped output is not flooded with carriage-return frames. A phase that runs
longer than a minute also says how far it got once a minute, so a log never falls silent for long."""
from __future__ import annotations

import sys
import time
from collections.abc import Iterable

from tqdm import tqdm

HEARTBEAT_S = 60.0


class _Line:
    """tqdm's counting interface, printing `desc: N unit in T s` at close."""

    def __init__(self, iterable: Iterable | None, total: int | None, desc: str, unit: str, file, disable: bool):
        self.iterable, self.total, self.desc, self.unit = iterable, total, desc.strip(), unit
        self.file, self.disable = file, disable
        self.n, self.started, self.closed = 0, time.monotonic(), False
        self.said = self.started

    def __iter__(self):
        for item in self.iterable:
            yield item
            self.update(1)
        self.close()

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.monotonic()
        if not self.disable and now - self.said >= HEARTBEAT_S:
            self.said = now
            of = f"/{self.total}" if self.total else ""
            print(f"{self.desc}: {self.n}{of} {self.unit} after {now - self.started:.0f} s", file=self.file,
                  flush=True)

    def set_postfix_str(self, text: str) -> None:
        """A bar's live note; the closing line has no place for it."""

    def close(self) -> None:
        if self.closed or self.disable:
            return
        self.closed = True
        print(f"{self.desc}: {self.n} {self.unit} in {time.monotonic() - self.started:.1f} s", file=self.file,
              flush=True)

    def __enter__(self):
        return self

    def __exit__(self, kind, *_) -> None:
        if kind is None:  # an interrupted phase has no total to report
            self.close()


def progress_bar(iterable: Iterable | None = None, *, desc: str, unit: str = "it", total: int | None = None,
                 file=None, disable: bool = False, position: int | None = None):
    """A progress bar for one phase on stderr (or file): tqdm on a terminal, one line otherwise."""
    file = file or sys.stderr
    if file.isatty():
        return tqdm(iterable, total=total, desc=desc, unit=unit, file=file, disable=disable, position=position)
    return _Line(iterable, total, desc, unit, file, disable)
