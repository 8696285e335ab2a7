"""The trainer's schedules, barriers and artifact serving, on the in-memory bus (no zenoh)."""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
import pytest

from schemas.codec import decode, encode
from schemas.messages import BusError, DialogState, ModelVersion, Outcome, Query, TrainBarrier
from services.skills.objects.classifiers import ClassifierBank
from services.grounding.service import GroundingService
from services.runtime.bus import InMemoryBus
from services.runtime.settings import Settings
from services.runtime.client import DialogClient, DialogTimeout
from services.simulator.experiments.oal_rounds import RoundsConfig, protocol_config, run_experiment
from services.models.names import agent_of
from services.trainer.service import TrainerService
from services.worlds.context import world_and_features
from tests.conftest import wait_until


def settings(tmp_path: Path, name: str, **changes) -> Settings:
    return Settings(ns="t", run_dir=tmp_path / name, cache_dir=tmp_path / "cache", n_objects=200,
                    extractor="handcrafted", **changes)


def answered_dialog(session: str, agent: str = "baseline") -> Outcome:
    """A finished dialog whose answers make positives and negatives for 'red'."""
    asked = [Query("label", "red", True, object_id=o, label=o % 2 == 0) for o in range(6)]
    state = DialogState(session=session, agent=agent, round=1, training=True, test_objects=[10, 11],
                        train_objects=list(range(6)), turn=6, description=["red"], asked=asked)
    return Outcome(state=state, target=10, guess=11, success=False)


def collect(bus: InMemoryBus, key: str) -> list:
    received = []
    bus.subscribe(key, lambda k, payload: received.append(decode(payload)))
    return received


def publish(bus: InMemoryBus, message) -> None:
    bus.publish(message.key("t"), encode(message))


@pytest.fixture
def bus():
    bus = InMemoryBus()
    yield bus
    bus.close()


def started(service):
    service.start()
    return service


def test_barrier_schedule_retrains_only_at_barriers_and_waits_for_their_outcomes(tmp_path, bus):
    trainer = started(TrainerService(bus, settings(tmp_path, "run", train_schedule="barrier")))
    versions = collect(bus, "opal/t/models/**")
    try:
        publish(bus, TrainBarrier(agent="baseline", batch="b1", sessions=["s1", "s2"]))
        publish(bus, answered_dialog("s1"))
        wait_until(lambda: trainer.labels.count("baseline") == 6, message="labels stored from the outcome")
        assert versions == [], "s2 has not ended: the barrier waits, and barrier mode never retrains on its own"
        publish(bus, answered_dialog("s2"))
        wait_until(lambda: versions, message="the version answering the barrier")
        (announced,) = versions
        assert isinstance(announced, ModelVersion) and announced.barrier == "b1"
        assert announced.name == "baseline.classifiers" and announced.version == 1
        assert trainer.banks["baseline"].models["red"].has_classifier
        # a barrier with nothing new re-announces the same version
        publish(bus, TrainBarrier(agent="baseline", batch="b2", sessions=["s2"]))
        wait_until(lambda: len(versions) == 2, message="second barrier")
        assert versions[1].version == 1 and versions[1].barrier == "b2"
        assert versions[1].content_hash == announced.content_hash
    finally:
        trainer.stop()


def test_continuous_schedule_waits_for_enough_labels_and_the_interval(tmp_path, bus):
    trainer = started(TrainerService(bus, settings(tmp_path, "run", train_min_labels=8, train_interval_s=0.0)))
    versions = collect(bus, "opal/t/models/**")
    try:
        publish(bus, answered_dialog("s1"))  # 6 labels: below the threshold
        wait_until(lambda: trainer.labels.count("baseline") == 6, message="labels stored")
        assert versions == []
        second = answered_dialog("s2")
        publish(bus, dataclasses.replace(second, state=dataclasses.replace(
            second.state, train_objects=[6, 7], asked=[Query("label", "red", True, object_id=o, label=o == 6)
                                                       for o in (6, 7)])))
        wait_until(lambda: versions, message="a retrain once 8 labels arrived")
        assert versions[0].barrier is None and versions[0].metrics["labels"] == 8.0
    finally:
        trainer.stop()


