"""Make-before-break handoff between two instances of a service (in-memory bus, no zenoh)."""
from __future__ import annotations

from schemas.codec import decode, decode_envelope, encode
from schemas.messages import DialogState, Handoff, Outcome
from services.runtime.bus import InMemoryBus
from services.runtime.service import Service, Settings
from tests.conftest import wait_until


class Echo(Service):
    """Turns each Outcome into a copy on another key, so we can see who handled it."""

    name = "echo"

    def setup(self) -> None:
        self.on("dialog/*/outcome", Outcome, lambda outcome, key: self.bus.publish(
            "opal/t/echoed", encode(outcome, source=self.instance)))


def outcome(session: str) -> Outcome:
    state = DialogState(session=session, agent="a", round=1, training=True, test_objects=[1], train_objects=[2])
    return Outcome(state=state, target=1, guess=1, success=True)


def test_each_message_is_handled_once_by_the_instance_owning_its_publish_time(tmp_path):
    bus = InMemoryBus()
    handled = []
    bus.subscribe("opal/t/echoed", lambda key, payload: handled.append(
        (decode_envelope(payload).source, decode(payload).state.session)))
    old = Echo(bus, Settings(ns="t", run_dir=tmp_path), instance="old")
    new = Echo(bus, Settings(ns="t", run_dir=tmp_path), instance="new", standby=True)
    old.start()
    new.start()
    try:
        assert new.health()["standby"] and not old.health()["standby"]
        at_ns = 1_000_000
        handoff = Handoff(service="echo", old_instance="old", new_instance="new", at_ns=at_ns)
        bus.publish(handoff.key("t"), encode(handoff))
        assert old.health()["active_until_ns"] == at_ns and new.health()["active_from_ns"] == at_ns
        for i, published in enumerate([at_ns - 2, at_ns - 1, at_ns, at_ns + 1, at_ns + 5]):
            message = outcome(f"s{i}")
            bus.publish(message.key("t"), encode(message, sent_ns=published))
        wait_until(lambda: len(handled) == 5, message="five handled messages")
        assert sorted(handled) == [("new", "s2"), ("new", "s3"), ("new", "s4"), ("old", "s0"), ("old", "s1")]
        assert old.skipped == 3 and new.skipped == 2
        # a handoff for another service changes nothing
        other = Handoff(service="nlu", old_instance="new", new_instance="old", at_ns=0)
        bus.publish(other.key("t").replace("nlu", "echo"), encode(other))
        assert new.active_from_ns == at_ns and old.active_until_ns == at_ns
    finally:
        old.stop()
        new.stop()


def test_stop_drains_what_was_received(tmp_path):
    bus = InMemoryBus()
    handled = []
    bus.subscribe("opal/t/echoed", lambda key, payload: handled.append(decode(payload).state.session))
    service = Echo(bus, Settings(ns="t", run_dir=tmp_path), instance="only")
    service.start()
    for i in range(200):
        message = outcome(f"s{i}")
        bus.publish(message.key("t"), encode(message))
    service.stop()
    assert len(handled) == 200
