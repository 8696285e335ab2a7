"""The chapter 4 experiment (section 4.5, Table 4.1): agents learn over rounds of dialogs.

Round r (1..R): active training set = fold r, active test set = fold r-1. Each dialog
draws `test_size` objects of the test fold (the target is one of them) and `train_size`
objects of the training fold (what the agent may ask about); the user describes the
target from its annotations. Every agent sees the same dialogs (a paired design), each
agent learning only from its own answers. The last round is the test round.
"""
from __future__ import annotations

import dataclasses
import math
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from scipy import stats

from schemas.messages import DialogState, ModelVersion, Outcome, TrainBarrier
from services.runtime.client import DialogClient, DialogTimeout, NotCommitted
from services.simulator.users import SimulatedUser
from services.skills.objects.labels import labels_from_dialog
from services.models.names import classifiers_model

MAX_TURNS = 30


def classifier_barrier(client: DialogClient, agent: str, batch: str, sessions: list[str], timeout: float | None = None,
                       policy: str = "", refit: bool = True) -> ModelVersion:
    """Barrier schedule: ask the trainer to retrain the agent's classifiers on the finished batch (and,
    with `policy`, to update that learned policy from its episodes; without `refit`, only to record its
    labels) and wait until the new versions are announced and every live grounding (and policy)
    instance uses them. Returns the classifiers' version."""
    request = TrainBarrier(agent=agent, batch=batch, sessions=sessions, policy=policy, refit=refit)
    expected = {classifiers_model(agent): ["grounding"], **({policy: ["policy"]} if policy else {})}
    return client.await_versions(request, batch, expected, timeout)[classifiers_model(agent)]


class Incomplete(RuntimeError):
    """The experiment gave up (the services stopped answering in time). `results` holds every dialog
    that ended, as run_experiment's; `unstored` the sessions among them whose labels no trainer stored."""

    def __init__(self, cause: BaseException, results: dict[str, list[Outcome]], unstored: list[str]):
        super().__init__(f"{cause}")
        self.cause, self.results, self.unstored = cause, results, unstored


@dataclass(frozen=True)
class RoundsConfig:
    rounds: int = 3
    dialogs_per_round: int = 40
    test_size: int = 4
    train_size: int = 8
    fold_size: int | None = 8  # objects per fold used (None: the whole fold); folds of 8, as in the thesis
    seed: int = 0
    batch_size: int = 1  # dialogs run together on the same models
    barrier: bool = True  # after each batch, wait until the models trained on it are in use
    # "dialog": the classifiers are refit after every batch; "round": after every batch the agent's
    # labels and vocabulary are updated, the classifiers refit only at the end of each round (l.663)
    retrain: str = "dialog"
    unlabeled_only: bool = False  # label queries only about (predicate, object) pairs without a label yet


# Section 4.5's protocol beside today's demo. The thesis names neither the dialogs per round
# nor the questions per dialog; Table 4.1's rates are multiples of 1/40, hence 40 dialogs.
PROTOCOLS = {
    "thesis": {"retrain": "round", "unlabeled_only": True, "dialogs_per_round": 40},
    "current": {"retrain": "dialog", "unlabeled_only": False, "dialogs_per_round": 80},
}


def protocol_config(protocol: str, **changes) -> RoundsConfig:
    """The protocol's settings; `changes` (e.g. flags given) override them."""
    return RoundsConfig(**PROTOCOLS[protocol] | changes)


@dataclass(frozen=True)
class DialogPlan:
    round: int
    index: int
    test_objects: list[int]
    train_objects: list[int]
    target: int
    description: str
    seed: int  # the dialog's seed, carried in its state


