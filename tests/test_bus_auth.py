"""A deployment of `opal up` with its default authentication and access-control list, as real
processes on loopback: dialogs of every kind (chapter 3 commands, chapter 4/5 objects, chapter 6
hierarchy) run end to end, every logged message was published by an identity the ACL table lets
publish it, and each identity is refused what it must not do.

The deployment is started before this process opens its first zenoh session (module fixture).
"""
from __future__ import annotations

import json
import queue
import stat
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import pytest

from schemas.codec import encode
from schemas.messages import Handoff, ModelVersion
from services.runtime.acl import allowed
from tests.conftest import opal_up, wait_until

N_OBJECTS = 400
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def deployment(tmp_path_factory):
    root = tmp_path_factory.mktemp("auth")
    patch = pytest.MonkeyPatch()
    patch.setenv("OPAL_HOME", str(root / "home"))
    patch.delenv("OPAL_CREDENTIALS", raising=False)
    settings = opal_up(root, "auth", N_OBJECTS, train_schedule="barrier")  # as the chapter 3/6 experiments
    yield settings
    subprocess.run([sys.executable, "-m", "services.cli", "down", "--ns", settings.ns], capture_output=True, timeout=60)
    patch.undo()


def bus(settings, identity: str, **kw):
    from services.runtime.zenoh_bus import ZenohBus
    return ZenohBus(None, "client", settings.endpoint, kw.pop("connect_timeout", 10.0), identity=identity, **kw)


def collect(target, key_expr: str) -> queue.Queue:
    received: queue.Queue = queue.Queue()
    target.subscribe(key_expr, lambda key, payload: received.put(key))
    return received


def drain(received: queue.Queue) -> list:
    items = []
    while not received.empty():
        items.append(received.get_nowait())
    return items


def test_the_credentials_are_private_and_the_router_refuses_whoever_lacks_them(deployment, monkeypatch, tmp_path):
    from services.runtime.zenoh_bus import BusUnreachable
    for name in ("credentials.json", "credentials.dict"):
        assert stat.S_IMODE((deployment.run_dir / name).stat().st_mode) == 0o600
    users = json.loads((deployment.run_dir / "credentials.json").read_text())["users"]
    assert {"nlu", "trainer", "simulator", "gateway", "swap", "router"} <= set(users)
    assert len(set(users.values())) == len(users), "one password per identity"
    monkeypatch.setenv("OPAL_CREDENTIALS", "none")
    with pytest.raises(BusUnreachable, match="refused this client"):
        bus(deployment, "simulator", connect_timeout=1.5)
    monkeypatch.delenv("OPAL_CREDENTIALS")
    monkeypatch.setenv("OPAL_HOME", str(tmp_path / "elsewhere"))  # no registry: no credentials
    with pytest.raises(BusUnreachable, match="refused this client"):
        bus(deployment, "simulator", connect_timeout=1.5)
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps({"users": {**users, "simulator": "not-the-password"}}))
    monkeypatch.setenv("OPAL_CREDENTIALS", str(wrong))
    with pytest.raises(BusUnreachable):
        bus(deployment, "simulator", connect_timeout=1.5)


