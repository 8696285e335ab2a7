"""Reliability under faults (a benchmark, not a test): every service is its own OS process
over Zenoh on loopback, started by the supervisor as `opal up` would.

1. kill -9 of each service in turn (recorder, nlu, grounding, selection, policy, trainer)
   while simulated dialogs run continuously on a few threads (agent "inquisitive-rel",
   `run_dialog` with a short turn timeout and enough retries to outlast a restart):
     restart_s       SIGKILL -> a new instance of the service is live (liveliness),
     dialogs_failed  dialogs whose `run_dialog` raised,
     labels_lost     label ids expected from every completed dialog's Outcome
                     (`labels_from_dialog` of each `outcome.state`) that are not in
                     <run_dir>/labels.sqlite once the trainer has stored everything.
   Target: 0 failed dialogs and 0 lost labels.
2. the recorder SIGKILLed while Labels with unique ids are published at a steady rate on
   opal/<ns>/bench/recorder; publishing goes on until a new recorder is live. Counts how
   many of the ids are in the run's MCAP files (the killed writer's torn file and the
   recorder-backup's files included, read as `opal replay` reads them: deduplicated), and
   ids read more than once. `--no-recorder-backup` runs without the backup (the figure
   before it: the restart gap and the killed writer's unflushed chunk are lost).
3. malformed messages (default 10,000 per key: random bytes, valid msgpack of wrong shapes,
   valid envelopes of the wrong message type) on every subscribed key; then crashes
   (target 0), BusErrors received on opal/<ns>/errors, the services' error counters from
   their health queryables, and whether a normal dialog still completes.

Progress goes to stderr; the result is printed as a table and one JSON line (`--json`:
only the JSON).

  python bench/reliability.py [--dialogs 8] [--json]
  python bench/reliability.py --only-recorder [--no-recorder-backup]   # phase 2 alone (~30 s)
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import shutil
import signal
import sqlite3
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import msgpack
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from schemas.codec import DecodeError, decode, encode  # noqa: E402
from schemas.messages import (BusError, Candidates, DialogState, Grounding, Handoff, Label,  # noqa: E402
                              ModelVersion, Outcome, Query, SystemAct, TrainBarrier, Understanding, UserTurn)
from services.runtime.acl import IDENTITIES, allowed  # noqa: E402
from services.runtime.deployment import deployment  # noqa: E402
from services.runtime.launch import free_port, live_services, running_supervisor, wait_live  # noqa: E402
from services.runtime.registry import SERVICES  # noqa: E402
from services.runtime.settings import Settings  # noqa: E402
from services.skills.objects.labels import labels_from_dialog  # noqa: E402

AGENT = "inquisitive-rel"
KILL_ORDER = ("recorder", "nlu", "grounding", "selection", "policy", "trainer")
RECORDER_TOPIC_ID = "rec-"  # label ids of the recorder probe


def progress(message: str) -> None:
    print(f"[reliability {time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


# -- the deployment, seen from outside -----------------------------------------------

def health(bus, ns: str, service: str, instance: str) -> dict | None:
    try:
        replies = bus.query(f"opal/{ns}/health/{service}/{instance}", timeout=2.0)
    except Exception:
        return None
    for _, payload in replies:
        try:
            return msgpack.unpackb(payload)
        except Exception:
            continue
    return None


def instances(bus, ns: str) -> dict[str, dict]:
    """service -> {"instance", "pid", "health"} of the live instance (the first, if several)."""
    found = {}
    for service, names in live_services(bus, ns).items():
        for instance in names:
            info = health(bus, ns, service, instance)
            if info is not None:
                found[service] = {"instance": instance, "pid": info.get("pid"), "health": info}
                break
    return found


def registry_children(ns: str) -> dict:
    state = running_supervisor(ns) or {}
    return state.get("children", {})


def wait_new_instance(bus, ns: str, service: str, old_instance: str, since: float, timeout: float = 90.0) -> dict:
    """Poll liveliness until the old token is gone and a new instance of `service` is live."""
    gone_at = None
    deadline = since + timeout
    while time.monotonic() < deadline:
        current = live_services(bus, ns).get(service, [])
        now = time.monotonic()
        if gone_at is None and old_instance not in current:
            gone_at = now
        fresh = [i for i in current if i != old_instance]
        if fresh:
            return {"instance": fresh[0], "restart_s": now - since,
                    "token_gone_s": (gone_at if gone_at is not None else now) - since}
        time.sleep(0.05)
    raise TimeoutError(f"{service}: no new instance live within {timeout:.0f}s of SIGKILL")


def kill(pid: int) -> None:
    os.kill(pid, signal.SIGKILL)


# -- dialogs -------------------------------------------------------------------------

class DialogLoad:
    """`threads` simulated users running dialogs back to back until stopped."""

    def __init__(self, client, user, plans, tag: str, threads: int, turn_timeout: float, retries: int):
        self.client, self.user, self.plans, self.tag = client, user, plans, tag
        self.turn_timeout, self.retries = turn_timeout, retries
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.outcomes: list[Outcome] = []
        self.failed = 0
        self.failures: list[str] = []
        self.threads = [threading.Thread(target=self._loop, args=(i, threads), daemon=True, name=f"{tag}-{i}")
                        for i in range(threads)]

    def start(self) -> "DialogLoad":
        for thread in self.threads:
            thread.start()
        return self

    @property
    def completed(self) -> int:
        with self.lock:
            return len(self.outcomes)

    def _loop(self, index: int, threads: int) -> None:
        from services.simulator.experiments.oal_rounds import run_dialog
        n = 0
        while not self.stop.is_set():
            plan = self.plans[(index + n * threads) % len(self.plans)]
            session = f"{self.tag}-t{index}-{n}"
            n += 1
            try:
                outcome = run_dialog(self.client, self.user, AGENT, plan, session, training=True,
                                     turn_timeout=self.turn_timeout, retries=self.retries)
            except Exception as exc:  # run_dialog raised: the dialog failed
                with self.lock:
                    self.failed += 1
                    self.failures.append(f"{session}: {type(exc).__name__}: {exc}")
                continue
            with self.lock:
                self.outcomes.append(outcome)

    def finish(self, timeout: float = 120.0) -> None:
        self.stop.set()
        deadline = time.monotonic() + timeout
        for thread in self.threads:
            thread.join(timeout=max(0.1, deadline - time.monotonic()))


def expected_labels(outcomes: list[Outcome]) -> list[Label]:
    return [label for outcome in outcomes for label in labels_from_dialog(outcome.state)]


def stored_labels(path: Path, agent: str) -> set[str]:
    """The label ids of `agent` in the store (opened read-only)."""
    if not path.exists():
        return set()
    db = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=10)
    try:
        return {r[0] for r in db.execute("SELECT label_id FROM labels WHERE agent = ?", (agent,))}
    finally:
        db.close()


def poll_labels(path: Path, expected: list[Label], timeout: float, trainer_idle, quiet_s: float = 3.0
                ) -> set[str]:
    """Until every expected label is stored, or the trainer is idle and the store stopped growing
    for quiet_s (or timeout)."""
    want = {label.label_id for label in expected}
    deadline = time.monotonic() + timeout
    last, last_change = -1, time.monotonic()
    while True:
        try:
            ids = stored_labels(path, AGENT)
        except sqlite3.Error as exc:
            progress(f"label store not readable yet ({exc})")
            ids = set()
        if want <= ids:
            return ids
        if len(ids) != last:
            last, last_change = len(ids), time.monotonic()
        now = time.monotonic()
        if (now - last_change >= quiet_s and trainer_idle()) or now > deadline:
            return ids
        time.sleep(0.5)


def kill_phase(bus, ns: str, service: str, client, user, plans, args) -> dict:
    before = instances(bus, ns)[service]
    registry_pid = registry_children(ns).get(service, {}).get("pid")
    pid = before["pid"]
    if registry_pid is not None and registry_pid != pid:
        progress(f"  note: {service} registry pid {registry_pid} != health pid {pid}; killing the health pid")
    load = DialogLoad(client, user, plans, f"k{service}", args.threads, args.turn_timeout, args.retries).start()
    time.sleep(args.warmup_s)  # under load before the kill
    started_before_kill = load.completed
    progress(f"  SIGKILL {service} pid {pid} ({before['instance']}) after {started_before_kill} dialogs")
    t_kill = time.monotonic()
    kill(pid)
    back = wait_new_instance(bus, ns, service, before["instance"], t_kill)
    progress(f"  {service} back as {back['instance']} after {back['restart_s']:.2f}s; letting dialogs run on")
    # keep the load on a while after the restart, and until enough dialogs completed
    deadline = time.monotonic() + 120
    resumed = time.monotonic()
    while time.monotonic() < deadline and (load.completed < args.dialogs or time.monotonic() - resumed < args.after_s):
        time.sleep(0.1)
    load.finish()
    after = instances(bus, ns).get(service, {})
    progress(f"  {service}: {load.completed} dialogs completed, {load.failed} failed")
    return {"service": service, "restart_s": back["restart_s"], "token_gone_s": back["token_gone_s"],
            "old_pid": pid, "new_pid": after.get("pid"), "dialogs": load.completed, "dialogs_failed": load.failed,
            "failures": load.failures[:5], "outcomes": list(load.outcomes)}


# -- 2. the recorder -----------------------------------------------------------------

def recorder_phase(bus, ns: str, rate: float, kill_after_s: float, tail_s: float, probe_bus) -> dict:
    """probe_bus publishes the probes (the `bench` identity: bench/** only)."""
    before = instances(bus, ns)["recorder"]
    key = f"opal/{ns}/bench/recorder"
    published: list[tuple[str, float]] = []
    t_kill = t_live = None
    period = 1.0 / rate
    start = time.monotonic()
    killed = threading.Event()
    back: dict = {}

    def watch():  # liveliness polling on its own thread, so publishing keeps a steady rate
        nonlocal t_live
        killed.wait()
        back.update(wait_new_instance(bus, ns, "recorder", before["instance"], t_kill))
        t_live = t_kill + back["restart_s"]
    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    i = 0
    while True:
        now = time.monotonic()
        if t_kill is None and now - start >= kill_after_s:
            progress(f"  SIGKILL recorder pid {before['pid']} after {len(published)} messages")
            t_kill = time.monotonic()
            kill(before["pid"])
            killed.set()
        if t_live is not None and now - t_live >= tail_s:
            break
        if now - start > 120:
            raise TimeoutError("the recorder did not come back within 120 s")
        label_id = f"{RECORDER_TOPIC_ID}{i:06d}"
        message = Label(label_id=label_id, agent="bench-recorder", predicate="probe", object_id=i % 1000,
                        value=bool(i % 2), session="bench-recorder", turn=i)
        probe_bus.publish(key, encode(message))
        published.append((label_id, time.monotonic()))
        i += 1
        target = start + i * period
        delay = target - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    watcher.join(timeout=5)
    progress(f"  recorder back after {back['restart_s']:.2f}s; published {len(published)}")
    return {"published_ids": published, "t_kill": t_kill, "t_live": t_live, "restart_s": back["restart_s"],
            "rate": rate, "backup": "recorder-backup" in instances(bus, ns)}


def recorded_probe_ids(run_dir: Path) -> Counter[str]:
    from replay.reader import iter_records
    found: Counter[str] = Counter()
    for record in iter_records([run_dir], topics=["Label"]):
        try:
            message = decode(record.data)
        except DecodeError:
            continue
        if isinstance(message, Label) and message.label_id.startswith(RECORDER_TOPIC_ID):
            found[message.label_id] += 1
    return found


def recorder_summary(phase: dict, recovered_ids: Counter[str]) -> dict:
    published = phase["published_ids"]
    t_kill, t_live = phase["t_kill"], phase["t_live"]
    lost = [(label_id, t) for label_id, t in published if label_id not in recovered_ids]
    before = [t for _, t in lost if t < t_kill]
    down = [t for _, t in lost if t_kill <= t < t_live]
    after = [t for _, t in lost if t >= t_live]
    down_published = sum(1 for _, t in published if t_kill <= t < t_live)
    return {"published": len(published), "recovered": len(published) - len(lost),
            "lost_while_down_or_unflushed": len(lost),
            "lost_unflushed_before_kill": len(before),
            "unflushed_window_s": round(t_kill - min(before), 3) if before else 0.0,
            "published_while_down": down_published, "lost_while_down": len(down),
            "lost_after_restart": len(after), "restart_s": round(phase["restart_s"], 3),
            "rate_per_s": phase["rate"], "read_twice": sum(1 for n in recovered_ids.values() if n > 1),
            "backup": phase["backup"]}


# -- 3. malformed messages -----------------------------------------------------------

def sample_messages() -> dict[str, object]:
    state = DialogState(session="x", agent="bench-malformed", round=1, training=True, test_objects=[1, 2, 3, 4],
                        train_objects=[5, 6, 7, 8, 9, 10, 11, 12], description=["red"],
                        asked=[Query("label", "red", True, object_id=5, label=True)])
    samples = [UserTurn(state=state, text="the red mug"),
               Understanding(state=state, intent="describe", predicates=["red"]),
               Grounding(state=state, intent="describe", scores=[0.0] * 4, guess=1, predicates=[]),
               Candidates(state=state, guess=1, scores=[0.0] * 4, queries=[]),
               SystemAct(state=state, act="guess", text="is it 1?", guess=1),
               Outcome(state=state, target=1, guess=1, success=True),
               Label(label_id="bench-malformed/0/red/5", agent="bench-malformed", predicate="red", object_id=5,
                     value=True, session="x", turn=0),
               ModelVersion(name="bench-malformed.classifiers", version=10**9, content_hash="0", path="/nonexistent"),
               TrainBarrier(agent="bench-malformed", batch="b", sessions=["x"]),
               Handoff(service="nobody", old_instance="a", new_instance="b", at_ns=0),
               BusError(service="bench", instance="x", source_key="x", error="x", count=1)]
    return {type(m).KIND: m for m in samples}


def malformed_keys(ns: str) -> dict[str, tuple[str, list[str]]]:
    """key -> (the message kind it carries, the services that must reject what is not)."""
    d = f"opal/{ns}/dialog/x"
    return {f"{d}/user": ("UserTurn", ["nlu"]), f"{d}/nlu": ("Understanding", ["grounding", "trainer"]),
            f"{d}/grounding": ("Grounding", ["selection"]), f"{d}/candidates": ("Candidates", ["policy"]),
            f"{d}/outcome": ("Outcome", ["trainer"]), f"opal/{ns}/labels": ("Label", ["trainer"]),
            f"opal/{ns}/models/x.classifiers": ("ModelVersion", ["grounding"]),
            f"opal/{ns}/trainer/barrier": ("TrainBarrier", ["trainer"])}


def wrong_shapes(kind: str, sample) -> list[bytes]:
    """Valid msgpack that is not a valid `kind` message (each one checked by the caller)."""
    body = dataclasses.asdict(sample)
    first = next(iter(body))
    env = {"type": kind, "v": type(sample).VERSION, "ts": time.time_ns(), "body": body}

    def pack(value) -> bytes:
        return msgpack.packb(value, use_bin_type=True)

    def with_body(**changes):
        return pack({**env, "body": {**body, **changes}})
    nested = body.get("state")
    shapes = [pack(None), pack(42), pack("UserTurn"), pack([kind, 1, 0, body]), pack(b"\x00" * 16),
              pack({}), pack({"type": kind}), pack({**env, "type": "NoSuchKind"}), pack({**env, "type": 7}),
              pack({**env, "v": 2}), pack({**env, "v": True}), pack({**env, "ts": "now"}), pack({**env, "ts": 1.5}),
              pack({**env, "src": 12}), pack({**env, "src": "x" * 300}), pack({**env, "extra": 1}),
              pack({**env, "body": [1, 2, 3]}), pack({**env, "body": None}),
              pack({**env, "body": {k: v for k, v in body.items() if k != first}}),
              with_body(**{first: 12345}), with_body(bogus=1), with_body(**{first: [[[[[[[[[[[]]]]]]]]]]]}),
              with_body(**{first: "x" * 70000}), pack({1: 2, "type": kind}),
              pack({**env, "body": {**body, **{first: {"a": [1.5] * 200}}}})]
    if isinstance(nested, dict):  # dialog messages: bad fields inside the state
        shapes += [with_body(state={**nested, "test_objects": ["one"]}),
                   with_body(state={**nested, "turn": 2**64 - 1}),
                   with_body(state={**nested, "seed": float("nan")}),
                   with_body(state={**nested, "session": None}),
                   with_body(state={**nested, "asked": [{"kind": "label"}]}),
                   with_body(state={**nested, "pending": 5}),
                   with_body(state={**nested, "train_objects": [5, 6, True]}),
                   with_body(state={k: v for k, v in nested.items() if k != "agent"})]
    else:
        fields = list(body)
        shapes += [with_body(**{f: None}) for f in fields if body[f] is not None][:3]
        shapes += [with_body(**{f: [[f]]}) for f in fields][:3]
    return shapes


def malformed_payloads(kind: str, count: int, samples: dict, rng: np.random.Generator) -> list[bytes]:
    shapes = wrong_shapes(kind, samples[kind])
    others = [encode(m) for k, m in samples.items() if k != kind]
    payloads = []
    for i in range(count):
        family = i % 3
        if family == 0:  # random bytes
            payloads.append(rng.bytes(int(rng.integers(0, 300))))
        elif family == 1:  # valid msgpack of the wrong shape
            payloads.append(shapes[(i // 3) % len(shapes)])
        else:  # a valid envelope of the wrong message type
            payloads.append(others[(i // 3) % len(others)])
    return payloads


def accepted_as(kind: str, payload: bytes) -> bool:
    try:
        return type(decode(payload)).KIND == kind
    except DecodeError:
        return False


def error_counters(bus, ns: str) -> dict[str, dict]:
    return {s: {"errors": i["health"].get("errors", 0), "inbox": i["health"].get("inbox", 0), "pid": i["pid"],
                "instance": i["instance"]} for s, i in instances(bus, ns).items()}


def malformed_payloads_per_key(keys: dict[str, tuple[str, list[str]]], per_key: int) -> dict[str, list[bytes]]:
    """`per_key` malformed payloads for each key, none of which decodes as the key's kind."""
    samples = sample_messages()
    rng = np.random.default_rng(1234)
    progress(f"  generating {per_key} malformed payloads for each of {len(keys)} keys")
    payloads = {key: malformed_payloads(kind, per_key, samples, rng) for key, (kind, _) in keys.items()}
    accepted = {key: sum(accepted_as(kind, p) for p in payloads[key]) for key, (kind, _) in keys.items()}
    if any(accepted.values()):
        raise RuntimeError(f"bench bug: some malformed payloads decode as the right type: {accepted}")
    return payloads


def wait_until_settled(bus, ns: str, received: list[bytes], drain_timeout: float) -> None:
    """Until the services' error counters and the BusErrors received stop increasing, their inboxes
    empty, for 3 s (or `drain_timeout`)."""
    stable_since, last = None, None
    deadline = time.monotonic() + drain_timeout
    while time.monotonic() < deadline:
        time.sleep(0.5)
        counters = error_counters(bus, ns)
        snapshot = (tuple(sorted((s, c["errors"]) for s, c in counters.items())), len(received))
        idle = all(c["inbox"] == 0 for c in counters.values())
        if snapshot == last and idle:
            if stable_since is None:
                stable_since = time.monotonic()
            elif time.monotonic() - stable_since >= 3.0:
                break
        else:
            stable_since = None
        last = snapshot


def bus_errors_by_service_and_key(received: list[bytes], keys) -> tuple[Counter, Counter, int]:
    """The BusErrors received about the malformed keys, per service and per key; and how many other messages."""
    per_service: Counter = Counter()
    per_key_errors: Counter = Counter()
    other = 0
    for payload in received:
        try:
            error = decode(payload)
        except DecodeError:
            other += 1
            continue
        if isinstance(error, BusError) and error.source_key in keys:
            per_service[error.service] += 1
            per_key_errors[error.source_key] += 1
        else:
            other += 1
    return per_service, per_key_errors, other


def error_counter_deltas(before: dict, after: dict) -> dict[str, int | None]:
    """Each service's health error counter's growth (a restarted one's: since its start; None: not live)."""
    counter_delta = {}
    for service in SERVICES:
        if service in after and service in before and after[service]["instance"] == before[service]["instance"]:
            counter_delta[service] = after[service]["errors"] - before[service]["errors"]
        elif service in after:
            counter_delta[service] = after[service]["errors"]  # restarted: counts since its start
        else:
            counter_delta[service] = None
    return counter_delta


def dialog_after_flood(client, user, plans) -> dict:
    progress("  a normal dialog after the flood")
    from services.simulator.experiments.oal_rounds import run_dialog
    try:
        outcome = run_dialog(client, user, AGENT, plans[0], "after-malformed", training=True,
                             turn_timeout=10.0, retries=3)
        return {"completed": True, "turns": outcome.state.turn + 1, "questions": len(outcome.state.asked)}
    except Exception as exc:
        return {"completed": False, "error": f"{type(exc).__name__}: {exc}"}


def malformed_phase(bus, ns: str, per_key: int, client, user, plans, args, bus_as) -> dict:
    """bus_as(identity): a bus of that identity. Each key's junk comes from the identity the
    deployment's access-control list lets publish there (anyone else is refused by the router)."""
    keys = malformed_keys(ns)
    publishers = {key: bus_as(next(i for i in IDENTITIES if allowed(i, "publish", ns, key, ns))) for key in keys}
    payloads = malformed_payloads_per_key(keys, per_key)

    before = error_counters(bus, ns)
    restarts_before = {s: c.get("restarts", 0) for s, c in registry_children(ns).items()}
    received: list[bytes] = []
    undeclare = bus.subscribe(f"opal/{ns}/errors", lambda key, payload: received.append(payload))
    time.sleep(0.5)  # the subscription reaches the router
    progress(f"  publishing {per_key * len(keys)} malformed messages (BLOCK congestion control)")
    t0 = time.monotonic()
    for index in range(per_key):  # interleaved over the keys, as a noisy bus would
        for key in keys:
            publishers[key].publish(key, payloads[key][index], reliable=True)
    publish_s = time.monotonic() - t0
    progress(f"  published in {publish_s:.1f}s; waiting until the error counters stop increasing")
    expected = per_key * sum(len(services) for _, services in keys.values())
    wait_until_settled(bus, ns, received, args.drain_timeout)
    drain_s = time.monotonic() - t0
    undeclare()

    after = error_counters(bus, ns)
    restarts_after = {s: c.get("restarts", 0) for s, c in registry_children(ns).items()}
    crashed = sorted(s for s in SERVICES if s not in after or s not in before or after[s]["pid"] != before[s]["pid"]
                     or restarts_after.get(s, 0) != restarts_before.get(s, 0))
    per_service, per_key_errors, other = bus_errors_by_service_and_key(received, keys)
    expected_per_service: Counter = Counter()
    for _, services in keys.values():
        for service in services:
            expected_per_service[service] += per_key
    counter_delta = error_counter_deltas(before, after)
    dialog_after = dialog_after_flood(client, user, plans)
    return {"per_key": per_key, "keys": len(keys), "published": per_key * len(keys),
            "publish_s": round(publish_s, 2), "settle_s": round(drain_s, 2), "crashes": len(crashed),
            "crashed": crashed, "bus_errors_received": sum(per_service.values()), "bus_errors_expected": expected,
            "bus_errors_other": other, "bus_errors_by_service": dict(sorted(per_service.items())),
            "bus_errors_expected_by_service": dict(sorted(expected_per_service.items())),
            "bus_errors_by_key": {k.split(f"opal/{ns}/", 1)[1]: per_key_errors.get(k, 0) for k in keys},
            "errors_counters": counter_delta, "dialog_after": dialog_after}


# -- main ------------------------------------------------------------------------------

def print_recorder(rec: dict) -> None:
    print(f"2. recorder SIGKILLed while publishing {rec['rate_per_s']:g} Labels/s on opal/<ns>/bench/recorder "
          f"({'with' if rec['backup'] else 'without'} recorder-backup)")
    print(f"   published {rec['published']}, recovered from MCAP (torn file included) {rec['recovered']}, "
          f"lost {rec['lost_while_down_or_unflushed']}, read twice {rec['read_twice']}")
    print(f"   lost before the kill (unflushed chunk): {rec['lost_unflushed_before_kill']} "
          f"(the last {rec['unflushed_window_s']:.2f} s before the kill)")
    print(f"   published while no recorder was live ({rec['restart_s']:.2f} s): {rec['published_while_down']}, "
          f"of which lost {rec['lost_while_down']}; lost after the restart: {rec['lost_after_restart']}")
    if not rec["backup"]:
        print("   Without the backup, messages published while no recorder runs cannot be recorded (Zenoh keeps no")
        print("   history for a subscriber that does not exist yet), and the killed writer loses its open chunk.")


def print_table(summary: dict, args) -> None:
    kill_rows = summary["kill"]
    print(f"1. SIGKILL of each service while dialogs run ({args.threads} threads, agent {AGENT}, "
          f"turn timeout {args.turn_timeout:g} s, {args.retries} retries)")
    print(f"   {'service':10s} {'restart_s':>9s} {'dialogs':>8s} {'failed':>7s} {'labels':>7s} {'lost':>5s} "
          f"{'dialogs losing labels (all)':>28s}")
    for service, row in kill_rows.items():
        print(f"   {service:10s} {row['restart_s']:9.2f} {row['dialogs']:8d} {row['dialogs_failed']:7d} "
              f"{row['labels_expected']:7d} {row['labels_lost']:5d} "
              f"{row['dialogs_with_lost_labels']:22d} ({row['dialogs_with_all_labels_lost']})")
    print("   restart_s: SIGKILL -> a new instance announces liveliness (backoff 0.5 s + start + warm-up);")
    print("   labels: label ids expected from the completed dialogs' Outcomes (labels_from_dialog of")
    print("   state.asked); lost: those not in labels.sqlite once the trainer is idle. Target 0 and 0.")
    if any(row["labels_lost"] for row in kill_rows.values()):
        print("   A dialog's labels are lost when its answers and its Outcome are all published while no trainer")
        print("   is subscribed (its restart gap): the trainer learns only from live publications; nothing re-sends them.")
    print()
    print_recorder(summary["recorder_kill"])
    mal = summary["malformed"]
    print()
    print(f"3. {mal['per_key']} malformed messages on each of {mal['keys']} keys ({mal['published']} in all; "
          f"random bytes, wrong shapes, wrong types)")
    print(f"   published in {mal['publish_s']:.1f} s, settled after {mal['settle_s']:.1f} s")
    print(f"   crashes: {mal['crashes']} {mal['crashed'] or ''}")
    print(f"   BusErrors received: {mal['bus_errors_received']} of {mal['bus_errors_expected']} expected "
          f"(other: {mal['bus_errors_other']})")
    for key, count in mal["bus_errors_by_key"].items():
        print(f"     {key:28s} {count}")
    print("   per service    BusErrors  expected  health errors +")
    for service in SERVICES:
        print(f"     {service:12s} {mal['bus_errors_by_service'].get(service, 0):9d} "
              f"{mal['bus_errors_expected_by_service'].get(service, 0):9d} {mal['errors_counters'].get(service)}")
    after = mal["dialog_after"]
    print(f"   a normal dialog afterwards: {'completed' if after.get('completed') else 'FAILED'} "
          f"{after if not after.get('completed') else ''}".rstrip())
    print()
    print(f"total {summary['elapsed_s']:.0f} s")


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dialogs", type=int, default=8, help="dialogs completed at least per killed service (8)")
    parser.add_argument("--threads", type=int, default=3, help="concurrent simulated users (3)")
    parser.add_argument("--turn-timeout", type=float, default=2.0, help="seconds before a turn is re-sent (2)")
    parser.add_argument("--retries", type=int, default=20, help="attempts per turn (20)")
    parser.add_argument("--malformed", type=int, default=10_000, help="malformed messages per key (10000)")
    parser.add_argument("--recorder-rate", type=float, default=200.0, help="probe messages per second (200)")
    parser.add_argument("--cache-dir", type=Path, default=Path("runs/cache"))
    parser.add_argument("--keep", type=Path, default=None, help="keep the run here (run dir, logs) for inspection")
    parser.add_argument("--json", action="store_true", help="print only the summary JSON")
    parser.add_argument("--only-recorder", action="store_true",
                        help="only phase 2 (the recorder killed), with only the recorders running")
    parser.add_argument("--no-recorder-backup", action="store_true",
                        help="run without the recorder-backup service (the figure before it)")
    args = parser.parse_args()
    args.warmup_s, args.after_s, args.drain_timeout = 1.5, 1.5, 180.0
    return args


def kill_summary(kills: dict[str, dict], ids: set[str]) -> dict[str, dict]:
    """Phase 1's row per killed service, `ids` the label ids stored."""
    rows = {}
    for service, row in kills.items():
        want_ids = {label.label_id for label in expected_labels(row["outcomes"])}
        hit = Counter()  # dialogs that lost some / all of their labels
        for outcome in row["outcomes"]:
            mine = {label.label_id for label in expected_labels([outcome])}
            if mine - ids:
                hit["some"] += 1
                hit["all"] += not (mine & ids)
        rows[service] = {
            "restart_s": round(row["restart_s"], 3), "dialogs_failed": row["dialogs_failed"],
            "labels_lost": len(want_ids - ids), "labels_expected": len(want_ids), "dialogs": row["dialogs"],
            "dialogs_with_lost_labels": hit["some"], "dialogs_with_all_labels_lost": hit["all"],
            "token_gone_s": round(row["token_gone_s"], 3), "old_pid": row["old_pid"],
            "new_pid": row["new_pid"], "failures": row["failures"]}
    return rows


def kill_phases(running, services: tuple[str, ...], user, plans, args) -> tuple[dict[str, dict], int]:
    """Phase 1: kill -9 each service during dialogs, then wait for the trainer to store the labels;
    the rows of `kill_summary` and how many labels were stored."""
    bus, ns = running.bus, running.settings.ns
    kills = {}
    for service in KILL_ORDER:
        progress(f"1. kill {service}")
        wait_live(bus, ns, services, timeout=120, supervisor_pid=running.supervisor)
        kills[service] = kill_phase(bus, ns, service, running.client, user, plans, args)
    all_outcomes = [o for row in kills.values() for o in row["outcomes"]]
    expected = expected_labels(all_outcomes)
    progress(f"waiting for the trainer to store the {len(expected)} expected labels")

    def trainer_idle() -> bool:
        trainer = instances(bus, ns).get("trainer")
        return trainer is not None and trainer["health"].get("inbox", 1) == 0
    ids = poll_labels(running.settings.run_dir / "labels.sqlite", expected, timeout=60, trainer_idle=trainer_idle)
    return kill_summary(kills, ids), len(ids)


def run_phases(settings: Settings, services: tuple[str, ...], world, args, summary: dict):
    """The phases in a deployment of `services` (--only-recorder: phase 2 alone), their figures
    into `summary`; the recorder phase's result, counted once the deployment is stopped."""
    from services.runtime.zenoh_bus import ZenohBus
    from services.simulator.experiments.oal_rounds import RoundsConfig, plan_dialogs
    from services.simulator.users import SimulatedUser
    with deployment(settings, services) as running, contextlib.ExitStack() as opened:
        supervisor, bus, client = running.supervisor, running.bus, running.client
        buses = {"simulator": bus}

        def bus_as(identity: str) -> ZenohBus:  # the deployment's credentials of that identity
            if identity not in buses:
                buses[identity] = opened.enter_context(ZenohBus(endpoint=settings.endpoint, identity=identity))
            return buses[identity]
        if args.only_recorder:
            time.sleep(1.0)
            return recorder_phase(bus, settings.ns, args.recorder_rate, kill_after_s=2.0, tail_s=2.0)
        user = SimulatedUser(world)
        plans = plan_dialogs(world, RoundsConfig(rounds=1, dialogs_per_round=200))

        # 1. kill -9 each service during dialogs
        summary["kill"], summary["labels_stored"] = kill_phases(running, services, user, plans, args)

        # 2. the recorder, killed while messages flow
        progress("2. recorder killed while publishing")
        wait_live(bus, settings.ns, services, timeout=120, supervisor_pid=supervisor)
        time.sleep(1.0)
        recorder_phase_result = recorder_phase(bus, settings.ns, args.recorder_rate, kill_after_s=2.0, tail_s=2.0,
                                               probe_bus=bus_as("bench"))

        # 3. malformed messages
        progress("3. malformed messages")
        wait_live(bus, settings.ns, services, timeout=120, supervisor_pid=supervisor)
        time.sleep(1.0)
        summary["malformed"] = malformed_phase(bus, settings.ns, args.malformed, client, user, plans, args, bus_as)
        summary["restarts"] = {s: c.get("restarts", 0) for s, c in registry_children(settings.ns).items()}
        return recorder_phase_result


def main() -> None:
    args = parse_args()
    services = tuple(s for s in (("recorder", "recorder-backup") if args.only_recorder else SERVICES)
                     if not (args.no_recorder_backup and s == "recorder-backup"))

    started = time.monotonic()
    tmp = Path(tempfile.mkdtemp(prefix="opal-reliability-")) if args.keep is None else args.keep
    tmp.mkdir(parents=True, exist_ok=True)
    os.environ["OPAL_HOME"] = str(tmp / "home")
    settings = Settings(ns=f"rel{os.getpid()}", endpoint=f"tcp/127.0.0.1:{free_port()}", run_dir=tmp / "run",
                        cache_dir=args.cache_dir, extractor="handcrafted")
    progress(f"run dir {settings.run_dir}, ns {settings.ns}, endpoint {settings.endpoint}")
    from services.worlds.context import world_and_features
    world, _ = world_and_features(settings, progress=True)
    summary: dict = {}
    progress("waiting for every service to be live")
    recorder_phase_result = run_phases(settings, services, world, args, summary)
    try:
        if recorder_phase_result is not None:
            progress("counting the probe messages in the MCAP files")
            recovered = recorded_probe_ids(settings.run_dir)
            summary["recorder_kill"] = recorder_summary(recorder_phase_result, recovered)
            summary["mcap_files"] = len(list(settings.run_dir.glob("*.mcap")))
        summary["elapsed_s"] = round(time.monotonic() - started, 1)
        summary["dialogs_per_service_min"] = args.dialogs
        if args.json:
            print(json.dumps(summary))
        elif args.only_recorder:
            print_recorder(summary["recorder_kill"])
            print(json.dumps(summary))
        else:
            print_table(summary, args)
            print(json.dumps(summary))
    finally:
        if args.keep is None:
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            progress(f"kept {tmp}")


if __name__ == "__main__":
    main()