def test_grounding_on_another_host_fetches_the_model_over_the_bus(tmp_path, bus):
    trainer = started(TrainerService(bus, settings(tmp_path, "trainer-host", train_schedule="barrier")))
    grounding = started(GroundingService(bus, settings(tmp_path, "grounding-host")))
    errors = collect(bus, "opal/t/errors")
    versions = collect(bus, "opal/t/models/**")
    try:
        publish(bus, answered_dialog("s1"))
        publish(bus, TrainBarrier(agent="baseline", batch="b1", sessions=["s1"]))
        wait_until(lambda: grounding.models.get("baseline.classifiers") == 1, message="grounding on v1")
        # v2 announced with a path that does not exist on this host: fetched from the trainer's queryable
        trainer.banks["baseline"].models.pop("red")
        version, _ = trainer.store.save("baseline.classifiers", trainer.banks["baseline"])
        elsewhere = dataclasses.replace(versions[0], version=version, path="/other-host/model.npz", barrier=None,
                                        content_hash=trainer.banks["baseline"].content_hash())
        publish(bus, elsewhere)
        wait_until(lambda: grounding.models.get("baseline.classifiers") == 2, message="grounding on v2")
        fetched = tmp_path / "grounding-host" / "models" / "baseline.classifiers" / "2" / "model.npz"
        assert fetched.is_file() and grounding.stages["objects"].banks["baseline"].content_hash() == elsewhere.content_hash
        # a version whose bytes do not match its announced hash is refused; the one in use stays
        trainer.store.save("baseline.classifiers", trainer.banks["baseline"])
        publish(bus, dataclasses.replace(elsewhere, version=3, content_hash="0" * 64))
        wait_until(lambda: any(isinstance(e, BusError) and "hash mismatch" in e.error for e in errors),
                   message="a BusError for the forged version")
        assert grounding.models["baseline.classifiers"] == 2
        # an unknown artifact is an empty reply, not an error
        assert bus.query("opal/t/artifacts/baseline.classifiers/99") == [("opal/t/artifacts/baseline.classifiers/99", b"")]
    finally:
        grounding.stop()
        trainer.stop()


def run_rounds(tmp_path: Path, name: str, rounds: RoundsConfig, on_bus=lambda bus: None) -> dict[str, list[Outcome]]:
    """The chapter 4 experiment on the in-memory bus, every service in this process."""
    bus = InMemoryBus()
    on_bus(bus)
    config = settings(tmp_path, name, train_schedule="barrier")
    services = [started(cls(bus, config)) for cls in (TrainerService, GroundingService)]
    from services.runtime.launch import start_in_process
    services += start_in_process(bus, config, ("nlu", "selection", "policy"))
    client = DialogClient(bus, "t")
    world, _ = world_and_features(config)
    try:
        return run_experiment(client, world, {"baseline": "baseline", "inquisitive": "inquisitive"}, rounds,
                              run_id=name)
    finally:
        client.shutdown()
        for service in services:
            service.stop()


def test_barrier_experiments_are_deterministic(tmp_path):
    def run(name: str) -> list[tuple]:
        results = run_rounds(tmp_path, name, RoundsConfig(rounds=2, dialogs_per_round=4, batch_size=2))
        return [(kind, o.state.round, o.guess, len(o.state.asked), tuple(q.predicate for q in o.state.asked))
                for kind, outcomes in sorted(results.items()) for o in outcomes]
    first, second = run("first"), run("second")
    assert len(first) == 16 and first == second


