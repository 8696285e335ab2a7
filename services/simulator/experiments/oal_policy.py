"""Chapter 5's experiment, in one process (section 5.5): a dialog policy learns when to ask
which opportunistic question and when to guess.

The MDP (section 5.4.2): a state is the dialog so far (the active objects, the
description's predicates, the current classifiers); the actions are the guess and the
candidate queries of a beam (section 5.4.3, `services/selection/beam.py`); rewards +200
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
from dataclasses import dataclass, field

import numpy as np
from scipy import stats

from schemas.messages import CandidateQuery, Candidates, DialogState, Understanding
from services.grounding.classifiers import ClassifierBank, PredicateModel, fit_predicate
from services.grounding.service import ground
from services.nlu.predicates import extract_predicates
from services.policy.actor_critic import ActorCritic
from services.policy.ktdq import KTDQ
from services.policy.q_learning import QLearning
from services.policy.reinforce import DIM, FEATURE_NAMES, Episode, ReinforcePolicy, Rewards, Step, action_features
from services.selection.active_learning import QueryCandidate
from services.selection.beam import BeamSettings, f1_weight, sample_beam
from services.selection.features import GUESS_FEATURES, QUERY_FEATURES, guess_features, query_features
from services.simulator.users import SimulatedUser


LEARNERS = ("reinforce", "q", "ktdq", "actor-critic")


@dataclass(frozen=True)
class PolicyExperiment:
    batch_size: int = 100
    init_batches: int = 2
    train_batches: int = 4
    test_batches: int = 2
    max_turns: int = 20
    static_queries: int = 5  # the static policy's fixed number of questions (section 5.4.4)
    train_objects: int = 8
    test_objects: int = 4
    min_objects_per_predicate: int = 20  # predicates rarer than this are not used to split
    rewards: Rewards = Rewards()
    beam: BeamSettings = BeamSettings()
    seed: int = 0
    retrain_in_dialog: bool = False  # refit an asked predicate at once, so a query can help its own guess


def split_by_predicates(world, config: PolicyExperiment) -> dict[str, dict[str, np.ndarray]]:
    """Section 5.5: frequent predicates are assigned to policy-test in random order; objects
    with a test predicate go to policy-test; each side split 60/40 into classifier-train and
    -test pools. The thesis assigns half the predicates (Visual Genome's labels are sparse);
    here predicates are added only while policy-test holds at most half the objects, so a
    densely annotated world (every tabletop object has 8 attributes) keeps both sides."""
    rng = np.random.default_rng(config.seed)
    has = {a: np.array([world.has(o, a) for o in range(world.n_objects)]) for a in world.attributes}
    frequent = [a for a in world.attributes if has[a].sum() >= config.min_objects_per_predicate]
    test_side = np.zeros(world.n_objects, dtype=bool)
    for predicate in rng.permutation(frequent)[: len(frequent) // 2]:
        if (test_side | has[predicate]).mean() <= 0.5:
            test_side |= has[predicate]
    split = {}
    for side, members in (("policy-train", np.flatnonzero(~test_side)), ("policy-test", np.flatnonzero(test_side))):
        members = rng.permutation(members)
        cut = int(0.6 * len(members))
        split[side] = {"classifier-train": members[:cut], "classifier-test": members[cut:]}
    return split


@dataclass
class Knowledge:
    """What the agent has learned: labels, heard predicates and the classifiers fit on them."""

    features: np.ndarray
    contexts: dict
    labels: dict[str, dict[int, bool]] = field(default_factory=dict)
    heard: list[str] = field(default_factory=list)
    bank: ClassifierBank | None = None

    def fit(self, predicate: str, seed: int) -> PredicateModel:
        known = self.labels.get(predicate, {})
        objects = np.array(sorted(known), dtype=int)
        if not len(objects):
            return PredicateModel(predicate, 0, 0)
        y = np.array([known[o] for o in objects], dtype=int)
        return fit_predicate(predicate, self.features[objects], y, self.contexts, seed, confidence="f1")

    def retrain(self, seed: int) -> None:
        self.bank = ClassifierBank({p: self.fit(p, seed) for p in self.heard}, self.features.shape[1], self.contexts)

    def learn(self, labels: list[tuple[str, int, bool]], seed: int | None = None) -> None:
        """Add labels; with a seed, refit their predicates now (retrain_in_dialog)."""
        for predicate, obj, value in labels:
            self.labels.setdefault(predicate, {})[obj] = value
            if predicate not in self.heard:
                self.heard.append(predicate)
        if seed is not None:
            for predicate in {p for p, _, _ in labels}:
                self.bank.models[predicate] = self.fit(predicate, seed)


class StaticPolicy:
    """Section 5.4.4: a label and an example query sampled from the beam, one of them asked at
    random, a fixed number of times; then the guess."""

    def __init__(self, queries: int):
        self.queries = queries

    def choose(self, candidates: Candidates, features: np.ndarray, asked: int, rng: np.random.Generator) -> int:
        if asked >= self.queries or not candidates.queries:
            return 0
        by_kind = [[i + 1 for i, q in enumerate(candidates.queries) if q.kind == kind] for kind in ("label", "example")]
        options = [int(rng.choice(pool)) for pool in by_kind if pool]
        return int(rng.choice(options))


class LearnedPolicy:
    """A learner over f(s, a): REINFORCE (default), Q-learning, KTD-Q or actor-critic, updated
    from each batch's episodes. `ablate` zeroes a feature group ("guess", "query") or one feature.
    Value learners see rewards scaled by REWARD_SCALE (+-200 would swamp linear estimates)."""

    REWARD_SCALE = 0.01

    def __init__(self, ablate: str | None = None, learner: str = "reinforce", learning_rate: float = 0.02):
        self.kind = learner
        if learner == "reinforce":
            self.learner = ReinforcePolicy(learning_rate=learning_rate)
        elif learner == "q":
            self.learner = QLearning(DIM, learning_rate=0.05, gamma=1.0)
        elif learner == "ktdq":
            self.learner = KTDQ(DIM, gamma=1.0, process_noise=1e-4, observation_noise=0.1)
        elif learner == "actor-critic":
            self.learner = ActorCritic(DIM, DIM, actor_rate=learning_rate, critic_rate=0.05, gamma=1.0)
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
                if self.kind == "actor-critic":  # the state's features: the guess row
                    self.learner.update(step.action_features[0], step.action_features, step.chosen, reward,
                                        None if following is None else following[0])
                else:
                    self.learner.update(step.action_features[step.chosen], reward, following)


def candidates_now(knowledge: Knowledge, state: DialogState, asked: set, config: PolicyExperiment,
                   rng: np.random.Generator) -> Candidates:
    """The state as the policy sees it: grounding, guess features and the beam of queries."""
    grounding = ground(Understanding(state=state, intent="describe", predicates=state.description),
                       knowledge.bank, knowledge.features, {})
    f1 = {p: knowledge.bank.kappa(p) for p in knowledge.bank.predicates}
    beam = sample_beam(knowledge.bank.predicates, state.train_objects, f1, rng, config.beam, asked)
    infos = {info.predicate: info for info in grounding.predicates}
    weights = f1_weight(np.array([f1.get(p, 0.0) for _, p, _ in beam]), config.beam) if beam else np.array([])
    queries = []
    for (kind, predicate, obj), weight in zip(beam, weights / weights.sum() if len(beam) else weights):
        candidate = QueryCandidate(kind, predicate, float(weight), predicate in state.description, obj)
        queries.append(CandidateQuery(kind=kind, predicate=predicate, on_topic=candidate.on_topic, object_id=obj,
                                      probability=candidate.probability,
                                      features=query_features(candidate, infos[predicate], state.train_objects)))
    return Candidates(state=state, guess=grounding.guess, scores=grounding.scores, queries=queries,
                      guess_features=guess_features(grounding))


def run_dialog(world, user: SimulatedUser, knowledge: Knowledge, policy, pools: dict, config: PolicyExperiment,
               rng: np.random.Generator) -> tuple[bool, int, Episode, list[tuple[str, int, bool]]]:
    """One episode; returns (success, turns, the episode, the labels its answers gave)."""
    train = [int(o) for o in rng.choice(pools["classifier-train"], config.train_objects, replace=False)]
    test = [int(o) for o in rng.choice(pools["classifier-test"], config.test_objects, replace=False)]
    target = int(rng.choice(test))
    description = extract_predicates(user.describe(target, rng))
    for predicate in description:
        if predicate not in knowledge.heard:
            knowledge.heard.append(predicate)
            knowledge.bank.models.setdefault(predicate, PredicateModel(predicate, 0, 0))
    state = DialogState(session="in-process", agent="policy", round=0, training=True, test_objects=test,
                        train_objects=train, description=description, seed=int(rng.integers(2**31)))
    episode, labels, asked = Episode(), [], set()
    for turn in range(config.max_turns + 1):
        state = dataclasses.replace(state, turn=turn)
        candidates = candidates_now(knowledge, state, asked, config, rng)
        features = action_features(candidates)
        choice = 0 if turn == config.max_turns else policy.choose(candidates, features, len(asked), rng)
        if choice == 0:
            success = candidates.guess == target
            episode.steps.append(Step(features, 0, config.rewards.correct if success else config.rewards.wrong))
            return success, turn + 1, episode, labels
        query = candidates.queries[choice - 1]
        asked.add((query.kind, query.predicate, query.object_id))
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


def run_condition(world, features, contexts, policy, config: PolicyExperiment, split, seed: int) -> dict:
    """Initialisation (static dialogs), training and testing phases for one policy."""
    rng = np.random.default_rng(seed)
    user = SimulatedUser(world)
    static = StaticPolicy(config.static_queries)
    knowledge = Knowledge(features, contexts)
    knowledge.retrain(seed)
    phases = [("initialisation", static, "policy-train", config.init_batches),
              ("training", policy, "policy-train", config.train_batches),
              ("testing", policy, "policy-test", config.test_batches)]
    results = {}
    for phase, acting, side, batches in phases:
        if phase == "testing":
            knowledge = Knowledge(features, contexts)  # classifiers reset to none
            knowledge.retrain(seed)
        outcomes = []
        for _ in range(batches):
            episodes = []
            for _ in range(config.batch_size):
                success, turns, episode, labels = run_dialog(world, user, knowledge, acting, split[side], config, rng)
                outcomes.append((success, turns))
                episodes.append(episode)
                knowledge.learn(labels)
            knowledge.retrain(seed)
            if phase != "testing" and hasattr(policy, "update"):
                policy.update(episodes)  # in initialisation: from the static policy's dialogs
        results[phase] = outcomes
    return results


def summarise(outcomes: list[tuple[bool, int]]) -> dict:
    successes = int(sum(s for s, _ in outcomes))
    interval = stats.binomtest(successes, len(outcomes)).proportion_ci(0.95, method="wilson")
    return {"success_rate": successes / len(outcomes), "success_ci95": [float(interval.low), float(interval.high)],
            "avg_dialog_length": float(np.mean([t for _, t in outcomes])), "dialogs": len(outcomes)}


def run_experiment(world, features, contexts, config: PolicyExperiment, conditions: list[str],
                   seeds: list[int], learner: str = "reinforce") -> list[dict]:
    """Test-phase rows per condition ("static", "learned", "-guess", "-query", "-<feature>"),
    pooled over seeds, with Welch's t-test of success against the static policy."""
    split = split_by_predicates(world, config)
    pooled: dict[str, list] = {}
    for condition in conditions:
        for seed in seeds:
            policy = StaticPolicy(config.static_queries) if condition == "static" else \
                LearnedPolicy(None if condition == "learned" else condition.lstrip("-"), learner)
            pooled.setdefault(condition, []).extend(
                run_condition(world, features, contexts, policy, config, split, seed)["testing"])
    static = [float(s) for s, _ in pooled.get("static", [])]
    rows = []
    for condition, outcomes in pooled.items():
        successes = [float(s) for s, _ in outcomes]
        p = None
        if condition != "static" and static and (np.var(successes) > 0 or np.var(static) > 0):
            p = float(stats.ttest_ind(successes, static, equal_var=False).pvalue)
        rows.append({"policy": condition, **summarise(outcomes), "p_vs_static": p})
    return rows


def conditions_for(ablate: str | None) -> list[str]:
    """Table 5.1: learned, -guess, -query, static; `ablate="all"` adds every single feature (Table 5.2)."""
    conditions = ["learned", "-guess", "-query", "static"]
    if ablate == "all":
        conditions[3:3] = [f"-{name}" for name in FEATURE_NAMES[1:] if name not in ("label_query", "example_query")]
    elif ablate:
        conditions[1:1] = [f"-{ablate}"] if f"-{ablate}" not in conditions else []
    return conditions


def run_cli(args) -> int:
    import json
    import sys
    from pathlib import Path

    from rich.console import Console
    from rich.table import Table

    from services.runtime.service import Settings
    from services.worlds.context import feature_contexts, world_and_features

    settings = Settings(world=args.world, n_objects=args.n_objects, seed=args.seed, extractor=args.extractor,
                        cache_dir=args.cache_dir)
    world, features = world_and_features(settings, progress=True)
    contexts = feature_contexts(settings)
    config = PolicyExperiment(batch_size=20 if args.quick else args.batch_size, seed=args.seed,
                              init_batches=args.batches[0], train_batches=args.batches[1],
                              test_batches=args.batches[2], retrain_in_dialog=args.retrain_in_dialog)
    conditions = ["static"] if args.learner == "static" else conditions_for(args.ablate)
    if args.ablate and args.ablate not in ("all", "guess", "query") and args.ablate not in FEATURE_NAMES:
        print(f"opal experiment: unknown feature {args.ablate!r}; features: {', '.join(FEATURE_NAMES)}",
              file=sys.stderr)
        return 2
    seeds = list(range(args.seed, args.seed + args.seeds))
    print(f"{len(conditions)} conditions x {len(seeds)} seed(s), batches {args.batches} of {config.batch_size} "
          f"dialogs, {settings.world} world", file=sys.stderr)
    rows = run_experiment(world, features, contexts, config, conditions, seeds,
                          args.learner if args.learner != "static" else "reinforce")
    table = Table(title="Learned OAL policy vs static, test phase (Table 5.1 analogue)")
    for column in ("policy", "success rate", "95% CI", "avg dialog length", "dialogs", "p vs static (Welch)"):
        table.add_column(column, justify="left" if column == "policy" else "right")
    for row in rows:
        low, high = row["success_ci95"]
        table.add_row(row["policy"], f"{row['success_rate']:.3f}", f"{low:.3f}-{high:.3f}", f"{row['avg_dialog_length']:.2f}",
                      str(row["dialogs"]), "" if row["p_vs_static"] is None else f"{row['p_vs_static']:.4f}")
    Console(width=100).print(table)
    print("thesis: learned 0.44 success / 12.95 turns, static 0.29 / 16")
    if args.json:
        Path(args.json).write_text(json.dumps({"experiment": "oal-policy", "rows": rows, "seeds": seeds,
                                               "world": settings.world, "learner": args.learner}, indent=2))
    return 0
