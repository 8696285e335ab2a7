"""services/runtime/bus.py (key matching, InMemoryBus) and the Service base on the InMemoryBus."""
from __future__ import annotations

import os
import time

import msgpack
import pytest

from schemas.codec import decode, encode, mark_replayed
from schemas.messages import BusError, Label
from services.runtime.bus import InMemoryBus, key_matches
from services.runtime.service import Service
from services.runtime.settings import Settings


def wait_for(condition, timeout=5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.005)
    return bool(condition())


@pytest.mark.parametrize("expr, key, expected", [
    ("opal/t/labels", "opal/t/labels", True),
    ("opal/t/labels", "opal/t/label", False),
    ("opal/t", "opal/t/labels", False),
    ("opal/t/labels", "opal/t", False),
    ("opal/*/labels", "opal/t/labels", True),
    ("opal/*", "opal/t/labels", False),  # * is exactly one chunk
    ("opal/*", "opal", False),
    ("opal/t/dialog/*/user", "opal/t/dialog/s1/user", True),
    ("opal/t/dialog/*/user", "opal/t/dialog/s1/nlu", False),
    ("opal/**", "opal", True),  # ** is zero or more chunks
    ("opal/**", "opal/t/dialog/s1/user", True),
    ("opal/**/user", "opal/user", True),
    ("opal/**/user", "opal/t/dialog/s1/user", True),
    ("opal/**/user", "opal/t/dialog/s1/nlu", False),
    ("**", "any/key/at/all", True),
    ("opal/*/health/**", "opal/t/health/nlu/i1", True),
    ("opal/*/health/**", "opal/health/nlu", False),
])
def test_key_matches(expr, key, expected):
    assert key_matches(expr, key) is expected


def test_publish_subscribe_unsubscribe():
    bus = InMemoryBus()
    got, other = [], []
    unsubscribe = bus.subscribe("opal/t/*", lambda key, payload: got.append((key, payload)))
    bus.subscribe("opal/u/**", lambda key, payload: other.append(key))
    bus.publish("opal/t/a", bytearray(b"one"))
    bus.publish("opal/t/a/b", b"deeper")
    bus.publish("opal/u/x/y", b"elsewhere")
    assert got == [("opal/t/a", b"one")] and type(got[0][1]) is bytes
    assert other == ["opal/u/x/y"]
    unsubscribe()
    bus.publish("opal/t/a", b"two")
    assert got == [("opal/t/a", b"one")]


def test_queryable_and_query():
    bus = InMemoryBus()
    undeclare = bus.declare_queryable("opal/t/health/a", lambda key, payload: key.encode() + b":" + payload)
    bus.declare_queryable("opal/t/health/b", lambda key, payload: b"b")
    # the handler sees the query's key expression; a wildcard query gets replies named by the queryables
    assert sorted(bus.query("opal/t/health/**", b"hi")) == [("opal/t/health/a", b"opal/t/health/**:hi"),
                                                          ("opal/t/health/b", b"b")]
    assert bus.query("opal/t/health/a", b"x") == [("opal/t/health/a", b"opal/t/health/a:x")]
    assert bus.query("opal/u/**") == []
    undeclare()
    assert bus.query("opal/t/health/*") == [("opal/t/health/b", b"b")]


def test_liveliness_history_changes_and_undeclare():
    bus = InMemoryBus()
    undeclare_a = bus.declare_liveliness("opal/t/alive/nlu/a")
    events = []
    bus.subscribe_liveliness("opal/t/alive/**", lambda key, alive: events.append((key, alive)))
    assert events == [("opal/t/alive/nlu/a", True)]  # history
    bus.declare_liveliness("opal/t/alive/policy/b")
    bus.declare_liveliness("opal/u/alive/nlu/c")  # another namespace: not seen
    undeclare_a()
    assert events[1:] == [("opal/t/alive/policy/b", True), ("opal/t/alive/nlu/a", False)]
    assert bus.alive("opal/t/alive/**") == ["opal/t/alive/policy/b"]
    assert bus.alive("opal/*/alive/nlu/*") == ["opal/u/alive/nlu/c"]
    bus.close()
    assert bus.alive("**") == []


# -- the Service base ---------------------------------------------------------

class Echo(Service):
    name = "echo"

    def setup(self) -> None:
        self.models["echo.model"] = 3
        self.on("in", Label, self._echo)

    def _echo(self, label: Label, key: str) -> None:
        if label.predicate == "boom":
            raise RuntimeError("handler exploded")
        self.bus.publish(f"opal/{self.ns}/out", encode(label))


def make_label(i: int, predicate: str = "red") -> Label:
    return Label(label_id=f"s/{i}", agent="a", predicate=predicate, object_id=i, value=True, session="s", turn=i)


@pytest.fixture
def running(tmp_path):
    bus = InMemoryBus()
    out, errors, liveliness = [], [], []
    bus.subscribe("opal/t/out", lambda key, payload: out.append(decode(payload)))
    bus.subscribe("opal/t/errors", lambda key, payload: errors.append((key, decode(payload))))
    bus.subscribe_liveliness("opal/t/alive/**", lambda key, alive: liveliness.append((key, alive)))
    service = Echo(bus, Settings(ns="t", run_dir=tmp_path), instance="i1")
    service.start()
    yield bus, service, out, errors, liveliness
    service.stop()


