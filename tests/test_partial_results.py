"""Experiments over the services that give up (a service, most often the trainer, stops answering in
time) keep what finished: the ledger of batches (services/simulator/experiments/partial.py), and
each experiment's results from it, here with a fake client instead of the bus."""
from __future__ import annotations

import threading

import numpy as np
import pytest

from schemas.messages import DialogState, ModelVersion, Outcome, SystemAct
from services.runtime.settings import Settings
from services.runtime.client import DialogTimeout, NotCommitted
from services.simulator.experiments.partial import Abandoned, GaveUp, Ledger, partial_fields


def outcome(session: str, success: bool = True, asked: int = 0) -> Outcome:
    state = DialogState(session, "agent", 0, True, [1, 2], [3, 4])
    return Outcome(state=state, target=1, guess=1 if success else 2, success=success)


def test_a_batch_keeps_the_dialogs_that_ended_and_raises_the_first_failure():
    ledger = Ledger()
    batch = ledger.batch({"policy": "learned", "seed": 0}, "training", 3, 5)

    def one(i: int) -> str:
        if i == 1:  # it ended; no trainer stored its labels
            raise NotCommitted("no trainer committed the labels of s1 within 2s", outcome("s1", success=False))
        return f"dialog {i}"
    with pytest.raises(NotCommitted, match="labels of s1"):
        ledger.run(batch, one, concurrency=1, unstored=lambda i, o: f"unstored {i} {o.success}")
    # one at a time: dialog 0 ended, dialog 1 ended unstored, the rest never started
    assert batch.ended == {0: "dialog 0", 1: "unstored 1 False"} and batch.unstored == ["s1"]
    assert not batch.finished and batch.results() == ["dialog 0", "unstored 1 False"]
    assert ledger.progress() == [{"policy": "learned", "seed": 0, "phase": "training", "batch": 3, "batch_size": 5,
                                  "dialogs": 2, "ended": [0, 1]}]
    assert ledger.summary(lambda labels: labels["policy"]) == [
        "learned: training 0 batches + 2 of 5 dialogs of the next (labels of 1 dialog not stored)"]
    with pytest.raises(Abandoned):  # the experiment gave up: nothing new starts
        ledger.batch({"policy": "learned", "seed": 0}, "training", 4, 5)


def test_an_interrupted_batch_starts_no_new_dialog():
    """Ctrl-C reaches the thread waiting for the batch: the dialog under way ends, no other starts."""
    import os
    import signal
    import time
    ledger, started = Ledger(), []

    def one(i: int) -> None:
        started.append(i)
        if i == 0:
            os.kill(os.getpid(), signal.SIGINT)
            deadline = time.monotonic() + 10
            while not ledger.interrupted and time.monotonic() < deadline:
                time.sleep(0.01)
    with pytest.raises(KeyboardInterrupt):
        ledger._each(3, one, 1)
    assert started == [0] and ledger.interrupted
    with pytest.raises(Abandoned):
        ledger.batch({}, "testing", 0, 1)


def test_a_failure_that_is_not_a_timeout_is_raised_as_it_is():
    ledger = Ledger()
    with pytest.raises(ValueError):
        ledger.join([lambda: ledger.run(ledger.batch({}, "testing", 0, 1), lambda i: int("x"), 1)])
    assert ledger.failure is None


def test_when_one_part_gives_up_the_others_start_nothing_new():
    ledger = Ledger()
    b_ran, failed = threading.Event(), threading.Event()

    def no_answer() -> None:
        raise DialogTimeout("no model version for barrier a/0 within 3s")

    def stalls() -> None:
        batch = ledger.batch({"agent": "a"}, "training", 0, 2)
        ledger.run(batch, lambda i: i, 2)
        b_ran.wait(10)
        try:
            ledger.barrier(batch, no_answer)
        finally:
            failed.set()

    def carries_on() -> None:
        first = ledger.batch({"agent": "b"}, "training", 0, 2)
        ledger.run(first, lambda i: i, 2)
        b_ran.set()
        failed.wait(10)
        ledger.batch({"agent": "b"}, "training", 1, 2)  # Abandoned: a gave up
    with pytest.raises(GaveUp) as gave_up:
        ledger.join([stalls, carries_on])
    assert str(gave_up.value) == "no model version for barrier a/0 within 3s"
    fields = partial_fields(gave_up.value)
    assert fields["complete"] is False and fields["gave_up"] == str(gave_up.value)
    assert fields["unstored_label_sessions"] == []
    assert sorted(fields["progress"], key=lambda r: r["agent"]) == [
        {"agent": "a", "phase": "training", "batch": 0, "batch_size": 2, "dialogs": 2, "ended": [0, 1],
         "trained": False},
        {"agent": "b", "phase": "training", "batch": 0, "batch_size": 2, "dialogs": 2, "ended": [0, 1]}]
    assert ledger.summary(lambda labels: labels["agent"]) == ["a: training 1 batch (the last not trained)",
                                                              "b: training 1 batch"] or \
        ledger.summary(lambda labels: labels["agent"]) == ["b: training 1 batch",
                                                           "a: training 1 batch (the last not trained)"]


