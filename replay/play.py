"""`opal replay play`: republish recorded messages with their original timing.

Also the record classification every replay command shares: a record is an opal message
(an opal kind's channel, msgpack, decodes as that kind), a well-formed `opal.invalid`
record (the recorder's copy of bad bus input: its key and payload), an undecodable record
on an opal channel name, or a foreign record (another tool's channel). Only the first two
are ever used; the others are counted and skipped.

`schedule` is the pure timing logic: records in, `(delay_s, key, payload)` out; `run`
waits and publishes, counts what no subscriber took, and publishes delivery markers behind the
messages that `Receipts` (fed by a second session) confirms. None of them knows about zenoh.
"""
from __future__ import annotations

import heapq
import itertools
import math
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import msgpack
from mcap.reader import NonSeekingReader, make_reader

from replay.reader import Record, deduplicated, iter_records, log_files
from schemas.codec import DecodeError, Envelope, decode_envelope, mark_replayed
from schemas.messages import MESSAGE_TYPES
from services.recorder.mcap_log import INVALID_TOPIC
from services.runtime.acl import allowed

OPAL, INVALID, UNDECODABLE, FOREIGN = "opal", "invalid", "undecodable", "foreign"
SKIP_LABELS = {INVALID: "opal.invalid records", UNDECODABLE: "undecodable records on opal channels",
               FOREIGN: "foreign records", "unroutable": "opal.invalid records without an opal/<ns>/... key",
               "window": "records outside --start/--end", "topics": "records of other topics",
               "unmarkable": "opal.invalid records (not into a live namespace: bad bytes cannot carry the replay mark)",
               "not-replayable": "model announcements and Handoffs (only the trainer announces models, only "
                                 "`opal swap` hands off: the bus refuses them from a replay)"}


class ReplayError(RuntimeError):
    """A replay command cannot do what was asked; the message says why (printed by `opal`)."""


@dataclass
class Classified:
    kind: str  # OPAL | INVALID | UNDECODABLE | FOREIGN
    record: Record
    envelope: Envelope | None = None  # OPAL
    key: str | None = None  # INVALID: the key the bad payload arrived on
    payload: bytes | None = None  # INVALID: the bad payload itself

    @property
    def message(self) -> Any:
        return self.envelope.message if self.envelope else None


def classify(record: Record) -> Classified:
    if record.message_encoding == "msgpack" and record.topic == INVALID_TOPIC:
        try:
            raw = msgpack.unpackb(record.data, raw=False)
        except Exception:  # msgpack raises several unrelated exception types
            return Classified(UNDECODABLE, record)
        if isinstance(raw, dict) and isinstance(raw.get("key"), str) and isinstance(raw.get("payload"), bytes):
            return Classified(INVALID, record, key=raw["key"], payload=raw["payload"])
        return Classified(UNDECODABLE, record)
    if record.message_encoding == "msgpack" and record.topic in MESSAGE_TYPES:
        try:
            envelope = decode_envelope(record.data)
        except DecodeError:
            return Classified(UNDECODABLE, record)
        if type(envelope.message).KIND != record.topic:
            return Classified(UNDECODABLE, record)
        return Classified(OPAL, record, envelope)
    return Classified(FOREIGN, record)


def merged_records(paths: list) -> Iterator[Record]:
    """Every record of every log (files and directories, as `replay.reader.log_files`),
    merged by log time across files; within a file in the reader's order (log time for a
    complete file, file order, which is arrival order, for a torn one)."""
    files = log_files(paths)
    return deduplicated(heapq.merge(*(iter_records([path]) for path in files), key=lambda r: r.log_time), files)


def classified(records: Iterable[Record], counts: Counter | None = None) -> Iterator[Classified]:
    """Only opal messages and well-formed invalid records; the rest is counted in `counts`."""
    for record in records:
        item = classify(record)
        if item.kind in (UNDECODABLE, FOREIGN):
            if counts is not None:
                counts[item.kind] += 1
            continue
        yield item


def renamespace(key: str, ns: str) -> str | None:
    """opal/<old>/rest -> opal/<ns>/rest; None for a key that is not of that shape."""
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != "opal" or not parts[1] or not all(parts[2:]):
        return None
    return "/".join(["opal", ns, *parts[2:]])