def test_bad_input_is_reported_and_the_service_keeps_working(running):
    bus, service, out, errors, _ = running
    bus.publish("opal/t/in", encode(make_label(1)))
    assert wait_for(lambda: len(out) == 1) and out[0] == make_label(1)

    bus.publish("opal/t/in", b"\xc1\xc1 not msgpack")
    assert wait_for(lambda: len(errors) == 1)
    key, first = errors[0]
    assert key == "opal/t/errors" and isinstance(first, BusError)
    assert (first.service, first.instance, first.source_key, first.count) == ("echo", "i1", "opal/t/in", 1)
    assert first.error.startswith("rejected") and service.errors == 1

    wrong = BusError(service="x", instance="y", source_key="z", error="e", count=0)
    bus.publish("opal/t/in", encode(wrong))  # valid, but not the Label the route expects
    assert wait_for(lambda: len(errors) == 2)
    assert errors[1][1].count == 2 and "Label" in errors[1][1].error and service.errors == 2

    bus.publish("opal/t/in", encode(make_label(2)))
    assert wait_for(lambda: len(out) == 2) and out[1] == make_label(2)

    bus.publish("opal/t/in", encode(make_label(3, "boom")))
    assert wait_for(lambda: len(errors) == 3)
    assert errors[2][1].count == 3 and "RuntimeError" in errors[2][1].error and service.errors == 3

    bus.publish("opal/t/in", encode(make_label(4)))
    assert wait_for(lambda: len(out) == 3) and out[2] == make_label(4)
    assert service.handled == 4  # three echoes and the one that raised


def test_a_handler_failing_alike_on_one_key_is_reported_once_per_quiet_period(running, monkeypatch):
    """A full disk fails every Label the same way: one BusError per REPEAT_QUIET_S, not a storm."""
    import services.runtime.service as service_module
    bus, service, out, errors, _ = running
    for i in range(20):
        bus.publish("opal/t/in", encode(make_label(i, "boom")))
    bus.publish("opal/t/in", encode(make_label(99)))
    assert wait_for(lambda: len(out) == 1)
    assert len(errors) == 1 and service.errors == 20 and service.quieted == 19
    monkeypatch.setattr(service_module, "REPEAT_QUIET_S", 0.0)  # after the quiet period: reported again
    bus.publish("opal/t/in", encode(make_label(100, "boom")))
    assert wait_for(lambda: len(errors) == 2) and errors[1][1].count == 21


def test_health_query(running):
    bus, service, out, _, _ = running
    bus.publish("opal/t/in", encode(make_label(1)))
    assert wait_for(lambda: len(out) == 1)
    (key, payload), = bus.query("opal/t/health/**")
    assert key == "opal/t/health/echo/i1"
    health = msgpack.unpackb(payload)
    assert health["pid"] == os.getpid() and health["service"] == "echo" and health["instance"] == "i1"
    assert 0 <= health["uptime_s"] < 60
    assert health["models"] == {"echo.model": 3}
    assert (health["handled"], health["errors"]) == (1, 0)


def test_liveliness_token_from_start_to_stop(running):
    bus, service, _, _, liveliness = running
    assert bus.alive("opal/t/alive/**") == ["opal/t/alive/echo/i1"]
    assert liveliness == [("opal/t/alive/echo/i1", True)]
    service.stop()
    assert bus.alive("opal/t/alive/**") == []
    assert liveliness[-1] == ("opal/t/alive/echo/i1", False)
    assert bus.query("opal/t/health/**") == []


def test_a_replayed_message_is_recorded_but_not_answered(running):
    bus, service, out, errors, _ = running
    recorded = []
    bus.subscribe("opal/t/in", lambda key, payload: recorded.append(payload))  # as the recorder does: raw bytes
    bus.publish("opal/t/in", mark_replayed(encode(make_label(1))))
    bus.publish("opal/t/in", encode(make_label(2)))
    assert wait_for(lambda: len(out) == 1) and out == [make_label(2)]
    assert service.replayed == 1 and service.handled == 1 and errors == [] and len(recorded) == 2
    health = msgpack.unpackb(bus.query("opal/t/health/**")[0][1])
    assert health["replayed"] == 1


def test_a_client_waits_for_a_stalled_trainer_saying_so_and_gives_up_with_the_outcome(monkeypatch):
    import threading

    from schemas.messages import Committed, DialogState, Outcome
    from services.runtime import client as client_module
    monkeypatch.setattr(client_module, "NOTICE_S", 0.2)
    bus = InMemoryBus()
    waits = []
    client = client_module.DialogClient(bus, "t", trainer_timeout=30.0, on_wait=lambda *a: waits.append(a))
    outcomes = []
    bus.subscribe("opal/t/dialog/*/outcome", lambda key, payload: outcomes.append(decode(payload)))
    outcome = Outcome(state=DialogState("s1", "a", 1, True, [1], [2]), target=1, guess=1, success=True)
    resumed = threading.Timer(1.0, lambda: bus.publish(Committed(session="s1", labels=1).key("t"),
                                                       encode(Committed(session="s1", labels=1))))
    resumed.start()  # the trainer answers after a while
    client.report(outcome, resend_s=0.3)
    assert waits and waits[0][0] == "the labels of s1 are not committed" and waits[0][2] == 30.0
    assert len(outcomes) >= 3 and outcome in outcomes  # re-sent while it waited
    with pytest.raises(client_module.NotCommitted) as gave_up:  # and now no trainer at all
        client.report(outcome, timeout=0.5)
    assert gave_up.value.outcome == outcome
    client.shutdown()