def plan_dialogs(world, config: RoundsConfig) -> list[DialogPlan]:
    folds = [fold[:config.fold_size] for fold in world.folds(config.rounds + 1)]
    needed = max(config.test_size, config.train_size)
    if min(len(fold) for fold in folds) < needed:
        raise RuntimeError(f"{config.rounds} rounds split the world's {world.n_objects} objects into {len(folds)} folds "
                           f"of {min(len(fold) for fold in folds)}, and a dialog draws {needed} objects from one: "
                           f"this protocol needs a world of at least {needed * len(folds)} objects")
    plans = []
    for r in range(1, config.rounds + 1):
        train_fold, test_fold = folds[r], folds[r - 1]
        for i in range(config.dialogs_per_round):
            rng = np.random.default_rng((config.seed, r, i))
            test = [int(o) for o in rng.choice(test_fold, config.test_size, replace=False)]
            train = [int(o) for o in rng.choice(train_fold, config.train_size, replace=False)]
            target = int(rng.choice(test))
            plans.append(DialogPlan(r, i, test, train, target, world.describe(target, rng),
                                    int(rng.integers(2**31))))
    return plans


def run_dialog(client: DialogClient, user: SimulatedUser, agent: str, plan: DialogPlan, session: str,
               training: bool, turn_timeout: float = 5.0, retries: int = 8, policy: str = "",
               phase: str = "", unlabeled_only: bool = False) -> Outcome:
    """One dialog through the bus. A turn lost to a crashed service is re-sent (services are
    stateless and labels deduplicate, so a re-sent turn is harmless). `policy`, `phase` and
    `unlabeled_only`: see DialogState."""
    rng = np.random.default_rng(plan.index)
    state = DialogState(session=session, agent=agent, round=plan.round, training=training,
                        test_objects=plan.test_objects, train_objects=plan.train_objects, seed=plan.seed,
                        policy=policy, phase=phase, unlabeled_only=unlabeled_only)
    text = plan.description
    client.open(session)
    try:
        while True:
            act = _exchange(client, state, text, turn_timeout, retries)
            if act.act == "guess" or act.state.turn >= MAX_TURNS:
                guess = act.guess if act.guess is not None else -1
                outcome = Outcome(state=act.state, target=plan.target, guess=guess, success=guess == plan.target)
                client.report(outcome)
                return outcome
            if act.act == "request":  # say it again, in other words
                text = user.describe(plan.target, rng)
            elif act.query.kind == "label":
                text = user.answer_label(act.query.predicate, act.query.object_id)
            else:
                text = user.answer_example(act.query.predicate, act.state.train_objects, rng)
            state = dataclasses.replace(act.state, turn=act.state.turn + 1)
    finally:
        client.close(session)


def _exchange(client, state, text, timeout, retries):
    for _ in range(retries):
        client.say(state, text)
        try:
            while True:
                act = client.wait_act(state.session, timeout)
                if act.state.turn == state.turn:  # drop late answers to an earlier attempt
                    return act
        except DialogTimeout:
            continue
    raise DialogTimeout(f"session {state.session} turn {state.turn}: no answer after {retries} attempts")