def test_dialogs_of_every_chapter_run_under_the_acl(deployment):
    from replay.reader import iter_records, log_files
    from schemas.codec import decode_envelope
    from services.runtime.client import DialogClient
    from services.simulator.experiments.commands import CommandDomain, CommandExperiment, run_on_services
    from services.simulator.experiments.hierarchical import (DialogSettings, HierarchicalExperiment,
                                                             run_condition_on_bus)
    from services.simulator.experiments.oal_rounds import RoundsConfig, classifier_barrier, plan_dialogs, run_dialog
    from services.simulator.users import SimulatedUser
    from services.skills.hierarchy.attribute_net import AttributeNetSettings
    from services.skills.hierarchy.hierarchical_learned import Condition
    from services.models.store import ModelStore
    from services.worlds.attribute_splits import attribute_matrix, policy_pools
    from services.worlds.context import world_and_features
    from services.worlds.office import OfficeWorld

    world, _ = world_and_features(deployment)
    with bus(deployment, "simulator") as edge:
        client = DialogClient(edge, deployment.ns)
        try:
            # chapter 4/5: object dialogs that ask, answer and train (a barrier retrains)
            plans = plan_dialogs(world, RoundsConfig(rounds=1, dialogs_per_round=2, seed=1))
            user = SimulatedUser(world)
            outcomes = [run_dialog(client, user, "inquisitive-auth", plan, f"obj{plan.index}", training=True,
                                   turn_timeout=5.0, retries=5) for plan in plans]
            assert len(outcomes) == 2 and all(o.state.asked for o in outcomes)
            announced = classifier_barrier(client, "inquisitive-auth", "inquisitive-auth/1",
                                           [o.state.session for o in outcomes])
            assert announced.version >= 1
            # chapter 3: command dialogs, the trainer's parsers and policy
            commands = run_on_services(client, ModelStore(deployment.run_dir / "models"), CommandDomain(OfficeWorld.load(None)),
                                       CommandExperiment(batches=1, batch_size=2, test_dialogs=1, heldout_commands=4,
                                                         imitation_dialogs=2, agents=("dialog",)), "auth", 2,
                                       timeout=120)
            assert commands["agents"]["dialog"]["test"][10], commands["agents"]
            # chapter 6: hierarchy dialogs after the trainer's reset
            config = HierarchicalExperiment(batch_size=2, init_batches=0, train_batches=0, test_batches=1,
                                            dialog=DialogSettings(active_images=40, max_turns=4),
                                            classifier=AttributeNetSettings(epochs=1))
            labels = attribute_matrix(world)
            pools = policy_pools(labels, config.seed, config.split_fractions, [])
            hierarchy = run_condition_on_bus(client, world, labels, pools, config, Condition(), "auth", [], 2,
                                             timeout=120)
            assert len(hierarchy["testing"][0]) == 2
        finally:
            client.shutdown()
    # every message logged was published by an identity allowed to publish it
    wait_until(lambda: list(log_files([deployment.run_dir])), 10, message="the recorder's log")
    time.sleep(1.5)  # the recorder flushes its chunks on a timer
    kinds, refused = set(), []
    for record in iter_records(log_files([deployment.run_dir])):
        envelope = decode_envelope(record.data)
        publisher = envelope.source.split("/")[0] or "simulator"  # the edge signs nothing
        key = envelope.message.key(deployment.ns)
        kinds.add(record.topic)
        if not allowed(publisher, "publish", deployment.ns, key, deployment.ns):
            refused.append((publisher, key))
    assert refused == []
    assert {"UserTurn", "Understanding", "Grounding", "Candidates", "SystemAct", "Outcome", "Label", "ModelVersion",
            "TrainBarrier", "Committed", "CommandGrounding", "CommandCandidates", "CommandReset", "CommandBarrier",
            "AttributeGrounding", "HierarchyCandidates", "HierarchyReset"} <= kinds