def test_the_thesis_protocol_refits_between_rounds_and_never_asks_a_labelled_pair_again(tmp_path):
    """Chapter 4's thesis protocol (l.663): after each dialog the agent's labels and vocabulary
    grow, its classifiers change only at the end of a round; no label query is about a
    (predicate, object) pair the agent already has a label for."""
    banks: dict[str, list] = {"baseline": [], "inquisitive": []}  # (barrier, bank) in announcement order

    def keep_banks(bus):
        def take(key, payload):
            announced = decode(payload)
            if announced.name.endswith(".classifiers"):
                banks[agent_of(announced.name)].append((announced.barrier, ClassifierBank.load(Path(announced.path))))
        bus.subscribe("opal/t/models/*", take)
    results = run_rounds(tmp_path, "thesis", protocol_config("thesis", rounds=2, dialogs_per_round=6), keep_banks)
    round_ends = {f"thesis-{kind}-b{n:04d}" for kind in banks for n in (5, 11)}
    for kind, announced in banks.items():
        assert len(announced) == 12
        refits = []
        for (_, before), (barrier, after) in zip([(None, ClassifierBank({}, 0))] + announced, announced):
            classifiers = {p: m.weights for p, m in before.models.items() if m.has_classifier}
            now = {p: m.weights for p, m in after.models.items() if m.has_classifier}
            if now.keys() != classifiers.keys() or not all(np.array_equal(now[p], w) for p, w in classifiers.items()):
                refits.append(barrier)
            assert all(set(m.labeled) >= set(before.models[p].labeled) for p, m in after.models.items()
                       if p in before.models)
        assert refits and set(refits) <= round_ends, (kind, refits)
        assert sum(len(m.labeled) for m in announced[4][1].models.values()) > \
            sum(len(m.labeled) for m in announced[0][1].models.values())  # labels recorded within round 1
        labelled, label_queries = set(), 0
        for outcome in results[kind]:
            for query in outcome.state.asked:
                if query.kind == "label":
                    label_queries += 1
                    assert (query.predicate, query.object_id) not in labelled
                    labelled.add((query.predicate, query.object_id))
                elif query.example is not None:
                    labelled.add((query.predicate, query.example))
                elif query.none_of_these:
                    labelled.update((query.predicate, o) for o in outcome.state.train_objects)
        assert label_queries >= 5 and all(o.state.unlabeled_only for o in results[kind])


def test_an_outcome_is_resent_until_a_trainer_commits_it(tmp_path, bus):
    """No trainer runs when the dialog ends (it is restarting): the edge keeps re-sending the
    outcome, and the labels are stored once one comes up."""
    import threading
    client = DialogClient(bus, "t")
    done = threading.Event()
    sender = threading.Thread(target=lambda: (client.report(answered_dialog("late"), resend_s=0.1), done.set()))
    sender.start()
    assert not done.wait(0.5), "report() must wait for the trainer's commit"
    trainer = started(TrainerService(bus, settings(tmp_path, "run", train_schedule="barrier")))
    try:
        assert done.wait(10)
        assert trainer.labels.count("baseline") == 6 and trainer.labels.finished(["late"])
    finally:
        sender.join()
        client.shutdown()
        trainer.stop()
    reopened = TrainerService(InMemoryBus(), settings(tmp_path, "run"))
    reopened.setup()  # a restarted trainer still knows the dialog ended: barriers do not wait for it
    assert reopened.labels.finished(["late"]) and not reopened.labels.finished(["late", "other"])
    reopened.teardown()


def test_other_dialogs_commits_do_not_make_the_edge_resend_its_outcome(bus):
    """Every commit wakes every waiting report(); re-sending on each wake-up made an outcome
    storm (each re-sent outcome is committed again, which wakes the others)."""
    import threading
    from schemas.messages import Committed
    client = DialogClient(bus, "t")
    sent = collect(bus, "opal/t/dialog/waiting/outcome")
    failures = []

    def report():
        try:
            client.report(answered_dialog("waiting"), timeout=1.5, resend_s=1.0)
        except DialogTimeout as exc:  # no trainer runs here
            failures.append(exc)
    sender = threading.Thread(target=report)
    sender.start()
    for i in range(300):  # other dialogs being committed meanwhile
        publish(bus, Committed(session=f"other{i}", labels=1))
        time.sleep(0.002)
    sender.join()
    client.shutdown()
    assert failures and 1 <= len(sent) <= 2  # at the start and once a second later, not once per commit


def policy_dialog(session: str, policy: str, complete: bool = True) -> list:
    """A chapter 5 dialog's decisions: one label query, then the guess."""
    from schemas.messages import CandidateQuery, Candidates, SystemAct
    from services.skills.objects.features import GUESS_FEATURES, QUERY_FEATURES
    state = DialogState(session=session, agent="learner", round=0, training=True, test_objects=[10, 11],
                        train_objects=[0, 1], description=["red"], policy=policy, phase="training")
    query = Query("label", "red", True, object_id=0)
    offered = [CandidateQuery("label", "red", True, 0, 1.0, [0.5] * len(QUERY_FEATURES))]
    first = Candidates(state=state, guess=10, scores=[0.0, 0.0], queries=offered,
                       guess_features=[0.2] * len(GUESS_FEATURES))
    asking = SystemAct(state=dataclasses.replace(state, pending=query), act="label_query", text="?", query=query)
    after = dataclasses.replace(state, turn=1, asked=[dataclasses.replace(query, label=True)])
    second = Candidates(state=after, guess=10, scores=[0.0, 0.0], queries=[],
                        guess_features=[0.4] * len(GUESS_FEATURES))
    guessing = SystemAct(state=after, act="guess", text="!", guess=10)
    messages = [first, asking, second, guessing] if complete else [first, second, guessing]
    return messages + [Outcome(state=after, target=10, guess=10, success=True)]