# -- chapter 5: `opal experiment oal-policy --bus` ------------------------------------------
class GuessingClient:
    """Answers every dialog's first turn with a guess (the first test object); `stall(what)` says
    whether the trainer stalls on a report (what: the session) or a barrier (its batch)."""

    def __init__(self, stall):
        self.stall = stall
        self.said: dict[str, DialogState] = {}
        self.lock = threading.Lock()
        self.barriers: list[str] = []

    def open(self, session): pass

    def close(self, session): pass

    def say(self, state, text):
        with self.lock:
            self.said[state.session] = state

    def wait_act(self, session, timeout):
        state = self.said[session]
        return SystemAct(state=state, act="guess", text="", guess=state.test_objects[0])

    def report(self, outcome, timeout=None):
        if self.stall(outcome.state.session):
            raise NotCommitted(f"no trainer committed the labels of {outcome.state.session} within 1s", outcome)

    def await_versions(self, request, batch, expected, timeout=None):
        if self.stall(batch):
            raise DialogTimeout(f"no model version for barrier {batch} within 1s")
        self.barriers.append(batch)
        return {name: ModelVersion(name=name, version=1, content_hash="", path="", barrier=batch) for name in expected}


@pytest.fixture(scope="module")
def objects_world(tmp_path_factory):
    from services.worlds.context import world_and_features
    world, _ = world_and_features(Settings(n_objects=300, extractor="handcrafted",
                                           cache_dir=tmp_path_factory.mktemp("cache")))
    return world


def test_oal_policy_gives_up_with_the_finished_test_batches_and_the_progress_of_every_batch(objects_world):
    from services.simulator.experiments.oal_policy import PolicyExperiment, finished_rows, run_experiment_on_bus
    config = PolicyExperiment(batch_size=3, init_batches=1, train_batches=2, test_batches=2)
    static_tested = threading.Event()

    def stall(what: str) -> bool:
        """learned: the trainer stalls on its second training barrier, once static (testing only) finished."""
        if what == "r1-static-s0-test-testing-b001":
            static_tested.set()
        return what.endswith("-learned-s0-training-b001") and static_tested.wait(10)
    client = GuessingClient(stall)
    ledger = Ledger()
    with pytest.raises(GaveUp, match="no model version for barrier r1-learned-s0-training-b001 within 1s") as exc:
        run_experiment_on_bus(client, objects_world, config, [0], "r1", concurrency=2, ledger=ledger)
    progress = {(r["policy"], r["phase"], r["batch"]): r for r in exc.value.ledger.progress()}
    assert set(progress) == {("learned", "initialisation", 0), ("learned", "training", 0),
                             ("learned", "training", 1), ("static", "testing", 0), ("static", "testing", 1)}
    assert all(r["dialogs"] == 3 and r["ended"] == [0, 1, 2] for r in progress.values())
    assert progress["learned", "training", 1]["trained"] is False and progress["learned", "training", 0]["trained"]
    rows = finished_rows(exc.value.ledger)  # the static policy's test batches only: the learned one never tested
    assert [(row["policy"], row["dialogs"]) for row in rows] == [("static", 6)]
    assert rows[0]["avg_dialog_length"] == 1.0 and rows[0]["p_vs_static"] is None

    complete = Ledger()  # the same experiment, the trainer never stalling: every row, as before
    rows = run_experiment_on_bus(GuessingClient(lambda what: False), objects_world, config, [0], "r2", 2,
                                 ledger=complete)
    assert [(row["policy"], row["dialogs"]) for row in rows] == [("learned", 6), ("static", 6)]
    assert len(complete.progress()) == 1 + 2 + 2 + 2 and all(b.finished for b in complete.batches)


def test_oal_policy_keeps_the_outcome_of_a_dialog_whose_labels_were_not_stored(objects_world):
    from services.simulator.experiments.oal_policy import PolicyExperiment, finished_rows, run_experiment_on_bus
    config = PolicyExperiment(batch_size=2, init_batches=1, train_batches=1, test_batches=1)
    stalled = "r3-static-s0-test-test0-d001"
    with pytest.raises(GaveUp, match=f"labels of {stalled}") as exc:
        run_experiment_on_bus(GuessingClient(lambda what: what == stalled), objects_world, config, [0], "r3", 1)
    fields = partial_fields(exc.value)
    assert fields["unstored_label_sessions"] == [stalled]
    static = [r for r in fields["progress"] if r["policy"] == "static"]
    assert static == [{"policy": "static", "seed": 0, "phase": "testing", "batch": 0, "batch_size": 2, "dialogs": 2,
                       "ended": [0, 1]}]  # ended, both: its outcome stands; no barrier was asked for
    assert [row["policy"] for row in finished_rows(exc.value.ledger)][-1] == "static"


