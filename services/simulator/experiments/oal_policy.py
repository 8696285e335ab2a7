"""Chapter 5's experiment, in one process (section 5.5): a dialog policy learns when to ask
which opportunistic question and when to guess.

The MDP (section 5.4.2): a state is the dialog so far (the active objects, the
description's predicates, the current classifiers); the actions are the guess and the
candidate queries of a beam (section 5.4.3, `services/skills/objects/beam.py`); rewards +200
for a correct guess, -100 for a wrong one, -1 per query (`Rewards`), and after `max_turns`
the guess is forced. Grounding confidence C(p) is the F1 of cross-validated decisions
(section 5.4.1). The user is simulated from the world's annotations.

Phases, each of batches of dialogs; after every batch the classifiers are retrained on the
labels acquired so far and a learning policy is updated from the batch's episodes:
  initialisation  static-policy dialogs; the learned policy is updated from them,
  training        the learned policy, on-policy,
  testing         the policy frozen, the classifiers reset, on objects whose predicates the
                  policy never saw (the policy-test split).
"""
from __future__ import annotations

import dataclasses
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from scipy import stats

from schemas.messages import Candidates, DialogState, Outcome, Query, Understanding
from services.skills.objects.classifiers import ClassifierBank, PredicateModel, Usage, fit_labels
from services.skills.objects.stages import ground
from services.worlds.predicates import extract_predicates
from services.learners import make_learner
from services.learners.actor_critic import ActorCritic
from services.skills.objects.oal import LEARNING_RATE, DialogLimits, StaticPolicy
from services.skills.objects.reinforce import DIM, FEATURE_NAMES, Episode, ReinforcePolicy, Rewards, Step, action_features
from services.runtime.settings import Settings
from services.skills.objects.beam import BeamSettings, select_beam
from services.skills.objects.features import GUESS_FEATURES, QUERY_FEATURES
from services.search.neighbours import ObjectIndex
from services.simulator.experiments.oal_rounds import DialogPlan, classifier_barrier
from services.simulator.experiments.oal_rounds import run_dialog as run_bus_dialog
from services.simulator.experiments.partial import GaveUp, Ledger, partial_fields, write_results
from services.simulator.experiments.reproduce import welch_p
from services.simulator.users import SimulatedUser
from services.models.names import policy_model

# chapter 5's learners (--learner, l.785): REINFORCE, and the registry's others with their settings
VALUE_LEARNERS = {"q": ("linear-q", {"learning_rate": 0.05, "gamma": 1.0}),
                  "ktdq": ("ktdq", {"gamma": 1.0, "process_noise": 1e-4, "observation_noise": 0.1}),
                  "actor-critic": ("linear-actor-critic", {"state_dim": DIM, "critic_rate": 0.05, "gamma": 1.0}),
                  "a3c": ("linear-actor-critic", {"state_dim": DIM, "critic_rate": 0.05, "gamma": 1.0})}
LEARNERS = ("reinforce", *VALUE_LEARNERS)


@dataclass(frozen=True)
class PolicyExperiment:
    batch_size: int = 100
    init_batches: int = 2
    train_batches: int = 4
    test_batches: int = 2
    max_turns: int = DialogLimits.max_turns
    static_queries: int = DialogLimits.static_queries
    train_objects: int = 8
    test_objects: int = 4
    min_objects_per_predicate: int = 20  # predicates rarer than this are not used to split
    rewards: Rewards = Rewards()
    beam: BeamSettings = BeamSettings()
    seed: int = 0
    retrain_in_dialog: bool = False  # refit an asked predicate at once, so a query can help its own guess
    query_credit: float = 0.0  # > 0: credit queries with the F1 their labels add at the batch's retrain
    reset_before_training: bool = False  # the training phase starts without classifiers (l.866)
    average_gradient: bool = False  # REINFORCE steps along the batch's mean gradient, not its sum
    learning_rate: float = LEARNING_RATE  # REINFORCE's step size (the other learners keep theirs)
    phase_streams: bool = False  # each phase's dialogs drawn from (seed, phase), so static runs the test phase only
    val_objects: float = 0.0  # > 0: a policy-val side of at most this fraction of the objects, for choosing
    report_final_batch: bool = False  # the table reports the final test batch (l.871-873), not all of them

    @property
    def phases(self) -> list[tuple[str, int]]:
        return [("initialisation", self.init_batches), ("training", self.train_batches), ("testing", self.test_batches)]


# The thesis' protocol (sections 5.5-5.6) and today's defaults. REINFORCE's step size was chosen
# on policy_val dialogs (`--select --grid-rates 0.03,0.1`, 30 dialogs a batch, seeds 0-1:
# val success 0.52 against 0.32; docs/chapter5.md); the rewards are the thesis' best (l.758).
THESIS_LEARNING_RATE = 0.03
PROTOCOLS = {
    "current": PolicyExperiment(),
    "thesis": PolicyExperiment(
        init_batches=10, train_batches=10, test_batches=10, batch_size=100,  # l.871
        static_queries=15,  # Table 5.1: the static policy's 16 turns
        # l.757: "query actions transition the agent to a new state as one of the classifiers gets updated"
        retrain_in_dialog=True,
        reset_before_training=True,  # l.866 (training) and l.868 (testing): start without classifiers
        average_gradient=True, learning_rate=THESIS_LEARNING_RATE, rewards=Rewards(200.0, -100.0, -1.0),  # l.758
        phase_streams=True, val_objects=0.15, report_final_batch=True),  # l.856, 871-873: the final test batch
}


