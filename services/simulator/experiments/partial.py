"""What an experiment over the services finished, kept for when it gives up.

A service (most often the trainer) that stops answering within the client's trainer timeout ends
an experiment with a DialogTimeout. Each experiment records every batch it starts in a Ledger:
which of the batch's dialogs ended (their outcomes stand), whose labels no trainer stored, and
whether the trainer answered the batch's barrier. When one part gives up, the others start no new
dialog or barrier, and GaveUp carries the ledger, from which results.json says exactly what
finished.
"""
from __future__ import annotations

import json
import sys
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services.runtime.client import NotCommitted


class Abandoned(Exception):
    """Another part of the experiment gave up: this one starts nothing new."""


class GaveUp(RuntimeError):
    """The experiment gave up on `cause` (a service stopped answering in time); `ledger`: what
    finished; `results`: the experiment's results of the parts that were over, where it keeps them."""

    def __init__(self, cause: BaseException, ledger: Ledger, results: dict | None = None):
        super().__init__(str(cause).splitlines()[0] if str(cause) else type(cause).__name__)
        self.cause, self.ledger, self.results = cause, ledger, results


def gives_up(exc: BaseException) -> bool:
    """A failure the experiment gives up on, keeping what finished: a service not answering in time."""
    return isinstance(exc, TimeoutError)


@dataclass
class Batch:
    """One batch of dialogs: `labels` say whose (e.g. {"policy": "learned", "seed": 0}); `ended`
    holds each ended dialog's result by its index in the batch; `trained` is None while no barrier
    was asked for it, False while the trainer has not answered it, True once it has."""

    labels: dict[str, Any]
    phase: str
    number: int
    size: int
    ended: dict[int, Any] = field(default_factory=dict)
    unstored: list[str] = field(default_factory=list)  # sessions that ended but whose labels no trainer stored
    trained: bool | None = None

    @property
    def finished(self) -> bool:
        return len(self.ended) == self.size

    def results(self) -> list:
        """The ended dialogs' results in the batch's order."""
        return [self.ended[i] for i in sorted(self.ended)]

    def record(self) -> dict:
        row = {**self.labels, "phase": self.phase, "batch": self.number, "batch_size": self.size,
               "dialogs": len(self.ended), "ended": sorted(self.ended)}
        if self.trained is not None:
            row["trained"] = self.trained
        return row