# -- chapter 6: `opal experiment hierarchical --bus` -----------------------------------------
def test_hierarchical_gives_up_with_the_conditions_whose_test_batches_all_finished(monkeypatch):
    from services.skills.hierarchy.hierarchical_learned import Condition
    from services.simulator.experiments import hierarchical
    from services.simulator.experiments.hierarchical import (DialogSettings, HierarchicalDialog,
                                                             HierarchicalExperiment, condition_labels,
                                                             finished_testing, result_rows, run_condition_on_bus)

    def dialog(client, world, labels, pools, config, agent, phase, split, seed, session, sensitive):
        number, i = map(int, seed.split("/")[2:])
        return HierarchicalDialog(success=i % 2 == 0, turns=2 + i, reward=0.0, target_retrieved=True,
                                  clarifications=1, label_queries=0, example_queries=1, labels=[], described=[0],
                                  target=100 * number + i)
    monkeypatch.setattr(hierarchical, "run_dialog_on_bus", dialog)

    static_tested = threading.Event()

    class Trainer:
        """Stalls on `stalls_on` once the static condition's last test batch was learned from."""

        def __init__(self, stalls_on):
            self.stalls_on = stalls_on

        def await_versions(self, request, batch, expected, timeout=None):
            if request.agent == "h1-static-static-static" and batch == "0/testing/1":
                static_tested.set()
            if batch in self.stalls_on and static_tested.wait(10):
                raise DialogTimeout(f"no model version for barrier {batch} within 1s")
            return {}
    config = HierarchicalExperiment(batch_size=2, init_batches=1, train_batches=1, test_batches=2,
                                    dialog=DialogSettings(active_images=10))
    learned, static = Condition("q", "q", "q"), Condition()
    runs = [(learned, False), (static, False)]
    ledger = Ledger()
    # the learned agent's reset for testing never comes; static tests both batches
    client = Trainer({"h1-q-q-q/reset/testing"})
    with pytest.raises(GaveUp, match="barrier h1-q-q-q/reset/testing"):
        ledger.join([lambda c=c: run_condition_on_bus(client, None, None, None, config, c, "h1", [], 2, ledger=ledger,
                                                      recorded_as=condition_labels(c)) for c, _ in runs])
    progress = ledger.progress()
    assert {(r["decision"], r["phase"], r["batch"], r["trained"]) for r in progress} == {
        ("q", "initialisation", 0, True), ("q", "training", 0, True), ("static", "testing", 0, True),
        ("static", "testing", 1, True)}
    results = finished_testing(ledger, runs)
    assert [len(b) for b in results.values()] == [0, 2]
    rows, batches = result_rows(results, config.test_batches)
    assert [(r["decision"], r["dialogs"], r["success_rate"]) for r in rows] == [("static", 2, 0.5)]
    assert [(b["decision"], b["batch"], b["outcomes"]) for b in batches] == [
        ("static", 1, [[0, 2, True], [1, 3, False]]), ("static", 2, [[100, 2, True], [101, 3, False]])]
    # a condition stopped in its test phase lists the test batch that finished, without a row (no final batch)
    partly = {(static, False): results[static, False][:1]}
    rows, batches = result_rows(partly, config.test_batches)
    assert rows == [] and [b["batch"] for b in batches] == [1]


# -- chapter 3: `opal experiment commands --bus` ---------------------------------------------
class CommandServices:
    """The services' pure functions composed in process (commands.in_process_turn) behind the
    client's interface; the trainer announces the seed parser and stalls on `stalls_on` (a batch
    id or a session)."""

    def __init__(self, domain, stalls_on: set[str]):
        from services.skills.commands.command_parser import seed_parser
        from services.skills.commands.command_ktdq import CommandPolicy
        from services.simulator.experiments.commands import CommandAgent, in_process_turn, split_goals
        train_goals, _ = split_goals(domain.world, 0)
        self.parser, _ = seed_parser(domain.world, train_goals)
        self.take = in_process_turn(domain, CommandAgent(self.parser, CommandPolicy(), static=True))
        self.stalls_on, self.acts, self.lock = stalls_on, {}, threading.Lock()
        self.bus, self.ns = None, "fake"

    def open(self, session): pass

    def close(self, session): pass

    def say(self, state, text):
        from schemas.messages import UserTurn
        act = self.take(UserTurn(state=state, text=text))
        with self.lock:
            self.acts[state.session] = act

    def wait_act(self, session, timeout):
        return self.acts[session]

    def report(self, outcome, timeout=None):
        if outcome.state.session in self.stalls_on:
            raise NotCommitted(f"no trainer committed the labels of {outcome.state.session} within 1s", outcome)

    def await_versions(self, request, batch, expected, timeout=None):
        if batch in self.stalls_on:
            raise DialogTimeout(f"no model version for barrier {batch} within 1s")
        return {name: ModelVersion(name=name, version=1, content_hash="", path="", barrier=batch,
                                   metrics={"seed_pairs": 5, "policy_agreement": 0.5}) for name in expected}

    def fetch_verified(self, announced, bus, ns, load):  # the model store
        return self.parser