def schedule(records: Iterable[Record], ns: str, speed: float = 1.0, topics: Iterable[str] | None = None,
             start_s: float | None = None, end_s: float | None = None,
             published: Counter | None = None, skipped: Counter | None = None,
             mark: bool = False) -> Iterator[tuple[float, str, bytes]]:
    """(delay_s, key, payload) for each record to republish into `ns`, in the given order.

    `delay_s` is the wait after the previous published message: the log-time gap divided by
    `speed` (0 for the first one, and for every one when speed is infinite; never negative).
    `start_s`/`end_s` are seconds after the log start (the first record's log time), both
    inclusive; `topics` keeps only those channels (opal kinds or "opal.invalid").
    An opal message goes to `message.key(ns)` with its recorded bytes; an opal.invalid record
    to its recorded key with the namespace segment replaced. `published` counts per channel,
    `skipped` per reason (keys of SKIP_LABELS). `mark` (into a live namespace) sets each message's
    replay flag, so that services there record but do not answer it; opal.invalid records are then
    skipped (their bytes are no envelope to mark).
    """
    if not speed > 0:
        raise ValueError(f"speed must be positive, got {speed}")
    topics = None if topics is None else set(topics)
    published = Counter() if published is None else published
    skipped = Counter() if skipped is None else skipped
    origin = previous = None
    for record in records:
        if origin is None:
            origin = record.log_time
        offset_s = (record.log_time - origin) / 1e9
        if (start_s is not None and offset_s < start_s) or (end_s is not None and offset_s > end_s):
            skipped["window"] += 1
            continue
        if topics is not None and record.topic not in topics:
            skipped["topics"] += 1
            continue
        item = classify(record)
        if item.kind == OPAL:
            key, payload = item.message.key(ns), mark_replayed(record.data) if mark else record.data
        elif item.kind == INVALID and mark:
            skipped["unmarkable"] += 1
            continue
        elif item.kind == INVALID:
            key, payload = renamespace(item.key, ns), item.payload
            if key is None:
                skipped["unroutable"] += 1
                continue
        else:
            skipped[item.kind] += 1
            continue
        if not allowed("replay", "publish", ns, key, ns):  # what the router's ACL would drop unannounced
            skipped["not-replayable"] += 1
            continue
        if previous is None or math.isinf(speed):
            delay = 0.0
        else:
            delay = max(0, record.log_time - previous) / 1e9 / speed
        previous = record.log_time if previous is None else max(previous, record.log_time)
        yield delay, key, payload
        published[record.topic] += 1  # counted once the consumer is back for more: it was published


MARK_EVERY = 200  # messages between delivery markers: what a failed confirmation leaves uncounted at most


def marker_key(ns: str, nonce: str) -> str:
    """The key of one replay's delivery markers: a verbatim `@replay` chunk, so that no subscriber of
    `opal/<ns>/**` (the recorder, a counting bench) receives them; only the replay's second session."""
    return f"opal/{ns}/@replay/{nonce}"


class Receipts:
    """How many replayed messages are confirmed to have left the publishing session.

    A zenoh session that closes drops what its transmit queue still holds (seen: the last ~500 of
    2,391 messages when subscribers were slower than the replay; the router's BLOCK back-pressure
    keeps that queue full). A marker published after message n, on the same session, priority and
    congestion control, reaches the second session only after the router has routed messages 1..n
    into the subscribers' queues; once the last marker is back, closing loses nothing."""

    def __init__(self, clock: Callable[[], float] = time.monotonic):
        self.confirmed = 0
        self._clock = clock
        self._changed = threading.Condition()

    def on_marker(self, key: str, payload: bytes) -> None:
        try:
            n = int(payload)
        except ValueError:
            return  # not one of ours: never confirms anything
        with self._changed:
            if n > self.confirmed:
                self.confirmed = n
                self._changed.notify_all()

    def wait(self, n: int, idle_s: float) -> int:
        """Until `n` messages are confirmed, or none more was for `idle_s`; the count confirmed."""
        with self._changed:
            give_up = self._clock() + idle_s
            while self.confirmed < n:
                before = self.confirmed
                left = give_up - self._clock()
                if left <= 0:
                    break
                self._changed.wait(min(left, 0.5))
                if self.confirmed > before:
                    give_up = self._clock() + idle_s
            return self.confirmed


