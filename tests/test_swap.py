"""Make-before-break handoff between two instances of a service (in-memory bus, no zenoh)."""
from __future__ import annotations

import math
import time

from schemas.codec import decode, decode_envelope, encode
from schemas.messages import DialogState, Handoff, Outcome
from services.runtime.bus import InMemoryBus
from services.runtime.service import Service
from services.runtime.settings import Settings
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


def test_a_forged_handoff_is_dropped_with_one_error_and_nothing_is_lost(tmp_path):
    """A Handoff naming an instance that never goes live (a forgery) silences the service only until
    the timeout: then one BusError, the old window back, and the messages it held are handled."""
    bus = InMemoryBus()
    handled, errors = [], []
    bus.subscribe("opal/t/echoed", lambda key, payload: handled.append(decode(payload).state.session))
    bus.subscribe("opal/t/errors", lambda key, payload: errors.append(decode(payload)))
    service = Echo(bus, Settings(ns="t", run_dir=tmp_path), instance="live")
    service.handoff_timeout_s = 0.5
    service.start()
    try:
        for forged in (Handoff(service="echo", old_instance="live", new_instance="ghost", at_ns=0),  # stop now
                       Handoff(service="echo", old_instance="ghost", new_instance="live", at_ns=2**62)):  # start later
            errors.clear()
            handled.clear()
            bus.publish(forged.key("t"), encode(forged))
            for i in range(3):
                message = outcome(f"s{i}")
                bus.publish(message.key("t"), encode(message))
            time.sleep(0.2)
            assert handled == [], "held while the Handoff is unconfirmed"
            wait_until(lambda: len(handled) == 3, 5, message="the held messages after the drop")
            assert sorted(handled) == ["s0", "s1", "s2"] and service.skipped == 0
            assert len(errors) == 1 and "ghost not live" in errors[0].error
            assert errors[0].source_key == "opal/t/control/echo"
            assert service.active_from_ns == -math.inf and service.active_until_ns == math.inf
            message = outcome("after")
            bus.publish(message.key("t"), encode(message))
            wait_until(lambda: "after" in handled, 5, message="a later message")
        assert len(errors) == 1, "one error per forged Handoff"
    finally:
        service.stop()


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


def test_a_swap_can_start_the_new_instance_with_new_options_which_a_restart_keeps(tmp_path, monkeypatch):
    """`opal swap trainer --new-args "--grounding-backend embedding"`: the supervisor's side."""
    import json
    import sys

    from services.runtime.supervisor import Child, Retiring, control_dir, handle_commands
    monkeypatch.setenv("OPAL_HOME", str(tmp_path / "home"))
    argv = [sys.executable, "-c", "import sys, time; print(sys.argv[1:], flush=True); time.sleep(30)"]
    slot = Child("trainer", argv, tmp_path / "trainer.log")
    slot.start()
    standby, retiring = {}, Retiring()
    folder = control_dir("swapargs")
    folder.mkdir(parents=True)

    def command(name: str, body: dict) -> dict:
        (folder / f"{name}.json").write_text(json.dumps(body))
        assert handle_commands("swapargs", [slot], standby, retiring)
        return json.loads((folder / f"{name}.done").read_text())
    try:
        new = command("1", {"op": "standby", "service": "trainer", "args": ["--grounding-backend", "embedding"]})
        assert standby["trainer"].args[-3:] == ["--standby", "--grounding-backend", "embedding"]
        assert command("2", {"op": "promote", "service": "trainer"})["pid"] == new["pid"]
        assert slot.argv[-2:] == ["--grounding-backend", "embedding"] and slot.pending == ()
        restarted = slot.start()  # what the supervisor runs if the promoted instance dies
        assert restarted.args[-2:] == ["--grounding-backend", "embedding"] and "--standby" not in restarted.args
        restarted.kill()
    finally:
        for process in [slot.process, *standby.values()]:
            if process is not None:
                process.kill()
        for process, _ in retiring.processes:
            process.kill()