def test_a_policy_barrier_updates_the_policy_once_from_complete_episodes(tmp_path, bus):
    from services.skills.objects.reinforce import ReinforcePolicy
    run = settings(tmp_path, "run", train_schedule="barrier")
    trainer = started(TrainerService(bus, run))
    versions = collect(bus, "opal/t/models/learner.policy")
    try:
        for message in policy_dialog("s1", "learner.policy") + policy_dialog("s2", "learner.policy", complete=False):
            publish(bus, message)
        barrier = TrainBarrier(agent="learner", batch="b1", sessions=["s1", "s2"], policy="learner.policy")
        publish(bus, barrier)
        wait_until(lambda: versions, timeout=10)
        assert versions[0].version == 1 and versions[0].metrics["episodes"] == 1.0  # s2 lost a decision
        learned = ReinforcePolicy.load(Path(versions[0].path))
        assert learned.theta.any() and learned.content_hash() == versions[0].content_hash
        publish(bus, barrier)  # re-sent
        wait_until(lambda: len(versions) == 2, timeout=10)
        assert versions[1].version == 1
    finally:
        trainer.stop()
    restarted = started(TrainerService(bus, run))
    try:
        publish(bus, barrier)  # re-sent after a restart: still the same version
        wait_until(lambda: len(versions) == 3, timeout=10)
        assert versions[2].version == 1
        publish(bus, dataclasses.replace(barrier, batch="b2", sessions=["s1"]))
        wait_until(lambda: len(versions) == 4, timeout=10)
        assert versions[3].version == 2
    finally:
        restarted.stop()


def test_the_trainer_keeps_a_policy_dialogs_decisions_as_the_bytes_it_received(tmp_path, bus):
    """Issue 17: a decision is kept as it came off the bus (its publisher and time included), not
    encoded again."""
    trainer = started(TrainerService(bus, settings(tmp_path, "run", train_schedule="barrier")))
    committed = collect(bus, "opal/t/trainer/committed/s1")
    try:
        sent = [encode(message, sent_ns=1000 + i, source=f"policy/p{i}")
                for i, message in enumerate(policy_dialog("s1", "learner.policy"))]
        for data, message in zip(sent, policy_dialog("s1", "learner.policy")):
            bus.publish(message.key("t"), data)
        wait_until(lambda: committed, timeout=10)
        assert sorted(trainer.labels.decisions(["s1"])) == sorted(sent)
    finally:
        trainer.stop()


def test_a_trainer_started_mid_dialog_gets_the_decisions_it_missed_from_the_recorder(tmp_path, bus):
    """A restarted trainer never heard a dialog's first decisions; at the barrier it asks the
    recorder for them (services/recorder/sessions.py) and learns from the whole episode."""
    from services.recorder.service import RecorderService
    recorder = started(RecorderService(bus, settings(tmp_path, "run")))
    versions = collect(bus, "opal/t/models/learner.policy")
    first, asking, *rest = policy_dialog("s1", "learner.policy")
    try:
        for message in (first, asking):  # no trainer runs yet
            publish(bus, message)
        wait_until(lambda: recorder.health()["recorded"] >= 2, message="the recorder heard them")
        trainer = started(TrainerService(bus, settings(tmp_path, "run", train_schedule="barrier")))
        try:
            for message in rest:
                publish(bus, message)
            publish(bus, TrainBarrier(agent="learner", batch="b1", sessions=["s1"], policy="learner.policy"))
            wait_until(lambda: versions, timeout=15)
            assert versions[0].metrics["episodes"] == 1.0
            assert trainer.health()["recovered"] == 2
        finally:
            trainer.stop()
    finally:
        recorder.stop()


def test_a_policy_barrier_waits_for_a_guess_that_comes_after_its_outcome(tmp_path, bus):
    """The SystemAct (from the policy service) and the Outcome (from the edge) race."""
    trainer = started(TrainerService(bus, settings(tmp_path, "run", train_schedule="barrier")))
    versions = collect(bus, "opal/t/models/learner.policy")
    try:
        *decisions, guessing, outcome = policy_dialog("s1", "learner.policy")
        for message in [*decisions, outcome]:
            publish(bus, message)
        publish(bus, TrainBarrier(agent="learner", batch="b1", sessions=["s1"], policy="learner.policy"))
        time.sleep(0.5)
        assert versions == []  # the guess is not in yet
        publish(bus, guessing)
        wait_until(lambda: versions, timeout=10)
        assert versions[0].metrics["episodes"] == 1.0
    finally:
        trainer.stop()