def test_commands_gives_up_with_the_agents_that_finished_and_the_batches_of_the_one_that_did_not(monkeypatch):
    from services.simulator.experiments import commands
    from services.simulator.experiments.commands import (CommandDomain, CommandExperiment, OfficeWorld,
                                                         results_document, run_on_services)
    # parser recall on held-out commands is not what is tested here, and parsing them takes seconds
    monkeypatch.setattr(commands, "recall", lambda parser, kb, commands, k: np.ones(len(commands)))
    domain = CommandDomain(OfficeWorld.load())
    config = CommandExperiment(batches=2, batch_size=3, test_dialogs=1, heldout_commands=2, imitation_dialogs=1,
                               agents=("initial", "dialog"))
    # "initial" finishes; "dialog" ends its first batch, and one of its second batch's dialogs ends unstored
    services = CommandServices(domain, {"c1-dialog-b001-d0001"})
    ledger, results = Ledger(), {}
    with pytest.raises(GaveUp, match="labels of c1-dialog-b001-d0001") as exc:
        run_on_services(services, services, domain, config, "c1", 1, ledger=ledger, results=results)
    document = results_document(config, results, True, ledger.progress(), exc.value)
    assert document["complete"] is False and "labels of c1-dialog-b001-d0001" in document["gave_up"]
    assert [row["agent"] for row in document["rows"]] == ["initial"] and list(document["test_dialogs"]) == ["initial"]
    assert len(document["test_dialogs"]["initial"]) == 1 and document["setup"]["seed_pairs"] == 5
    assert document["unstored_label_sessions"] == ["c1-dialog-b001-d0001"]
    dialog = [(r["phase"], r["batch"], r["dialogs"], r.get("trained")) for r in document["progress"]
              if r["agent"] == "dialog"]
    assert dialog == [("training", 0, 3, True), ("training", 1, 2, None)]  # dialog 0 and the unstored one
    assert [r["ended"] for r in document["progress"] if r["agent"] == "dialog"] == [[0, 1, 2], [0, 1]]
    assert [(r["phase"], r.get("beam_size"), r["dialogs"]) for r in document["progress"] if r["agent"] == "initial"] \
        == [("training", None, 3), ("training", None, 3), ("testing", 10, 1), ("testing", 1, 1)]


def test_commands_that_give_up_before_the_setup_say_nothing_finished():
    from services.simulator.experiments.commands import (CommandDomain, CommandExperiment, OfficeWorld,
                                                         results_document, run_on_services)
    domain = CommandDomain(OfficeWorld.load())
    config = CommandExperiment(batches=1, batch_size=2, test_dialogs=1, heldout_commands=2, imitation_dialogs=2,
                               agents=("initial",))
    services = CommandServices(domain, {"c2-imitation/reset"})
    ledger, results = Ledger(), {}
    with pytest.raises(GaveUp, match="barrier c2-imitation/reset within 1s") as exc:
        run_on_services(services, services, domain, config, "c2", 1, ledger=ledger, results=results)
    document = results_document(config, results, True, ledger.progress(), exc.value)
    assert {k: document[k] for k in ("complete", "setup", "rows", "test_dialogs", "progress")} == {
        "complete": False, "setup": None, "rows": [], "test_dialogs": {}, "progress": []}
    assert document["config"]["imitation_dialogs"] == 2


@pytest.mark.parametrize("experiment", ["oal-policy", "hierarchical", "commands"])
def test_each_experiment_over_the_bus_takes_a_trainer_timeout(experiment):
    from services.cli import build_parser
    parser = build_parser()
    assert parser.parse_args(["experiment", experiment, "--bus"]).trainer_timeout == 600.0  # the demo's default
    assert parser.parse_args(["experiment", experiment, "--bus", "--trainer-timeout", "3"]).trainer_timeout == 3.0
