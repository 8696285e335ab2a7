"""HIS-style belief over command goals (section 3.5; Young et al. 2010).

The goal space (every navigate and bring command of the building) is covered by partitions p;
the belief is b(p), initially one partition holding every goal. Each user response yields
hypotheses u: the grounded parses of the beam, each interpreted against the last system act m
as the set of goals it is consistent with ("dave" after "who should receive it?" means every
goal whose recipient is dave; "no" after "bring dave a coffee?" every goal but that one), with
P(u) the parse's normalised score; the beam's mass that grounds to nothing is the null
hypothesis, consistent with every goal. Partitions are split until each lies inside or outside
every hypothesis' goals (a split shares b(p) in proportion to the goals on each side, i.e. a
uniform goal prior), then

  b(p, u) = k · P(u) · T(m, u) · M(u, m, p) · b(p) / B(u)        b(p) = Σ_u b(p, u)

with T(m, u) how likely the response type is after m, M(u, m, p) = 1 if p's goals are
consistent with u, else ε (a misparse never rules the true goal out for good), and
B(u) = Σ_p M(u, m, p) · |p| / |goals| the prior probability of u: how likely a user whose goal
is drawn from the uniform goal prior is to say something consistent with u.

B(u) is Bayes' rule, the one step the thesis' equation (section 3.5, thesis lines 435-437) leaves
implicit: its P(u) is "the probability of the utterance hypothesis u given the user response",
a posterior over meanings from the parser, while HIS (Young et al. 2010) multiplies b(p) by the
observation's likelihood, P(response | u) ∝ P(u | response) / P(u). Without it the goal prior
counts twice: a parse naming one goal of 133 starts from b = 1/133 while the null hypothesis
(consistent with everything) keeps the whole prior, so a 0.45 parse of "go to alice's office"
lost to "all other goals" (0.41 against 0.38). With it the first turn's belief is the parser's
confidence, and the null hypothesis leaves the belief as it was. P(u) is the prior over user
acts, not the current belief's marginal: divided by the current belief, a misparse repeated
after the user denied its goal would hand that goal all of its mass back, and the dialog would
confirm and be denied the same goal until the user gives up.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.skills.commands.knowledge_base import ARGUMENT_ORDER, Grounded
from services.worlds.office import Goal, OfficeWorld

MISMATCH = 1e-4  # ε in M(u, m, p): a goal a hypothesis names keeps ~1% of its mass off the other 132
# T(m, u): the response types expected after each system act (rows sum to 1 over the types); the
# thesis' 0-1 relevance softened so that no response type is ruled out. The null hypothesis
# ("none", the beam's mass that grounds to nothing) is unlikely: it carries no information.
RESPONSE_TYPES = ("command", "entity", "confirmation", "none")
TYPE_GIVEN_ACT = {
    "repeat": {"command": 0.8, "entity": 0.15, "confirmation": 0.03, "none": 0.02},
    "request": {"command": 0.2, "entity": 0.75, "confirmation": 0.03, "none": 0.02},
    "confirm": {"command": 0.1, "entity": 0.1, "confirmation": 0.78, "none": 0.02},
}


@dataclass(frozen=True)
class Act:
    """A system act: repeat (ask for the command again), confirm a goal or an argument
    (role = value), request an argument (role), or execute a goal."""

    kind: str  # "repeat" | "confirm" | "request" | "execute"
    goal: Goal | None = None
    role: str | None = None
    value: str | None = None


@dataclass(frozen=True)
class Hypothesis:
    kind: str  # a RESPONSE_TYPES entry
    goals: frozenset[int]
    probability: float


@dataclass(frozen=True)
class Partition:
    goals: frozenset[int]
    belief: float


class GoalSpace:
    def __init__(self, world: OfficeWorld):
        self.world = world
        self.goals = world.goals()
        self.index = {goal: n for n, goal in enumerate(self.goals)}
        self.everything = frozenset(range(len(self.goals)))

    def with_argument(self, role: str, value: str) -> frozenset[int]:
        return frozenset(n for n, goal in enumerate(self.goals) if goal.arguments.get(role) == value)

    def mentioning(self, entity: str, role: str | None = None) -> frozenset[int]:
        """Goals an entity answer fits: in the requested role if any, else in any role. A person
        named for a location means their office."""
        office = self.world.people[entity].office if entity in self.world.people else None
        roles = [role] if role else ["location", "item", "recipient"]
        found = set()
        for r in roles:
            found |= self.with_argument(r, entity)
            if r == "location" and office:
                found |= self.with_argument(r, office)
        return frozenset(found)

    def confirmed(self, act: Act) -> frozenset[int]:
        if act.goal is not None:
            return frozenset([self.index[act.goal]])
        return self.with_argument(act.role, act.value)

    def interpret(self, grounded: Grounded, act: Act) -> tuple[str, frozenset[int]]:
        """The response type and the goals a grounded parse is consistent with, after act m."""
        if grounded.kind == "command":
            return "command", frozenset([self.index[grounded.goal]])
        if grounded.kind == "entity":
            return "entity", self.mentioning(grounded.entity, act.role if act.kind == "request" else None)
        if act.kind != "confirm":  # yes / no to no question says nothing
            return "none", self.everything
        confirmed = self.confirmed(act)
        return "confirmation", confirmed if grounded.kind == "yes" else self.everything - confirmed

    def hypotheses(self, beam: list[tuple[Grounded | None, float]], act: Act) -> list[Hypothesis]:
        """u over the beam: parses with the same interpretation pool their P(u); what grounds to
        nothing (or nothing consistent) is the null hypothesis."""
        pooled: dict[tuple[str, frozenset[int]], float] = {}
        for grounded, probability in beam:
            kind, goals = self.interpret(grounded, act) if grounded is not None else ("none", self.everything)
            if not goals:
                kind, goals = "none", self.everything
            pooled[(kind, goals)] = pooled.get((kind, goals), 0.0) + probability
        null = max(0.0, 1.0 - sum(pooled.values()))
        if null > 0 or not pooled:
            pooled[("none", self.everything)] = pooled.get(("none", self.everything), 0.0) + (null or 1.0)
        return [Hypothesis(kind, goals, p) for (kind, goals), p in pooled.items()]


def initial_belief(space: GoalSpace) -> list[Partition]:
    return [Partition(space.everything, 1.0)]


def split(partitions: list[Partition], goals: frozenset[int]) -> list[Partition]:
    """Refine the partitions so each lies inside or outside `goals`."""
    refined = []
    for p in partitions:
        inside, outside = p.goals & goals, p.goals - goals
        if inside and outside:
            refined += [Partition(inside, p.belief * len(inside) / len(p.goals)),
                        Partition(outside, p.belief * len(outside) / len(p.goals))]
        else:
            refined.append(p)
    return refined


def joint_belief(partitions: list[Partition], hypotheses: list[Hypothesis], act: Act) -> np.ndarray:
    """b(p, u) = k · P(u) · T(m, u) · M(u, m, p) · b(p) / B(u), as a (partitions × hypotheses)
    matrix; B(u) = Σ_p M(u, m, p) · |p| / |goals| turns the parser's P(u | response) into a
    likelihood."""
    expected = TYPE_GIVEN_ACT["repeat" if act.kind == "execute" else act.kind]
    prior = np.array([p.belief for p in partitions])
    P_u = np.array([h.probability for h in hypotheses])
    T = np.array([expected[h.kind] for h in hypotheses])
    M = np.array([[1.0 if p.goals <= h.goals else MISMATCH for h in hypotheses] for p in partitions])
    sizes = np.array([len(p.goals) for p in partitions], dtype=float)
    consistent = (sizes / sizes.sum()) @ M  # B(u), under the uniform goal prior
    joint = prior[:, None] * P_u[None, :] * T[None, :] * M / consistent[None, :]
    return joint / joint.sum()


def update(partitions: list[Partition], hypotheses: list[Hypothesis], act: Act) -> list[Partition]:
    """Split by every hypothesis, then b(p) = Σ_u b(p, u)."""
    for h in hypotheses:
        partitions = split(partitions, h.goals)
    marginal = joint_belief(partitions, hypotheses, act).sum(axis=1)
    return sorted((Partition(p.goals, float(b)) for p, b in zip(partitions, marginal)),
                  key=lambda p: (-p.belief, min(p.goals)))


def shared_arguments(space: GoalSpace, goals: frozenset[int]) -> tuple[str | None, dict[str, str]]:
    """The action and the arguments every goal of a partition agrees on."""
    members = [space.goals[n] for n in goals]
    actions = {g.action for g in members}
    action = actions.pop() if len(actions) == 1 else None
    shared = {}
    if action is not None:
        for role in ARGUMENT_ORDER[action]:
            values = {g.arguments[role] for g in members}
            if len(values) == 1:
                shared[role] = values.pop()
    return action, shared