def test_each_identity_is_refused_what_it_must_not_do(deployment):
    ns = deployment.ns
    forged_model = ModelVersion(name="x.classifiers", version=99, content_hash="0" * 64, path="models/x")
    forged_handoff = Handoff(service="nlu", old_instance="any", new_instance="ghost", at_ns=0)
    with bus(deployment, "recorder") as recorder, bus(deployment, "simulator") as simulator, \
            bus(deployment, "nlu") as nlu, bus(deployment, "trainer") as trainer, bus(deployment, "swap") as swap:
        everything = collect(recorder, f"opal/{ns}/**")
        # allowed: what arrives shows the subscriptions reached the router
        probe = f"opal/{ns}/dialog/probe/user"
        wait_until(lambda: simulator.publish(probe, b"x") or probe in drain(everything), 10, interval=0.2,
                   message="a permitted publication")
        attempts = {  # (who, key): what it must not publish
            ("simulator", forged_model.key(ns)): lambda: simulator.publish(forged_model.key(ns), encode(forged_model)),
            ("simulator", forged_handoff.key(ns)): lambda: simulator.publish(forged_handoff.key(ns), encode(forged_handoff)),
            ("nlu", f"opal/{ns}/labels"): lambda: nlu.publish(f"opal/{ns}/labels", b"forged"),
            ("nlu", f"opal/{ns}/dialog/s/system"): lambda: nlu.publish(f"opal/{ns}/dialog/s/system", b"forged"),
            ("nlu", f"opal/{ns}/control/nlu"): lambda: nlu.publish(f"opal/{ns}/control/nlu", b"forged"),
            ("trainer", f"opal/{ns}/control/grounding"): lambda: trainer.publish(f"opal/{ns}/control/grounding", b"f"),
        }
        for (who, key), attempt in attempts.items():
            assert not allowed(who, "publish", ns, key, ns)
            attempt()
        # another namespace: nothing of it is granted (the recorder there would be refused too)
        other = collect(recorder, "opal/elsewhere/**")
        nlu.publish("opal/elsewhere/dialog/s/nlu", b"cross-namespace")
        # permitted publications of the same identities, after the refused ones
        trainer.publish(forged_model.key(ns), b"not a model")  # the trainer may announce (services refuse junk)
        swap.publish(f"opal/{ns}/control/selection", encode(Handoff(service="selection", old_instance="a",
                                                                    new_instance="b", at_ns=0)))
        wanted = {forged_model.key(ns), f"opal/{ns}/control/selection"}
        seen: list = []
        wait_until(lambda: seen.extend(drain(everything)) or wanted <= set(seen), 10, message="the permitted ones")
        time.sleep(0.3)
        seen += drain(everything)
        for (who, key) in attempts:
            if key not in wanted:
                assert key not in seen, f"{who} published {key}"
        assert seen.count(forged_model.key(ns)) == 1, "only the trainer's announcement arrived"
        assert drain(other) == []
        # queries and queryables: only the trainer serves artifacts; nlu cannot watch health
        nlu.declare_queryable(f"opal/{ns}/artifacts/forged/**", lambda key, payload: b"forged")
        time.sleep(0.5)
        with bus(deployment, "policy") as policy:  # may fetch artifacts: only the trainer's replies come
            replies = policy.query(f"opal/{ns}/artifacts/forged/1", timeout=1.0)
        assert b"forged" not in [payload for _, payload in replies], "nlu may not serve artifacts"
        assert nlu.query(f"opal/{ns}/health/grounding/*", timeout=1.0) == [], "nlu may not query health"
        assert simulator.query(f"opal/{ns}/health/grounding/*", timeout=2.0), "the opal commands may"


def test_a_forged_handoff_costs_nlu_one_error_and_no_dialog(deployment):
    """Even from the one identity allowed to publish Handoffs: nlu holds its turns until the named
    successor proves live, drops the Handoff with one BusError, and answers every turn."""
    from schemas.codec import decode
    from services.cli import service_state
    from services.runtime.launch import live_services
    from services.runtime.client import DialogClient
    from services.simulator.experiments.oal_rounds import RoundsConfig, plan_dialogs, run_dialog
    from services.simulator.users import SimulatedUser
    from services.worlds.context import world_and_features

    world, _ = world_and_features(deployment)
    ns = deployment.ns
    with bus(deployment, "simulator") as edge, bus(deployment, "swap") as swap:
        errors: queue.Queue = queue.Queue()
        edge.subscribe(f"opal/{ns}/errors", lambda key, payload: errors.put(decode(payload)))
        [instance] = live_services(edge, ns)["nlu"]
        time.sleep(0.5)  # the subscription reaches the router
        forged = Handoff(service="nlu", old_instance=instance, new_instance="ghost", at_ns=time.time_ns())
        swap.publish(forged.key(ns), encode(forged))

        def nlu_state() -> str:
            replies = edge.query(f"opal/{ns}/health/nlu/{instance}", timeout=2.0)
            return service_state(msgpack.unpackb(replies[0][1])) if replies else "no answer"
        wait_until(lambda: nlu_state() == "handoff pending", 3, message="`opal status` showing the pending Handoff")
        client = DialogClient(edge, ns)
        try:
            [plan] = plan_dialogs(world, RoundsConfig(rounds=1, dialogs_per_round=1, seed=3))
            outcome = run_dialog(client, SimulatedUser(world), "inquisitive-auth", plan, "after-forgery",
                                 training=False, turn_timeout=10.0, retries=2)
        finally:
            client.shutdown()
        assert outcome.state.turn >= 1
        dropped = [e for e in drain(errors) if e.service == "nlu" and "Handoff" in e.error]
        assert len(dropped) == 1 and "ghost not live" in dropped[0].error
        assert nlu_state() == "live"