def run_experiment(client: DialogClient, world, agents: dict[str, str], config: RoundsConfig, run_id: str,
                   on_dialog: Callable[[str, int], None] = lambda kind, r: None) -> dict[str, list[Outcome]]:
    """agents: kind (baseline / inquisitive) -> agent name (models are scoped by that name).
    Agents run side by side, each on its own thread. An agent's dialogs run in batches of
    `batch_size` concurrent dialogs within a round; with `barrier`, the next batch starts only
    once the models updated on the previous one are in use (deterministic learning), refit as
    `retrain` says. When the services stop answering in time (DialogTimeout), Incomplete
    carries the dialogs that ended."""
    if config.retrain not in ("dialog", "round"):
        raise ValueError(f"retrain {config.retrain!r}: 'dialog' or 'round'")
    user = SimulatedUser(world)
    plans = plan_dialogs(world, config)
    batches = [range(start, min(start + config.batch_size, end))
               for end in range(config.dialogs_per_round, len(plans) + 1, config.dialogs_per_round)
               for start in range(end - config.dialogs_per_round, end, config.batch_size)]
    results: dict[str, list[Outcome]] = {kind: [] for kind in agents}
    unstored: list[str] = []
    failures: list[BaseException] = []
    lock = threading.Lock()

    def run_agent(kind: str, name: str) -> None:
        ended: dict[int, Outcome] = {}  # the current batch's dialogs that ended, by plan position

        def one(position: int) -> Outcome:
            plan = plans[position]
            session = f"{run_id}-{kind}-r{plan.round}-d{plan.index:03d}"
            try:
                outcome = run_dialog(client, user, name, plan, session, training=plan.round < config.rounds,
                                     unlabeled_only=config.unlabeled_only)
            except NotCommitted as exc:  # the dialog ended; its result stands, its labels are not stored
                ended[position] = exc.outcome
                with lock:
                    unstored.append(session)
                raise
            ended[position] = outcome
            on_dialog(kind, plan.round)
            return outcome
        try:
            with ThreadPoolExecutor(config.batch_size) as pool:
                for number, positions in enumerate(batches):
                    ended.clear()
                    try:
                        batch = list(pool.map(one, positions))
                    except BaseException:  # an experiment that gives up keeps what ended, once the rest has
                        pool.shutdown(wait=True)
                        results[kind].extend(ended[p] for p in sorted(ended))
                        raise
                    results[kind].extend(batch)  # in plan order: the experiment is deterministic
                    if config.barrier:
                        round_ends = positions[-1] % config.dialogs_per_round == config.dialogs_per_round - 1
                        classifier_barrier(client, name, f"{run_id}-{kind}-b{number:04d}",
                                           [o.state.session for o in batch], refit=config.retrain == "dialog" or round_ends)
        except BaseException as exc:
            failures.append(exc)
    threads = [threading.Thread(target=run_agent, args=item, daemon=True) for item in agents.items()]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    if failures:
        if isinstance(failures[0], DialogTimeout):
            raise Incomplete(failures[0], results, unstored)
        raise failures[0]
    return results


def relabelling_queries(outcomes: list[Outcome]) -> list[int]:
    """Per dialog (in order), its label queries about a (predicate, object) pair an earlier
    answer of the agent had labelled (what the thesis protocol never asks)."""
    labelled: set[tuple[str, int]] = set()
    counts = []
    for outcome in outcomes:
        counts.append(sum((q.predicate, q.object_id) in labelled for q in outcome.state.asked if q.kind == "label"))
        labelled |= {(label.predicate, label.object_id) for label in labels_from_dialog(outcome.state)}
    return counts


def summarize(results: dict[str, list[Outcome]], rounds: int) -> list[dict]:
    """Per agent and round: success rate, dialogs, questions and system turns (the guess included,
    "dialog length") per dialog, and the label queries that asked about a labelled pair again."""
    rows = []
    for kind, outcomes in results.items():
        relabelling = relabelling_queries(outcomes)
        for r in range(1, rounds + 1):
            ended = [(o, again) for o, again in zip(outcomes, relabelling) if o.state.round == r]

            def mean(values) -> float:
                return float(np.mean(values)) if ended else 0.0
            rows.append({"agent": kind, "round": r, "success_rate": mean([o.success for o, _ in ended]),
                         "dialogs": len(ended), "mean_questions": mean([len(o.state.asked) for o, _ in ended]),
                         "mean_length": mean([o.state.turn + 1 for o, _ in ended]),
                         "relabelling_queries": sum(again for _, again in ended)})
    return rows


def welch_last_round(results: dict[str, list[Outcome]], rounds: int, a: str, b: str) -> float:
    """Welch's t-test p-value of per-dialog success, agent b vs a, in the last round."""
    xs = [float(o.success) for o in results[a] if o.state.round == rounds]
    ys = [float(o.success) for o in results[b] if o.state.round == rounds]
    if not xs or not ys:  # an experiment that gave up before its last round
        return math.nan
    if np.var(xs) == 0 and np.var(ys) == 0:
        return 1.0 if np.mean(xs) == np.mean(ys) else 0.0
    return float(stats.ttest_ind(ys, xs, equal_var=False).pvalue)