def split_by_predicates(world, config: PolicyExperiment) -> dict[str, dict[str, np.ndarray]]:
    """Section 5.5: frequent predicates are assigned to policy-test in random order; objects
    with a test predicate go to policy-test; each side split 60/40 into classifier-train and
    -test pools. The thesis assigns half the predicates (Visual Genome's labels are sparse);
    here predicates are added only while policy-test holds at most half the objects, so a
    densely annotated world (every tabletop object has 8 attributes) keeps both sides.
    With `config.val_objects`, the other frequent predicates are assigned in turn to a
    policy-val side (objects with one of them and no test predicate) while it holds at most
    that fraction of the objects: the dialogs on which the learning rate and rewards are chosen."""
    rng = np.random.default_rng(config.seed)
    has = {a: np.array([world.has(o, a) for o in range(world.n_objects)]) for a in world.attributes}
    frequent = [a for a in world.attributes if has[a].sum() >= config.min_objects_per_predicate]
    order = rng.permutation(frequent)
    test_side = np.zeros(world.n_objects, dtype=bool)
    for predicate in order[: len(frequent) // 2]:
        if (test_side | has[predicate]).mean() <= 0.5:
            test_side |= has[predicate]
    val_side = np.zeros(world.n_objects, dtype=bool)
    if config.val_objects > 0:
        for predicate in order[len(frequent) // 2:]:
            if ((val_side | has[predicate]) & ~test_side).mean() <= config.val_objects:
                val_side |= has[predicate] & ~test_side
    sides = [("policy-train", np.flatnonzero(~test_side & ~val_side)), ("policy-test", np.flatnonzero(test_side))]
    if val_side.any():
        sides.append(("policy-val", np.flatnonzero(val_side)))
    split = {}
    for side, members in sides:
        members = rng.permutation(members)
        cut = int(0.6 * len(members))
        split[side] = {"classifier-train": members[:cut], "classifier-test": members[cut:]}
    return split


@dataclass
class Knowledge:
    """What the agent has learned: labels, heard predicates, how its dialogs used them, and the
    classifiers fit on the labels."""

    features: np.ndarray
    contexts: dict
    index: ObjectIndex
    labels: dict[str, dict[int, bool]] = field(default_factory=dict)
    heard: list[str] = field(default_factory=list)
    usage: dict[str, Usage] = field(default_factory=dict)
    dialogs: int = 0
    bank: ClassifierBank | None = None
    lock: threading.Lock = field(default_factory=threading.Lock)  # A3C's workers share the knowledge
    fitted: dict = field(default_factory=dict)  # (predicate, seed) -> (its labels when fit, the model)

    def fit(self, predicate: str, seed: int) -> PredicateModel:
        """The predicate's classifier on its labels so far; refit only when they changed (a fit is
        deterministic in the labels and the seed, and most predicates get no new label in a batch)."""
        labels = self.labels.get(predicate, {})
        known = self.fitted.get((predicate, seed))
        if known is not None and known[0] == labels:
            return known[1]
        model = fit_labels(predicate, labels, self.features, self.contexts, seed, confidence="f1")
        self.fitted[predicate, seed] = (dict(labels), model)
        return model

    def retrain(self, seed: int) -> None:
        self.bank = ClassifierBank({p: self.fit(p, seed) for p in self.heard}, self.features.shape[1], self.contexts,
                                   dict(self.usage), self.dialogs)

    # The bank's dict of models is replaced, never changed in place, so a dialog grounding on
    # another thread never sees it change under it.
    def hear(self, predicates: list[str]) -> None:
        """Predicates of a description: heard from now on, without a classifier until labelled."""
        with self.lock:
            new = [p for p in dict.fromkeys(predicates) if p not in self.heard]
            self.heard += new
            if new:
                self.bank.models = {**self.bank.models, **{p: PredicateModel(p, 0, 0) for p in new
                                                           if p not in self.bank.models}}

    def learn(self, labels: list[tuple[str, int, bool]], seed: int | None = None) -> None:
        """Add labels; with a seed, refit their predicates now (retrain_in_dialog)."""
        with self.lock:
            for predicate, obj, value in labels:
                self.labels.setdefault(predicate, {})[obj] = value
                if predicate not in self.heard:
                    self.heard.append(predicate)
            if seed is not None:
                refit = {p: self.fit(p, seed) for p in {p for p, _, _ in labels}}
                self.bank.models = {**self.bank.models, **refit}

    def record_dialog(self, description: list[str], success: bool) -> None:
        with self.lock:
            self.dialogs += 1
            for predicate in set(description):
                used = self.usage.get(predicate, Usage())
                self.usage[predicate] = Usage(used.dialogs + 1, used.successes + int(success))


class LearnedPolicy:
    """A learner over f(s, a): REINFORCE (default), Q-learning, KTD-Q or actor-critic, updated
    from each batch's episodes, or A3C (actor-critic updated by asynchronous workers). `ablate` zeroes a feature group ("guess", "query") or one feature.
    Value learners see rewards scaled by REWARD_SCALE (+-200 would swamp linear estimates)."""

    REWARD_SCALE = 0.01
    A3C_WORKERS = 4
    workers = 0  # > 0: training batches run by this many asynchronous workers (A3C)

    def __init__(self, ablate: str | None = None, learner: str = "reinforce", learning_rate: float = LEARNING_RATE,
                 average_gradient: bool = False):
        self.kind = learner
        if learner == "reinforce":
            self.learner = ReinforcePolicy(learning_rate=learning_rate, average=average_gradient)
        elif learner in VALUE_LEARNERS:
            name, settings = VALUE_LEARNERS[learner]
            actor = {"actor_rate": learning_rate} if name == "linear-actor-critic" else {}  # the actor's step is the policy's
            self.learner = make_learner(name, DIM, **settings, **actor)
            self.workers = self.A3C_WORKERS if learner == "a3c" else 0
        else:
            raise ValueError(f"unknown learner {learner!r}; choose from {', '.join(LEARNERS)}")
        if ablate == "guess":
            self.mask_out = [FEATURE_NAMES.index(n) for n in GUESS_FEATURES]
        elif ablate == "query":
            self.mask_out = [FEATURE_NAMES.index(n) for n in QUERY_FEATURES]
        elif ablate is not None:
            self.mask_out = [FEATURE_NAMES.index(ablate)]
        else:
            self.mask_out = []

    def masked(self, features: np.ndarray) -> np.ndarray:
        features = features.copy()
        features[:, self.mask_out] = 0.0
        return features

    def choose(self, candidates: Candidates, features: np.ndarray, asked: int, rng: np.random.Generator) -> int:
        return self.learner.act(self.masked(features), rng)

    def update(self, episodes: list[Episode]) -> None:
        masked = [Episode([dataclasses.replace(s, action_features=self.masked(s.action_features)) for s in e.steps])
                  for e in episodes]
        if self.kind == "reinforce":
            self.learner.update(masked)
            return
        for episode in masked:  # value learners: one TD transition per step
            for t, step in enumerate(episode.steps):
                following = episode.steps[t + 1].action_features if t + 1 < len(episode.steps) else None
                reward = step.reward * self.REWARD_SCALE
                if isinstance(self.learner, ActorCritic):  # the state's features: the guess row
                    self.learner.update(step.action_features[0], step.action_features, step.chosen, reward,
                                        None if following is None else following[0])
                else:
                    self.learner.update(step.action_features[step.chosen], reward, following)


def candidates_now(knowledge: Knowledge, state: DialogState, config: PolicyExperiment,
                   rng: np.random.Generator, known: dict | None = None) -> Candidates:
    """The state as the policy sees it: grounding, guess features and the beam of queries
    (`known`: the dialog's predicate descriptions so far, see `ground`)."""
    grounding = ground(Understanding(state=state, intent="describe", predicates=state.description),
                       knowledge.bank, knowledge.features, {}, knowledge.index, known)
    return select_beam(grounding, rng, config.beam)


@dataclass
class DialogResult:
    success: bool
    turns: int
    episode: Episode
    labels: list[tuple[str, int, bool]]  # (predicate, object, value) from the user's answers
    queried: list[tuple[str, float]]  # per query step: its predicate and that predicate's C(p) when asked


def run_dialog(world, user: SimulatedUser, knowledge: Knowledge, policy, pools: dict, config: PolicyExperiment,
               rng: np.random.Generator) -> DialogResult:
    """One episode."""
    train = [int(o) for o in rng.choice(pools["classifier-train"], config.train_objects, replace=False)]
    test = [int(o) for o in rng.choice(pools["classifier-test"], config.test_objects, replace=False)]
    target = int(rng.choice(test))
    description = extract_predicates(user.describe(target, rng))
    knowledge.hear(description)
    state = DialogState(session="in-process", agent="policy", round=0, training=True, test_objects=test,
                        train_objects=train, description=description, seed=int(rng.integers(2**31)))
    episode, labels, asked, queried, known = Episode(), [], [], [], {}
    for turn in range(config.max_turns + 1):
        state = dataclasses.replace(state, turn=turn, asked=asked)
        candidates = candidates_now(knowledge, state, config, rng, known)
        features = action_features(candidates)
        choice = 0 if turn == config.max_turns else policy.choose(candidates, features, len(asked), rng)
        if choice == 0:
            success = candidates.guess == target
            episode.steps.append(Step(features, 0, config.rewards.correct if success else config.rewards.wrong))
            knowledge.record_dialog(description, success)
            return DialogResult(success, turn + 1, episode, labels, queried)
        query = candidates.queries[choice - 1]
        queried.append((query.predicate, knowledge.bank.kappa(query.predicate)))
        asked = asked + [Query(kind=query.kind, predicate=query.predicate, on_topic=query.on_topic,
                               object_id=query.object_id)]
        if query.kind == "label":
            answered = [(query.predicate, query.object_id, user.applies(query.predicate, query.object_id))]
        else:
            fitting = [o for o in train if user.applies(query.predicate, o)]
            answered = [(query.predicate, int(rng.choice(fitting)), True)] if fitting else \
                [(query.predicate, o, False) for o in train]
        labels += answered
        if config.retrain_in_dialog:
            knowledge.learn(answered, seed=config.seed)
        episode.steps.append(Step(features, choice, config.rewards.query))
    raise AssertionError("unreachable: the last turn forces a guess")


def credited(dialog: DialogResult, retrained: ClassifierBank, credit: float) -> Episode:
    """The episode, each query's reward raised by credit * (C(p) after the batch's retrain - C(p)
    when asked): the later value of the labels it got, which the episode's own rewards miss."""
    if not credit:
        return dialog.episode
    steps = list(dialog.episode.steps)
    for t, (predicate, before) in enumerate(dialog.queried):
        steps[t] = dataclasses.replace(steps[t], reward=steps[t].reward + credit * (retrained.kappa(predicate) - before))
    return Episode(steps)


def run_batch_asynchronously(world, user: SimulatedUser, knowledge: Knowledge, policy, pools: dict,
                             config: PolicyExperiment, seed: tuple, on_dialog=lambda: None) -> list[tuple[bool, int]]:
    """A3C (section 2.7.5): `policy.workers` threads share the batch's dialogs, each with its own
    random stream, and each updates the shared actor-critic after every one of its dialogs."""
    def work(worker: int) -> list[tuple[bool, int]]:
        rng = np.random.default_rng((*seed, worker))
        done = []
        for _ in range(worker, config.batch_size, policy.workers):  # this worker's share
            result = run_dialog(world, user, knowledge, policy, pools, config, rng)
            policy.update([result.episode])
            knowledge.learn(result.labels)
            done.append((result.success, result.turns))
            on_dialog()
        return done
    with ThreadPoolExecutor(policy.workers) as pool:
        return [outcome for done in pool.map(work, range(policy.workers)) for outcome in done]


def run_condition(world, features, contexts, policy, config: PolicyExperiment, split, seed: int,
                  on_dialog=lambda: None, test_side: str = "policy-test") -> dict:
    """Initialisation (static dialogs), training and testing phases for one policy: each phase's
    outcomes (success, dialog length), batch after batch. The testing phase starts without
    classifiers (l.868), the training phase too with `config.reset_before_training` (l.866).
    With `config.phase_streams` each phase draws its dialogs from (seed, phase), and the static
    policy, which learns nothing and is tested without classifiers, runs the testing phase only.
    `test_side`: "policy-val" when choosing the learning rate and rewards."""
    rng = np.random.default_rng(seed)
    user = SimulatedUser(world)
    static = StaticPolicy(config.static_queries)
    index = ObjectIndex(features)
    knowledge = Knowledge(features, contexts, index)
    knowledge.retrain(seed)
    sides = {"initialisation": "policy-train", "training": "policy-train", "testing": test_side}
    results = {}
    for number, (phase, batches) in enumerate(config.phases):
        acting = static if phase == "initialisation" else policy
        if config.phase_streams:
            rng = np.random.default_rng((seed, number))
            if isinstance(policy, StaticPolicy) and phase != "testing":
                results[phase] = []
                continue
        if phase == "testing" or (phase == "training" and config.reset_before_training):
            knowledge = Knowledge(features, contexts, index)  # classifiers reset to none
            knowledge.retrain(seed)
        outcomes = []
        for batch in range(batches):
            if phase == "training" and getattr(policy, "workers", 0):
                outcomes += run_batch_asynchronously(world, user, knowledge, policy, split[sides[phase]], config,
                                                     (seed, batch), on_dialog)
                knowledge.retrain(seed)
                continue
            dialogs = []
            for _ in range(config.batch_size):
                dialogs.append(run_dialog(world, user, knowledge, acting, split[sides[phase]], config, rng))
                outcomes.append((dialogs[-1].success, dialogs[-1].turns))
                on_dialog()
                knowledge.learn(dialogs[-1].labels)
            knowledge.retrain(seed)
            if phase != "testing" and hasattr(policy, "update"):
                policy.update([credited(d, knowledge.bank, config.query_credit) for d in dialogs])
        results[phase] = outcomes
        if isinstance(getattr(policy, "learner", None), ReinforcePolicy):  # what the policy learned, by feature
            results.setdefault("weights", {})[phase] = dict(zip(FEATURE_NAMES, policy.learner.theta.tolist()))
    return results


def policy_for(condition: str, config: PolicyExperiment, learner: str = "reinforce"):
    """The acting policy of a condition: "static", "learned", or "-<group or feature>" (ablated)."""
    if condition == "static":
        return StaticPolicy(config.static_queries)
    rate = config.learning_rate if learner == "reinforce" else LEARNING_RATE  # the protocols set REINFORCE's
    return LearnedPolicy(None if condition == "learned" else condition.lstrip("-"), learner, rate,
                         config.average_gradient)


def batches_of(outcomes: list, size: int) -> list[list]:
    return [outcomes[i:i + size] for i in range(0, len(outcomes), size)]


def summarise(outcomes: list[tuple[bool, int]]) -> dict:
    successes = int(sum(s for s, _ in outcomes))
    interval = stats.binomtest(successes, len(outcomes)).proportion_ci(0.95, method="wilson")
    return {"success_rate": successes / len(outcomes), "success_ci95": [float(interval.low), float(interval.high)],
            "avg_dialog_length": float(np.mean([t for _, t in outcomes])), "dialogs": len(outcomes)}


def run_experiment(world, features, contexts, config: PolicyExperiment, conditions: list[str],
                   seeds: list[int], learner: str = "reinforce", on_dialog=lambda: None) -> list[dict]:
    """Test-phase rows per condition ("static", "learned", "-guess", "-query", "-<feature>"),
    over seeds, with Welch's t-test of success against the static policy: the final test batch
    with `config.report_final_batch`, else every test batch pooled."""
    split = split_by_predicates(world, config)
    phases = {condition: [run_condition(world, features, contexts, policy_for(condition, config, learner), config,
                                        split, seed, on_dialog) for seed in seeds] for condition in conditions}
    return table_rows(reported(phases, config))


def reported(phases: dict[str, list[dict]], config: PolicyExperiment) -> dict[str, list[list]]:
    """Per condition and seed, the test outcomes the table reports."""
    return {condition: [batches_of(seed["testing"], config.batch_size)[-1] if config.report_final_batch
                        else seed["testing"] for seed in seeds] for condition, seeds in phases.items()}


def table_rows(by_seed: dict[str, list[list[tuple[bool, int]]]]) -> list[dict]:
    """results.json rows: each condition's test-phase outcomes pooled over seeds, with Welch's
    t-test against static, and each seed's success rate."""
    static = [float(s) for outcomes in by_seed.get("static", []) for s, _ in outcomes]
    rows = []
    for condition, seeds in by_seed.items():
        pooled = [outcome for outcomes in seeds for outcome in outcomes]
        successes = [float(s) for s, _ in pooled]
        p = welch_p(successes, static) if condition != "static" and static else None
        rows.append({"policy": condition, **summarise(pooled), "p_vs_static": p,
                     "success_by_seed": [float(np.mean([s for s, _ in outcomes])) for outcomes in seeds]})
    return rows


# -- the same experiment over the services (--bus) ------------------------------
PHASES = ("initialisation", "training", "testing")
BUS_CONDITIONS = ("learned", "static")


def plan_batch(world, pools: dict, config: PolicyExperiment, seed: int, phase: str, batch: int) -> list[DialogPlan]:
    """A batch's dialogs, drawn from (seed, phase, batch) alone: both conditions see the same test dialogs."""
    rng = np.random.default_rng((seed, PHASES.index(phase), batch))
    plans = []
    for i in range(config.batch_size):
        train = [int(o) for o in rng.choice(pools["classifier-train"], config.train_objects, replace=False)]
        test = [int(o) for o in rng.choice(pools["classifier-test"], config.test_objects, replace=False)]
        target = int(rng.choice(test))
        plans.append(DialogPlan(0, i, test, train, target, world.describe(target, rng), int(rng.integers(2**31))))
    return plans


def run_condition_on_bus(client, world, split, config: PolicyExperiment, condition: str, seed: int, run_id: str,
                         concurrency: int = 8, on_dialog=lambda: None, ledger: Ledger | None = None
                         ) -> dict[str, list[tuple[bool, int]]]:
    """The phases of `run_condition` through the services: the policy service acts (the learned
    policy with the weights the trainer last announced), the trainer updates the policy from the
    batch's logged episodes at each barrier. The static policy learns nothing, so it runs the
    testing phase only. Every batch is recorded in `ledger` as it goes."""
    ledger = ledger or Ledger()
    agent = f"{run_id}-{condition}-s{seed}"
    policy = "static" if condition == "static" else policy_model(agent)
    user = SimulatedUser(world)
    phases = [("initialisation", "policy-train", config.init_batches), ("training", "policy-train", config.train_batches),
              ("testing", "policy-test", config.test_batches)]
    results = {}
    for phase, side, batches in phases:
        if condition == "static" and phase != "testing":
            continue
        name = f"{agent}-test" if phase == "testing" else agent  # testing: classifiers reset to none
        learns = policy != "static" and phase != "testing"
        outcomes = []
        for number in range(batches):
            plans = plan_batch(world, split[side], config, seed, phase, number)
            batch = ledger.batch({"policy": condition, "seed": seed}, phase, number, len(plans))
            sessions = [f"{name}-{phase[:4]}{number}-d{plan.index:03d}" for plan in plans]

            def one(i: int) -> tuple[bool, int]:
                outcome = run_bus_dialog(client, user, name, plans[i], sessions[i], training=phase != "testing",
                                         policy=policy, phase=phase)
                on_dialog()
                return dialog_outcome(outcome)
            outcomes += ledger.run(batch, one, concurrency, lambda i, outcome: dialog_outcome(outcome))
            ledger.barrier(batch, lambda: classifier_barrier(client, name, f"{name}-{phase}-b{number:03d}", sessions,
                                                             policy=policy if learns else ""))
        results[phase] = outcomes
    return results


def dialog_outcome(outcome: Outcome) -> tuple[bool, int]:
    """(success, dialog length): the questions asked and the guess."""
    return outcome.success, len(outcome.state.asked) + 1


def run_experiment_on_bus(client, world, config: PolicyExperiment, seeds: list[int], run_id: str,
                          concurrency: int = 8, on_dialog=lambda: None, ledger: Ledger | None = None) -> list[dict]:
    """Table 5.1's learned and static rows over the services; conditions and seeds run side by side.
    GaveUp (with the ledger of what finished) when a service stops answering in time."""
    ledger = ledger or Ledger()
    split = split_by_predicates(world, config)
    jobs = [(condition, seed) for condition in BUS_CONDITIONS for seed in seeds]
    ledger.join([lambda job=job: run_condition_on_bus(client, world, split, config, *job, run_id, concurrency,
                                                      on_dialog, ledger) for job in jobs])
    return finished_rows(ledger)


def finished_rows(ledger: Ledger) -> list[dict]:
    """results.json's rows from the testing batches whose every dialog ended (all of them, when the
    experiment completed), per condition and seed."""
    by_seed: dict[str, dict[int, list]] = {}
    for batch in ledger.finished("testing"):
        by_seed.setdefault(batch.labels["policy"], {}).setdefault(batch.labels["seed"], []).extend(batch.results())
    ordered = {c: [by_seed[c][s] for s in sorted(by_seed[c])] for c in BUS_CONDITIONS if c in by_seed}
    return table_rows(ordered)


def conditions_for(ablate: str | None) -> list[str]:
    """Table 5.1: learned, -guess, -query, static; `ablate="all"` adds every single feature (Table 5.2),
    the guess, label and example indicators included."""
    conditions = ["learned", "-guess", "-query", "static"]
    if ablate == "all":
        conditions[3:3] = [f"-{name}" for name in FEATURE_NAMES]
    elif ablate:
        conditions[1:1] = [f"-{ablate}"] if f"-{ablate}" not in conditions else []
    return conditions


# -- the thesis' figures (Tables 5.1 and 5.2): (success rate, average dialog length) ------------
THESIS_TABLE_5_1 = {"learned": (0.44, 12.95), "-guess": (0.37, 6.12), "-query": (0.35, 6.16), "static": (0.29, 16.00)}
THESIS_TABLE_5_2 = {  # the feature ablated -> its row; the thesis lists "p_best same for the top two" twice,
    # the second (0.32 / 10.01) read as p_sec's
    "turns": (0.41, 3.8), "density": (0.40, 12.89), "dialog_success": (0.39, 5.46), "top_score": (0.39, 6.3),
    "unlabeled_neighbours": (0.39, 10.41), "guess": (0.38, 7.21), "lowest_C": (0.37, 6.37),
    "second_decision_top": (0.37, 11.21), "best_decision_top_minus_mean": (0.36, 2.78), "on_topic": (0.36, 5.25),
    "best_same_top_two": (0.36, 5.32), "has_classifier": (0.36, 13.97), "dialog_fraction": (0.35, 4.48),
    "example_query": (0.35, 5.36), "second_C": (0.35, 5.9), "C": (0.35, 6.53), "best_decision_top": (0.34, 3.85),
    "label_query": (0.34, 7.05), "mean_C": (0.34, 7.63), "margin": (0.34, 8.08), "highest_C": (0.33, 6.31),
    "second_decision_top_minus_mean": (0.33, 8.84), "top_minus_second": (0.32, 8.05),
    "second_same_top_two": (0.32, 10.01), "top_minus_mean": (0.31, 7.18)}


@dataclass(frozen=True)
class ConditionJob:
    """One (condition, seed) of the experiment, run in this or a spawned process (it pickles:
    the world and features are loaded from the feature cache by its settings)."""
    settings: Settings
    config: PolicyExperiment
    learner: str = "reinforce"
    test_side: str = "policy-test"

    def __call__(self, item: tuple[str, int]) -> dict:
        from services.worlds.context import feature_contexts, world_and_features
        condition, seed = item
        world, features = world_and_features(self.settings)
        config = self.config
        if condition.startswith("grid:"):  # a point of the --select grid: "grid:<learning rate>:<c>,<w>,<q>"
            _, rate, rewards = condition.split(":")
            config = dataclasses.replace(config, learning_rate=float(rate), rewards=parse_rewards(rewards))
            condition = "learned"
        return run_condition(world, features, feature_contexts(self.settings),
                             policy_for(condition, config, self.learner), config,
                             split_by_predicates(world, config), seed, test_side=self.test_side)


def parse_rewards(text: str) -> Rewards:
    correct, wrong, query = (float(v) for v in text.split(","))
    return Rewards(correct, wrong, query)


def per_batch(phases: dict[str, list[dict]], phase: str, size: int,
              rewards: Rewards | None = None) -> dict[str, dict[str, list[list[float]]]]:
    """The shared plots' curves: per condition and seed, each batch's success rate and dialog
    length; with `rewards` also its mean return (what REINFORCE maximises: the guess's reward and
    the queries' cost, dialog length - 1 of them)."""
    curves = {"success": {}, "dialog length": {}, **({"return": {}} if rewards else {})}
    for condition, seeds in phases.items():
        runs = [batches_of(seed[phase], size) for seed in seeds if seed[phase]]
        if runs:
            curves["success"][condition] = [[float(np.mean([s for s, _ in b])) for b in run] for run in runs]
            curves["dialog length"][condition] = [[float(np.mean([t for _, t in b])) for b in run] for run in runs]
        if runs and rewards:
            curves["return"][condition] = [[float(np.mean([(rewards.correct if s else rewards.wrong) +
                                                           rewards.query * (t - 1) for s, t in b])) for b in run]
                                           for run in runs]
    return curves


def phase_lengths(seeds: list[dict], size: int) -> dict[str, dict]:
    """A learned policy's average dialog length per phase (mean_ci95 over seeds; the initialisation
    phase is the static policy's dialogs), and in the first training batch, right after
    initialisation (l.875: about the static policy's length)."""
    from services.simulator.experiments.reproduce import mean_ci95
    lengths = {phase: mean_ci95([np.mean([t for _, t in seed[phase]]) for seed in seeds if seed[phase]])
               for phase in PHASES}
    lengths["first training batch"] = mean_ci95([np.mean([t for _, t in batches_of(seed["training"], size)[0]])
                                                 for seed in seeds if seed["training"]])
    return lengths


def comparisons(rows: dict[str, list[list]]) -> list:
    """Table 5.1's and 5.2's cells, thesis beside ours: mean_ci95 over seeds of each seed's
    success rate and dialog length in the reported test batches."""
    from services.simulator.experiments.reproduce import Comparison, mean_ci95
    cells = []
    for condition, seeds in rows.items():
        feature = condition.lstrip("-")
        if condition in THESIS_TABLE_5_1:
            table, row, thesis = "5.1", condition, THESIS_TABLE_5_1[condition]
        elif feature in THESIS_TABLE_5_2:
            table, row, thesis = "5.2", condition, THESIS_TABLE_5_2[feature]
        else:
            continue
        cells.append(Comparison(table, row, "success", thesis[0],
                                mean_ci95([np.mean([s for s, _ in o]) for o in seeds])))
        cells.append(Comparison(table, row, "dialog length", thesis[1],
                                mean_ci95([np.mean([t for _, t in o]) for o in seeds])))
    if "learned" in rows:  # Table 5.2's "None" row is the learned policy
        cells += [dataclasses.replace(c, table="5.2", row="none ablated") for c in cells
                  if c.table == "5.1" and c.row == "learned"]
    return cells


def welch_lines(rows: list[dict]) -> tuple[dict[str, float | None], list[str]]:
    """`table_rows`' Welch tests of each condition's success against static (over the reported
    dialogs of all seeds), and a line saying each."""
    static = next((row for row in rows if row["policy"] == "static"), None)
    p_values, lines = {}, []
    for row in rows:
        if static is None or row is static:
            continue
        p = p_values[row["policy"]] = row["p_vs_static"]
        lines.append(f"Welch's t-test, success of {row['policy']} vs static over the reported dialogs "
                     f"({row['dialogs']} vs {static['dialogs']}): p = {'undefined' if p is None else f'{p:.4g}'}")
    return p_values, lines


SELECT_LEARNING_RATES = (0.01, 0.03, 0.1, 0.3, 1.0)
SELECT_REWARDS = ((200, -100, -1), (100, -100, -1), (200, -100, -5))


def selection_rows(grid: list[str], results: list[dict], seeds: list[int], size: int) -> list[dict]:
    """Each grid point's final policy_val batch over seeds; the chosen point has the highest mean
    success (l.758: "the maximum dialog success rate within this dialog length on validation data")."""
    from services.simulator.experiments.reproduce import mean_ci95
    rows = []
    for n, point in enumerate(grid):
        runs = results[n * len(seeds):(n + 1) * len(seeds)]
        final = [batches_of(run["testing"], size)[-1] for run in runs]
        _, rate, rewards = point.split(":")
        rows.append({"learning_rate": float(rate), "rewards": [float(v) for v in rewards.split(",")],
                     "val_success": mean_ci95([np.mean([s for s, _ in o]) for o in final]),
                     "val_dialog_length": mean_ci95([np.mean([t for _, t in o]) for o in final])})
    best = max(rows, key=lambda row: row["val_success"]["mean"])
    for row in rows:
        row["chosen"] = row is best
    return rows


def config_from_args(args) -> PolicyExperiment:
    """The protocol's settings, each overridden by a flag given explicitly."""
    config = dataclasses.replace(PROTOCOLS[args.protocol], seed=args.seed, query_credit=args.query_credit)
    if args.quick:
        shorter = {"init_batches": 2, "train_batches": 2, "test_batches": 2} if args.protocol == "thesis" else {}
        config = dataclasses.replace(config, batch_size=20, **shorter)
    overrides = {"batch_size": args.batch_size, "static_queries": args.static_queries,
                 "retrain_in_dialog": args.retrain_in_dialog, "learning_rate": args.learning_rate,
                 "rewards": Rewards(*args.rewards) if args.rewards else None}
    if args.batches:
        overrides.update(init_batches=args.batches[0], train_batches=args.batches[1], test_batches=args.batches[2])
    return dataclasses.replace(config, **{k: v for k, v in overrides.items() if v is not None})


def refuse(message: str) -> int:
    import sys
    print(f"opal experiment oal-policy: {message}", file=sys.stderr)
    return 2


def flags_problem(args) -> str | None:
    """What is wrong with the flags, before anything is loaded: an unknown feature or condition, or
    for --bus one of what runs in-process only."""
    if args.ablate and args.ablate not in ("all", "guess", "query") and args.ablate not in FEATURE_NAMES:
        return f"unknown feature {args.ablate!r}; features: {', '.join(FEATURE_NAMES)}"
    known = {"learned", "static", "-guess", "-query", *(f"-{name}" for name in FEATURE_NAMES)}
    unknown = [c for c in (args.conditions or "").split(",") if c and c not in known]
    if unknown:
        return f"unknown condition(s) {', '.join(unknown)}; conditions: learned, static, -guess, -query, -<feature>"
    if args.bus and (args.ablate or args.conditions or args.learner not in ("reinforce", "static")
                     or args.retrain_in_dialog or args.query_credit
                     or args.static_queries not in (None, DialogLimits.static_queries)
                     or args.protocol == "thesis" or args.select or args.learning_rate or args.rewards):
        return ("--bus runs the learned (REINFORCE) and static policies of the current protocol "
                "(--protocol current); the thesis protocol, ablations, other learners, --retrain-in-dialog, "
                "--query-credit, --static-queries, --select, --learning-rate and --rewards run in-process")
    return None


@dataclass
class CliRuns:
    """What run_cli's runs gave: the table's rows; in-process, each condition's results by seed
    (`phases`) and their reported test outcomes, or with --select the grid's rows; over the bus,
    the progress and whether it gave up."""
    rows: list[dict]
    phases: dict[str, list[dict]] = field(default_factory=dict)
    reported_rows: dict[str, list[list]] = field(default_factory=dict)
    selection: list[dict] | None = None
    gave_up: GaveUp | None = None
    progress: list[dict] | None = None


def run_cli_on_services(args, settings: Settings, world, config: PolicyExperiment, seeds: list[int], stamp: str
                        ) -> CliRuns:
    """`run_on_services`; when it gives up, the rows of the test batches that finished."""
    try:
        rows, progress = run_on_services(args, settings, world, config, seeds, stamp)
    except GaveUp as exc:  # a service stopped answering: keep and report what finished
        return CliRuns(finished_rows(exc.ledger), gave_up=exc, progress=exc.ledger.progress())
    return CliRuns(rows, progress=progress)


def run_cli_in_process(args, settings: Settings, config: PolicyExperiment, seeds: list[int]) -> CliRuns:
    """Every (condition, seed) in --jobs processes: the conditions asked for, or with --select the
    grid of learning rates and rewards, tested on policy_val."""
    import sys

    from services.progress import progress_bar
    from services.simulator.experiments.reproduce import run_seeds
    learner = args.learner if args.learner != "static" else "reinforce"
    if args.select:
        rates = args.grid_rates or SELECT_LEARNING_RATES
        grid = [f"grid:{rate}:{','.join(map(str, rewards))}" for rate in rates
                for rewards in args.grid_rewards or SELECT_REWARDS]
        conditions, job = grid, ConditionJob(settings, config, learner, test_side="policy-val")
    else:
        conditions = ["static"] if args.learner == "static" else \
            args.conditions.split(",") if args.conditions else conditions_for(args.ablate)
        job = ConditionJob(settings, config, learner)
    items = [(condition, seed) for condition in conditions for seed in seeds]
    print(f"{args.protocol} protocol: {len(conditions)} conditions x {len(seeds)} seed(s) in {args.jobs} "
          f"process(es), batches {[b for _, b in config.phases]} of {config.batch_size} dialogs, "
          f"{settings.world} world", file=sys.stderr)
    with progress_bar(total=len(items), desc="condition x seed", unit="run", file=sys.stderr) as bar:
        results = run_seeds(job, items, args.jobs, lambda: bar.update(1))
    if args.select:
        return CliRuns([], selection=selection_rows(conditions, results, seeds, config.batch_size))
    phases: dict[str, list[dict]] = {}
    for (condition, _), result in zip(items, results):
        phases.setdefault(condition, []).append(result)
    reported_rows = reported(phases, config)
    return CliRuns(table_rows(reported_rows), phases, reported_rows)


def selection_table(selection: list[dict], world_name: str):
    from rich.table import Table
    table = Table(title=f"Choosing the learning rate and rewards on policy_val (final val batch), {world_name}")
    for column in ("learning rate", "rewards", "val success (mean [95% CI])", "val dialog length", "chosen"):
        table.add_column(column, justify="right")
    for row in selection:
        low, high = row["val_success"]["ci95"]
        table.add_row(f"{row['learning_rate']:g}", ",".join(f"{v:g}" for v in row["rewards"]),
                      f"{row['val_success']['mean']:.3f} [{low:.3f}, {high:.3f}]",
                      f"{row['val_dialog_length']['mean']:.2f}", "*" if row["chosen"] else "")
    return table


def rows_table(rows: list[dict], config: PolicyExperiment, world_name: str, bus: bool):
    from rich.table import Table
    batches = "final batch" if config.report_final_batch else "all batches"
    table = Table(title=f"Learned OAL policy vs static, test phase ({batches}; Table 5.1 analogue), "
                        f"{world_name}{', over the services' if bus else ''}")
    for column in ("policy", "success rate", "95% CI", "seeds: mean ± t95", "avg dialog length", "dialogs",
                   "p vs static (Welch)"):
        table.add_column(column, justify="left" if column == "policy" else "right")
    for row in rows:
        low, high = row["success_ci95"]
        by_seed = row["success_by_seed"]
        spread = "" if len(by_seed) < 2 else \
            f"{np.mean(by_seed):.3f} ± {stats.t.ppf(0.975, len(by_seed) - 1) * stats.sem(by_seed):.3f}"
        table.add_row(row["policy"], f"{row['success_rate']:.3f}", f"{low:.3f}-{high:.3f}", spread,
                      f"{row['avg_dialog_length']:.2f}", str(row["dialogs"]),
                      "" if row["p_vs_static"] is None else f"{row['p_vs_static']:.4f}")
    return table


def add_report(document: dict, args, settings: Settings, config: PolicyExperiment, seeds: list[int],
               done: CliRuns) -> None:
    """Into results.json, Tables 5.1 and 5.2's cells, the curves, the Welch tests and the policies'
    weights; the report written, and the tests printed."""
    from services.simulator.experiments.reproduce import report_directory, write_report
    phases = done.phases
    p_values, tests = welch_lines(done.rows)
    cells = comparisons(done.reported_rows)
    curves = per_batch(phases, "testing", config.batch_size, config.rewards)
    test_returns = curves.pop("return")  # in the JSON, not among the plots
    document.update(comparison=[dataclasses.asdict(c) for c in cells], curves=curves,
                    training_curves=per_batch(phases, "training", config.batch_size, config.rewards),
                    test_returns=test_returns,
                    learned_dialog_length={c: phase_lengths(seeds_, config.batch_size)
                                           for c, seeds_ in phases.items() if c != "static"},
                    welch_p_vs_static=p_values,
                    policy_weights={c: [seed.get("weights", {}) for seed in seeds_] for c, seeds_ in phases.items()
                                    if c != "static"})
    directory = report_directory(args, settings.run_dir, "oal-policy")
    document["report"] = [str(path) for path in write_report(
        directory, f"Chapter 5 ({args.protocol} protocol, {settings.world}, seeds {seeds[0]}-{seeds[-1]})",
        cells, curves, tests)]
    for line in tests:
        print(line)
    print(f"report: {', '.join(document['report'])}")


def run_cli(args) -> int:
    import time

    from rich.console import Console

    from services.worlds.context import world_and_features

    problem = flags_problem(args)
    if problem:
        return refuse(problem)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    if args.bus:
        from services.runtime.deployment import experiment_settings
        settings = experiment_settings(args, "oal-policy", confidence="f1")  # C(p) as F1 (section 5.4.1)
    else:
        settings = Settings.from_args(args)
    world, features = world_and_features(settings, progress=True)  # once here: the jobs read the cache
    config = config_from_args(args)
    if args.select and "policy-val" not in split_by_predicates(world, config):
        return refuse("--select needs a policy-val split: the thesis protocol has one (val_objects)")
    seeds = list(range(args.seed, args.seed + args.seeds))
    started = time.monotonic()
    if args.bus:
        done = run_cli_on_services(args, settings, world, config, seeds, stamp)
    else:
        done = run_cli_in_process(args, settings, config, seeds)
    wall_s = time.monotonic() - started
    if done.selection is not None:
        table = selection_table(done.selection, settings.world)
    else:
        table = rows_table(done.rows, config, settings.world, args.bus)
    Console(width=120).print(table)
    print(f"thesis: learned 0.44 success / 12.95 turns, static 0.29 / 16; wall time {wall_s:.0f} s")
    gave_up = done.gave_up
    if gave_up is not None:
        print(f"INCOMPLETE: gave up ({gave_up}); the table has the test batches that finished. Finished:")
        for line in gave_up.ledger.summary(lambda labels: f"  {labels['policy']} seed {labels['seed']}"):
            print(line)
    document = {"experiment": "oal-policy", "protocol": args.protocol, "complete": gave_up is None,
                "rows": done.rows, "seeds": seeds, "world": settings.world, "learner": args.learner, "bus": args.bus,
                "wall_time_s": wall_s, "config": dataclasses.asdict(config),
                "hyperparameters": {"learning_rate": config.learning_rate,
                                    "rewards": dataclasses.asdict(config.rewards),
                                    "chosen_on": "policy_val (--select; docs/chapter5.md)" if args.protocol == "thesis"
                                    and not (args.learning_rate or args.rewards) else "given"}}
    if done.selection is not None:
        document["selection"] = done.selection
    if done.phases:
        add_report(document, args, settings, config, seeds, done)
    if args.bus:
        document["progress"] = done.progress
    if gave_up is not None:
        document.update(partial_fields(gave_up))
    return write_results("oal-policy", document, settings.run_dir, args.bus, args.json, gave_up)


def run_on_services(args, settings: Settings, world, config: PolicyExperiment, seeds: list[int], stamp: str
                    ) -> tuple[list[dict], list[dict]]:
    """Bring up the services in a fresh namespace, run the experiment through them, stop them.
    Returns the rows and the progress of every batch; GaveUp when a service stopped answering."""
    import sys

    from services.progress import progress_bar
    from services.runtime.deployment import deployment
    from services.worlds.context import cache_features

    batches = (config.init_batches, config.train_batches, config.test_batches)
    # learned runs every phase, static only the test batches
    phases_dialogs = (sum(batches) + config.test_batches) * len(seeds) * config.batch_size
    print(f"over the services in ns {settings.ns} (run dir {settings.run_dir}): learned and static x "
          f"{len(seeds)} seed(s), batches {batches} of {config.batch_size} dialogs", file=sys.stderr)
    ledger = Ledger()
    with deployment(settings, skills="objects", timeout=args.timeout, trainer_timeout=args.trainer_timeout,
                    warm=cache_features) as running, \
            progress_bar(total=phases_dialogs, desc="dialogs", unit="dialog", file=sys.stderr) as bar:
        rows = run_experiment_on_bus(running.client, world, config, seeds, stamp, args.concurrency,
                                     on_dialog=lambda: bar.update(1), ledger=ledger)
    return rows, ledger.progress()