class Ledger:
    def __init__(self):
        self._lock = threading.Lock()
        self.batches: list[Batch] = []
        self.failure: BaseException | None = None  # the first failure the experiment gives up on
        self.interrupted = False  # Ctrl-C: nothing new starts, and the interruption goes on once the rest is over

    def batch(self, labels: dict[str, Any], phase: str, number: int, size: int) -> Batch:
        self.check()
        batch = Batch(dict(labels), phase, number, size)
        with self._lock:
            self.batches.append(batch)
        return batch

    def check(self) -> None:
        if self.failure is not None or self.interrupted:
            raise Abandoned()

    def _each(self, count: int, work: Callable[[int], None], workers: int) -> None:
        """work(i) for i in range(count), `workers` at once (work catches its own failures)."""
        pool = ThreadPoolExecutor(max(1, workers))
        try:
            for future in [pool.submit(work, i) for i in range(count)]:
                future.result()
        except BaseException:  # interrupted while waiting
            self.interrupted = True
            raise
        finally:
            pool.shutdown(wait=True, cancel_futures=True)

    def fail(self, exc: BaseException) -> None:
        """Note a failure; the first one the experiment gives up on stops every part at its next step."""
        with self._lock:
            if self.failure is None and gives_up(exc):
                self.failure = exc

    def wait(self, ask: Callable[[], Any]) -> Any:
        """`ask()` a service (a reset, a barrier) unless the experiment gave up; its failure is noted."""
        self.check()
        try:
            return ask()
        except BaseException as exc:
            self.fail(exc)
            raise

    def barrier(self, batch: Batch, ask: Callable[[], Any]) -> Any:
        """`ask()` the trainer to learn from the batch (its barrier) and note that it answered."""
        self.check()
        batch.trained = False
        answer = self.wait(ask)
        batch.trained = True
        return answer

    def run(self, batch: Batch, one: Callable[[int], Any], concurrency: int,
            unstored: Callable[[int, Any], Any] = lambda i, outcome: outcome) -> list:
        """one(i) for each of the batch's dialogs, `concurrency` at once; each result kept as it ends.
        A dialog whose labels were not stored (NotCommitted) ended: `unstored(i, its outcome)` is kept
        as its result. Raises the first failure once every started dialog is over."""
        failures: list[BaseException] = []

        def dialog(i: int) -> None:
            try:
                self.check()
                batch.ended[i] = one(i)
            except NotCommitted as exc:
                batch.ended[i] = unstored(i, exc.outcome)
                with self._lock:
                    batch.unstored.append(exc.outcome.state.session)
                self.fail(exc)
                failures.append(exc)
            except BaseException as exc:
                self.fail(exc)
                failures.append(exc)
        self._each(batch.size, dialog, concurrency)
        if failures:
            raise next((f for f in failures if not isinstance(f, Abandoned)), failures[0])
        return batch.results()

    def join(self, jobs: list[Callable[[], Any]]) -> list:
        """Run the jobs side by side; their results, or GaveUp once all are over when one gave up
        (other failures are raised as they are)."""
        results: list = [None] * len(jobs)
        failures: list[BaseException] = []

        def job(n: int) -> None:
            try:
                results[n] = jobs[n]()
            except BaseException as exc:
                self.fail(exc)
                failures.append(exc)
        self._each(len(jobs), job, len(jobs))
        self.raise_failure(failures)
        return results

    def raise_failure(self, failures: list[BaseException]) -> None:
        real = [f for f in failures if not isinstance(f, Abandoned)]
        if self.failure is not None:
            raise GaveUp(self.failure, self) from self.failure
        if real:
            raise real[0]

    def finished(self, phase: str | None = None, **labels) -> list[Batch]:
        """The batches whose every dialog ended (of `phase`, with these labels), in the order they started."""
        return [b for b in self.batches if b.finished and (phase is None or b.phase == phase)
                and all(b.labels.get(k) == v for k, v in labels.items())]

    def progress(self) -> list[dict]:
        """results.json's "progress": every batch started, which dialogs ended, whether it was trained."""
        return [b.record() for b in self.batches]

    def unstored(self) -> list[str]:
        return sorted(session for b in self.batches for session in b.unstored)

    def summary(self, label: Callable[[dict], str]) -> list[str]:
        """One line per part (`label` names it from a batch's labels): per phase, the batches that
        finished, and the dialogs that ended in one that did not."""
        parts: dict[str, dict[str, list[Batch]]] = {}
        for b in self.batches:
            parts.setdefault(label(b.labels), {}).setdefault(b.phase, []).append(b)
        lines = []
        for name, phases in parts.items():
            said = []
            for phase, batches in phases.items():
                done = [b for b in batches if b.finished]
                text = f"{phase} {len(done)} batch{'es' if len(done) != 1 else ''}"
                unfinished = [b for b in batches if not b.finished]
                if unfinished:
                    text += f" + {sum(len(b.ended) for b in unfinished)} of {sum(b.size for b in unfinished)} " \
                            f"dialogs of the next"
                if any(b.trained is False for b in batches):
                    text += " (the last not trained)"
                unstored = sum(len(b.unstored) for b in batches)
                if unstored:
                    text += f" (labels of {unstored} dialog{'s' if unstored != 1 else ''} not stored)"
                said.append(text)
            lines.append(f"{name}: {', '.join(said)}")
        return lines


def partial_fields(exc: GaveUp) -> dict:
    """The fields every incomplete results.json has besides the experiment's own."""
    return {"complete": False, "gave_up": str(exc), "progress": exc.ledger.progress(),
            "unstored_label_sessions": exc.ledger.unstored()}


def write_results(experiment: str, document: dict, run_dir, bus: bool, json_path, gave_up: GaveUp | None) -> int:
    """Write the results to `--json` and, over the bus, to <run dir>/results.json; for a run that
    gave up, say so in one line. The exit code: 1 when it gave up."""
    targets = ([Path(run_dir) / "results.json"] if bus else []) + ([json_path] if json_path else [])
    for target in targets:
        Path(target).parent.mkdir(parents=True, exist_ok=True)
        Path(target).write_text(json.dumps(document, indent=2, default=list))
    if gave_up is None:
        return 0
    where = f"{targets[-1]} has the batches that finished, marked incomplete" if targets else "nothing written"
    print(f"opal experiment {experiment}: gave up ({gave_up}); {where}", file=sys.stderr)
    return 1