def run(plan: Iterable[tuple[float, str, bytes]], publish: Callable[[str, bytes], None],
        sleep: Callable[[float], None] = time.sleep, clock: Callable[[], float] = time.monotonic,
        subscribed: Callable[[str], bool] | None = None, wait_s: float = 0.0,
        undelivered: Counter | None = None, mark: Callable[[int], None] | None = None) -> int:
    """Publish each planned message once its delay has passed. Deadlines accumulate, so the
    schedule does not drift by the time publishing takes; a late message goes at once.

    `subscribed(key)` says whether a subscriber takes key now: the first message waits up to
    `wait_s` for one (a fresh session hears of the subscribers a moment after it opens, and
    publishes into the void until then); every message that no subscriber took is counted in
    `undelivered` by key. The schedule starts after that wait. `mark(n)` publishes a delivery
    marker after the n-th message: every MARK_EVERY messages and after the last."""
    count = 0
    plan = iter(plan)
    first = next(plan, None)
    if first is None:
        return 0
    if subscribed is not None:
        give_up = clock() + wait_s
        while not subscribed(first[1]) and clock() < give_up:
            sleep(0.01)
    due = clock()
    for delay, key, payload in itertools.chain([first], plan):
        due += delay
        wait = due - clock()
        if wait > 0:
            sleep(wait)
        if subscribed is not None and not subscribed(key) and undelivered is not None:
            undelivered[key] += 1
        publish(key, payload)
        count += 1
        if mark is not None and count % MARK_EVERY == 0:
            mark(count)
    if mark is not None and count % MARK_EVERY:
        mark(count)
    return count


def record_count_hint(paths: list) -> int | None:
    """Messages in the logs from their summaries (cheap); None when a file has none (torn, foreign)."""
    total = 0
    for path in log_files(paths):
        try:
            with open(path, "rb") as stream:
                summary = make_reader(stream).get_summary()
        except Exception:  # a torn or foreign file: no cheap count
            return None
        if summary is None or summary.statistics is None:
            return None
        total += summary.statistics.message_count
    return total


def log_metadata_records(paths: list) -> list[tuple[str, dict[str, str]]]:
    """Every distinct metadata record of the logs, in file order; torn and foreign files
    give what can be read of theirs."""
    found: list[tuple[str, dict[str, str]]] = []
    for path in log_files(paths):
        records = []
        try:
            with open(path, "rb") as stream:
                reader = make_reader(stream)
                if reader.get_summary() is not None:
                    records = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
                else:
                    raise ValueError("no summary")
        except Exception:  # a torn or foreign file: scan it from the start until it ends or tears
            try:
                with open(path, "rb") as stream:
                    for m in NonSeekingReader(stream).iter_metadata():
                        records.append((m.name, dict(m.metadata)))
            except Exception:
                pass
        for record in records:
            if record not in found:
                found.append(record)
    return found


def format_summary(published: Counter, skipped: Counter, ns: str, undelivered: Counter | None = None,
                   marked: bool = False, unconfirmed: int = 0, confirm_s: float = 0.0) -> str:
    lines = [f"published {sum(published.values())} messages into ns {ns}"
             + (", marked as replayed (its services record them and do not answer)" if marked else "")]
    lines += [f"  {kind:16s} {count}" for kind, count in sorted(published.items())]
    if undelivered:
        examples = ", ".join(key for key, _ in undelivered.most_common(3))
        lines.append(f"not delivered: {sum(undelivered.values())} of them had no subscriber when published (e.g. "
                     f"{examples})")
    if unconfirmed:
        lines.append(f"not confirmed: the last {unconfirmed} of them had not reached the router after {confirm_s:g} s "
                     f"without progress (they may be lost: the router is stalled, or refuses this replay's "
                     f"delivery markers)")
    lines += [f"skipped {count} {SKIP_LABELS.get(reason, reason)}" for reason, count in sorted(skipped.items())]
    return "\n".join(lines)