def test_a_failed_save_keeps_the_refits_pending_for_the_next_version(tmp_path, bus):
    """A full disk fails one save: the predicates it was to refit are refit by the next version,
    not kept stale from the version before (they used to be dropped before the save)."""
    trainer = started(TrainerService(bus, settings(tmp_path, "run", train_schedule="barrier")))
    versions = collect(bus, "opal/t/models/**")
    errors = collect(bus, "opal/t/errors")
    more = answered_dialog("s1")
    more = dataclasses.replace(more, state=dataclasses.replace(more.state, train_objects=list(range(6, 12)), asked=[
        Query("label", "red", True, object_id=o, label=o % 2 == 0) for o in range(6, 12)]))
    try:
        publish(bus, answered_dialog("s0"))
        publish(bus, TrainBarrier(agent="baseline", batch="b0", sessions=["s0"]))
        wait_until(lambda: versions, message="the first version")
        assert trainer.banks["baseline"].models["red"].positives == 3
        real_save = trainer.store.save
        failures = []

        def save_once_on_a_full_disk(name, model):
            if not failures:
                failures.append(name)
                raise OSError(28, "No space left on device")
            return real_save(name, model)
        trainer.store.save = save_once_on_a_full_disk
        publish(bus, more)
        publish(bus, TrainBarrier(agent="baseline", batch="b1", sessions=["s1"]))
        wait_until(lambda: any("No space left" in e.error for e in errors), message="the failed save reported")
        assert len(versions) == 1 and failures == ["baseline.classifiers"]
        publish(bus, TrainBarrier(agent="baseline", batch="b2", sessions=["s1"]))
        wait_until(lambda: len(versions) == 2, message="the next version")
        assert versions[1].version == 2 and versions[1].barrier == "b2"
        red = trainer.banks["baseline"].models["red"]
        assert (red.positives, red.negatives) == (6, 6)  # s1's labels are in: refit, not kept from v1
        assert trainer.changed["baseline"] == set()
    finally:
        trainer.stop()


def test_on_a_full_disk_the_label_store_pauses_with_one_error_and_dialogs_stay_unacknowledged(tmp_path, bus):
    """Every outcome's labels refused (each dialog on its own key) used to be a BusError each, ~6/s;
    now one for the pause. No Committed while a dialog's labels are not stored: its edge re-sends
    it, and once space is back every one is stored and acknowledged."""
    import shutil
    import threading

    from tests.test_recorder import tmpfs
    with tmpfs(tmp_path / "run", "size=2m") as run:
        trainer = started(TrainerService(bus, settings(tmp_path, "run", train_schedule="barrier")))
        errors = collect(bus, "opal/t/errors")
        committed = collect(bus, "opal/t/trainer/committed/**")
        client = DialogClient(bus, "t")
        filler = run / "filler"
        filler.write_bytes(b"\0" * shutil.disk_usage(run).free)  # the disk is full
        sessions = [f"full{i}" for i in range(4)]
        senders = [threading.Thread(target=client.report, args=(answered_dialog(s),),
                                    kwargs={"resend_s": 0.1, "timeout": 30}, daemon=True) for s in sessions]
        try:
            for sender in senders:
                sender.start()
            wait_until(lambda: trainer.labels.pause.refused >= 12, message="outcomes refused and re-sent")
            assert committed == [] and trainer.labels.count() == 0
            assert [e.error.split(":")[0] for e in errors] == ["label store paused"]
            assert "database or disk is full" in errors[0].error
            filler.unlink()  # space freed
            for sender in senders:
                sender.join(timeout=10)
            assert not any(sender.is_alive() for sender in senders)
            assert trainer.labels.finished(sessions) and trainer.labels.count("baseline") == 6 * len(sessions)
            assert sorted(c.session for c in committed) == sorted(sessions)
            assert len(errors) == 1 and trainer.health()["quieted"] >= 11
        finally:
            client.shutdown()
            trainer.stop()


