"""Chapter 6's learned hierarchical policy (sections 6.4.4-6.4.5): three policies, each a
Q-learning network (one hidden layer of 100, epsilon = 0.1 in training) or A3C's linear-softmax
actor theta^T phi(s, a) (sampled in training) with a critic network like the Q-learner's and the
advantage r + V(s') - V(s) (alpha = 0.01), gamma = 1; both act greedily in validation and testing
(l.1094), over one row phi(s, a) per available action:
  pi_C   a row per attribute not yet clarified: the clarification features (6.4.6)
  pi_AL  a row per query of the reduced active-learning space (6.4.7)
  pi_D   the decision features (6.4.8) in the block of guess, a*_C or a*_AL
(each row with a bias: `with_bias`). A level learns from the turns at which its choice was carried out,
a semi-MDP: such a turn's reward is the sum of the dialog's rewards up to the level's next
carried-out turn, whose rows are the next state. Transitions are stored during a batch of
dialogs and learned from after it (section 6.5.2). With `imitate`, another policy's choice
is taken and learned from (the initialisation phase).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from services.learners import make_learner
from services.skills.hierarchy.hierarchical_static import Action, StaticHierarchySettings, static_decision
from services.runtime.seeding import turn_rng
from services.skills.hierarchy.hierarchical_features import (AL_FEATURES, CLARIFICATION_FEATURES, DECISION_FEATURES,
                                                      decision_features)

# each level's learner (section 6.4.5): the registry's, with chapter 6's settings
LEVEL_LEARNERS = {"q": ("neural-q", {"hidden": 100, "gamma": 1.0, "epsilon": 0.1}),
                  "a3c": ("neural-actor-critic", {"actor_rate": 0.01, "gamma": 1.0, "hidden": 100})}
LEARNERS = tuple(LEVEL_LEARNERS)
REWARD_SCALE = 0.05  # +-20 -> +-1 keeps the networks' targets small


@dataclass
class Step:
    turn: int
    rows: np.ndarray
    chosen: int
    # pi_D in simulation only (`DialogSettings.counterfactual_guess`): what guessing (row 0) would have earned here
    guess_reward: float | None = None


@dataclass
class LevelLearner:
    kind: str
    dim: int
    seed: int = 0
    training: bool = True
    pending: Step | None = None
    dialog: list[Step] = field(default_factory=list)
    batch: list[tuple[list[Step], list[float]]] = field(default_factory=list)

    def __post_init__(self):
        if self.kind not in LEVEL_LEARNERS:
            raise ValueError(f"unknown learner {self.kind!r}; use one of {', '.join(LEARNERS)}")
        name, settings = LEVEL_LEARNERS[self.kind]
        self.learner = make_learner(name, self.dim, **settings, seed=self.seed)

    def choose(self, rows: np.ndarray, turn: int, rng: np.random.Generator, imitate: int | None = None) -> int:
        """The chosen row (rows: the available actions' phi(s, a)); held until `executed`."""
        if imitate is not None:
            chosen = imitate
        else:  # greedy in the policy validation and testing phases (l.1094), for Q and A3C alike
            chosen = self.learner.act(rows, rng, greedy=not self.training)
        self.pending = Step(turn, rows, chosen)
        return chosen

    def executed(self) -> None:
        """The pending choice was carried out: it is a step of this level's episode."""
        if self.training and self.pending is not None:
            self.dialog.append(self.pending)
        self.pending = None

    def end_dialog(self, rewards: list[float]) -> None:
        """`rewards`: the dialog's reward at each turn."""
        if self.dialog:
            self.batch.append((self.dialog, list(rewards)))
        self.dialog, self.pending = [], None

    def widen_bounds(self) -> None:
        """The critic's target bounds (`NeuralQ.bounds`) take in the batch's returns from each step on."""
        returns = [sum(rewards[step.turn:]) * REWARD_SCALE for steps, rewards in self.batch for step in steps]
        returns += [step.guess_reward * REWARD_SCALE for steps, _ in self.batch for step in steps
                    if step.guess_reward is not None]
        network = self.learner if self.kind == "q" else self.learner.critic
        low, high = network.bounds or (min(returns), max(returns))
        network.bounds = (min(low, *returns), max(high, *returns))

    def update(self) -> int:
        """Learn from the batch's episodes; returns the number of transitions."""
        transitions = 0
        if self.batch:
            self.widen_bounds()
        for steps, rewards in self.batch:
            for k, step in enumerate(steps):
                following = steps[k + 1] if k + 1 < len(steps) else None
                reward = sum(rewards[step.turn:following.turn if following else None]) * REWARD_SCALE
                if self.kind == "q":
                    self.learner.update(step.rows[step.chosen], reward, following.rows if following else None)
                    if step.guess_reward is not None and step.chosen != 0:  # the guess not taken, a terminal step
                        self.learner.update(step.rows[0], step.guess_reward * REWARD_SCALE, None)
                else:
                    self.learner.update(step.rows, step.chosen, reward, following.rows if following else None)
                transitions += 1
        self.batch = []
        return transitions

    def parameters(self) -> list[np.ndarray]:
        """The Q network's parameters; for A3C theta, then its critic network's."""
        if self.kind == "q":
            return [p.copy() for p in self.learner.parameters()]
        return [self.learner.theta.copy(), *(p.copy() for p in self.learner.critic.parameters())]

    def set_parameters(self, values: list[np.ndarray]) -> None:
        """The inverse of `parameters` (a model loaded from its artifact)."""
        if self.kind == "q":
            self.learner.set_parameters(values)
        else:
            self.learner.theta = np.array(values[0], dtype=float)
            self.learner.critic.set_parameters(values[1:])


DECISIONS = ("guess", "clarify", "active")
DECISION_DIM = len(DECISIONS) * (len(DECISION_FEATURES) + 1)


def with_bias(features: np.ndarray) -> np.ndarray:
    return np.column_stack([features, np.ones(len(features))])


def decision_rows(summary: np.ndarray, best_gain: float | None, label_margin: float | None,
                  clarification_f1: float | None, al_f1: float | None, description_f1: float, turn: int,
                  max_turns: int) -> tuple[np.ndarray, list[str]]:
    """phi(s, a) of pi_D's available decisions (None: that query is not on offer): the
    decision features (summary: of the belief) and a bias in the decision's block, zeros
    elsewhere; the names."""
    state = np.append(decision_features(summary, best_gain or 0.0, label_margin or 0.0, clarification_f1 or 0.0,
                                        al_f1 or 0.0, description_f1, turn, max_turns), 1.0)
    offered = [True, clarification_f1 is not None, al_f1 is not None]
    rows, names = [], []
    for block, (name, available) in enumerate(zip(DECISIONS, offered)):
        if available:
            row = np.zeros(len(DECISIONS) * len(state))
            row[block * len(state):(block + 1) * len(state)] = state
            rows.append(row)
            names.append(name)
    return np.array(rows), names


@dataclass
class HierarchicalPolicy:
    """pi_C, pi_AL and pi_D: each a LevelLearner, or None for the static policy's (section 6.4.9)."""

    static: StaticHierarchySettings
    clarification: LevelLearner | None = None
    active: LevelLearner | None = None
    decision: LevelLearner | None = None
    clarify: bool = True  # False: no clarification is ever offered
    imitate: bool = False  # the initialisation phase: the static policies act, with oracle clarifications

    @property
    def learners(self) -> list[LevelLearner]:
        return [level for level in (self.clarification, self.active, self.decision) if level is not None]

    def freeze(self) -> None:
        for level in self.learners:
            level.training = False

    def update(self) -> int:
        return sum(level.update() for level in self.learners)


def choose_turn(policy: HierarchicalPolicy, offered, clarifications: int, turn: int, max_turns: int,
                seed: str) -> tuple[str, Action | None]:
    """One turn of the hierarchy over selection's TurnCandidates `offered`: pi_C's a*_C,
    pi_AL's a*_AL, then pi_D's decision ("guess", "clarify" or "active") and the action it
    takes (None: the guess, or a query with nothing left to ask). Learned levels hold their
    choice until `executed`; each draws from (seed, turn, level)."""
    clarification = offered.static_clarification
    level = policy.clarification
    if level is not None and policy.clarify and not (policy.imitate and clarification is None):
        if not len(offered.clarifications):
            clarification = None
        else:
            imitated = int(np.flatnonzero(offered.clarifications == clarification)[0]) if policy.imitate else None
            clarification = int(offered.clarifications[level.choose(offered.clarification_rows, turn,
                                                                    turn_rng(seed, turn, "clarification"), imitated)])
    gain = None if clarification is None else float(offered.gains[clarification])
    active, margin = offered.static_active, offered.static_active_margin
    level = policy.active
    if level is not None and not (policy.imitate and active not in offered.actions):
        if not offered.actions:
            active, margin = None, None
        else:
            imitated = offered.actions.index(active) if policy.imitate else None
            chosen = level.choose(offered.action_rows, turn, turn_rng(seed, turn, "active-learning"), imitated)
            active, margin = offered.actions[chosen], offered.action_margins[chosen]
    if turn == max_turns:
        decision = "guess"
    else:
        level = policy.decision
        static = None
        if level is None or policy.imitate:
            static = static_decision(float(offered.summary[1]), gain, clarifications, turn, policy.static)
        if level is None:
            decision = static
        else:
            f1 = offered.f1
            rows, names = decision_rows(offered.summary, gain, margin,
                                        None if clarification is None else f1[clarification],
                                        None if active is None else f1[active.attribute], offered.description_f1,
                                        turn, max_turns)
            imitated = names.index(static if static in names else "guess") if policy.imitate else None
            decision = names[level.choose(rows, turn, turn_rng(seed, turn, "decision"), imitated)]
    action = {"clarify": None if clarification is None else Action("clarify", clarification), "active": active,
              "guess": None}[decision]
    return decision, action


POLICY_KINDS = ("static", *LEARNERS)


@dataclass(frozen=True)
class Condition:
    """Which of pi_D, pi_C, pi_AL are learned ("q", "a3c") or static; clarification "none"
    offers no clarifications at all."""

    decision: str = "static"
    clarification: str = "static"
    al: str = "static"

    @property
    def learned(self) -> bool:
        return any(kind in LEARNERS for kind in (self.decision, self.clarification, self.al))

    def without_clarification(self) -> "Condition":
        return Condition(self.decision, "none", self.al)

    def policy(self, static: StaticHierarchySettings, seed: int) -> HierarchicalPolicy:
        def level(kind, dim, salt):
            return LevelLearner(kind, dim, seed=seed * 3 + salt) if kind in LEARNERS else None
        return HierarchicalPolicy(static, level(self.clarification, len(CLARIFICATION_FEATURES) + 1, 0),
                                  level(self.al, len(AL_FEATURES) + 1, 1), level(self.decision, DECISION_DIM, 2),
                                  clarify=self.clarification != "none")