def test_a_restarted_trainer_resumes_its_chapter_6_agents_from_their_checkpoints(tmp_path, bus):
    """The agent is checkpointed at its reset; a trainer restarted afterwards answers the re-sent
    reset with the same version, and the testing phase keeps the levels it had (not fresh ones)."""
    from schemas.messages import HierarchyReset
    from services.skills.hierarchy.hierarchy_checkpoint import agent_arrays
    run = dataclasses.replace(settings(tmp_path, "run"), n_objects=800)

    def reset(phase: str, seed: int) -> HierarchyReset:
        return HierarchyReset(agent="h", request=f"h/reset/{phase}", phase=phase, levels=["q", "q", "a3c"],
                              seed=seed, split_seed=0, split_fractions=[0.03, 0.03, 0.03], pretrain_epochs=1)
    versions = collect(bus, "opal/t/models/**")
    trainer = started(TrainerService(bus, run))
    try:
        publish(bus, reset("initialisation", seed=1))
        wait_until(lambda: versions, timeout=60, message="the reset's version")
        learned = {name: array.copy() for name, array in agent_arrays(trainer.learners["hierarchy"].agents["h"]).items()}
    finally:
        trainer.stop()
    assert (run.run_dir / "hierarchy" / "h.hierarchy.npz").is_file()
    restarted = started(TrainerService(bus, run))
    try:
        resumed = agent_arrays(restarted.learners["hierarchy"].agents["h"])
        assert resumed.keys() == learned.keys()
        assert all(np.array_equal(resumed[name], learned[name]) for name in learned)
        assert restarted.models == {"h.hierarchy": 1}
        publish(bus, reset("initialisation", seed=1))  # re-sent: answered again, not reset again
        wait_until(lambda: len(versions) == 2, message="the re-sent reset answered")
        assert versions[1] == versions[0]
        publish(bus, reset("testing", seed=2))  # a fresh agent would take seed 2's levels
        wait_until(lambda: len(versions) == 3, timeout=60, message="the testing reset's version")
        testing = restarted.learners["hierarchy"].agents["h"]
        assert versions[2].version == 2 and not testing.policy.decision.training
        np.testing.assert_array_equal(testing.policy.decision.parameters()[0], learned["level.decision.0"])
    finally:
        restarted.stop()


def test_the_trainer_takes_other_publishers_labels_and_skips_its_own_echo(tmp_path, bus):
    """Labels it published come back on its own subscription: stored already, not stored again (a
    transaction per echo was most of chapter 6's trainer work); anyone else's join the store."""
    from schemas.messages import Label
    trainer = started(TrainerService(bus, settings(tmp_path, "run")))
    try:
        own = Label("own-1", "baseline", "red", 4, True, "s", 0)  # as if stored when it was published
        other = Label("other-1", "baseline", "red", 3, True, "s", 0)
        bus.publish("opal/t/labels", encode(own, source=f"trainer/{trainer.instance}"))
        bus.publish("opal/t/labels", encode(other, source="trainer/elsewhere"))
        wait_until(lambda: trainer.labels.labels("baseline", "red"), timeout=10)
        time.sleep(0.2)  # the echo, handled first, changed nothing
        assert trainer.labels.labels("baseline", "red") == {3: True}
    finally:
        trainer.stop()


def test_a_description_is_heard_by_its_own_skill_only(tmp_path, bus):
    """Chapter 4's description teaches the trainer a predicate to learn; chapter 6's words are its
    attributes, learned from the dialog's outcome: the label store does not hear them."""
    from schemas.messages import HierarchyState, Understanding
    trainer = started(TrainerService(bus, settings(tmp_path, "run")))
    try:
        objects = DialogState(session="o", agent="baseline", round=1, training=True, test_objects=[1, 2],
                              train_objects=[3])
        hierarchy = dataclasses.replace(objects, session="h", agent="chapter6", kind="hierarchy",
                                        hierarchy=HierarchyState(dialog_seed="h", split="train", split_seed=0,
                                                                 split_fractions=[0.1, 0.1, 0.1]))
        publish(bus, Understanding(state=hierarchy, intent="describe", predicates=["striped"]))
        publish(bus, Understanding(state=objects, intent="describe", predicates=["round"]))
        wait_until(lambda: trainer.labels.heard("baseline"), timeout=10, message="the chapter 4 description heard")
        assert trainer.labels.heard("baseline") == ["round"] and trainer.labels.heard("chapter6") == []
        assert trainer.errors == 0
    finally:
        trainer.stop()
