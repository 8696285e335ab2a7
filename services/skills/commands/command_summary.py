"""The summary space of the command dialogs (section 3.5, Table 3.1) and the hand-written static
policy the learned one starts from.

Summary features: the probabilities of the top and second partitions, how many goals the top
partition holds, how many of its action's required arguments it leaves uncertain, the turn,
whether the top partition is the same as last turn's, the type of the last response (its most
probable hypothesis), and the top partition's action. Summary acts map back to full acts on the
top partition: repeat; confirm its goal (or an argument it fixes); request an argument it
leaves open; execute its most probable goal.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.skills.commands.his_belief import RESPONSE_TYPES, Act, GoalSpace, Hypothesis, Partition, shared_arguments
from services.skills.commands.knowledge_base import ARGUMENT_ORDER

SUMMARY_ACTS = ("repeat", "confirm", "request", "execute")
ACTIONS = ("navigate", "bring", None)
MAX_TURNS = 20


@dataclass(frozen=True)
class Summary:
    top: float
    second: float
    top_goals: int
    uncertain: int  # required arguments the top partition leaves open (2 when its action is unknown)
    turn: int
    same_partition: bool
    last_type: str
    action: str | None
    shared: tuple[tuple[str, str], ...]  # the arguments the top partition fixes

    def vector(self) -> np.ndarray:
        return np.array([self.top, self.second, 1.0 / self.top_goals, self.uncertain / 2, self.turn / MAX_TURNS,
                         float(self.same_partition), *(float(self.last_type == t) for t in RESPONSE_TYPES),
                         *(float(self.action == a) for a in ACTIONS), 1.0])


DIM = 14


def summarise(space: GoalSpace, belief: list[Partition], previous_top: frozenset[int] | None,
              hypotheses: list[Hypothesis], turn: int) -> Summary:
    top = belief[0]
    action, shared = shared_arguments(space, top.goals)
    uncertain = 2 if action is None else sum(role not in shared for role in ARGUMENT_ORDER[action])
    last = max(hypotheses, key=lambda h: h.probability).kind if hypotheses else "none"
    return Summary(top.belief, belief[1].belief if len(belief) > 1 else 0.0, len(top.goals), uncertain, turn,
                   top.goals == previous_top, last, action, tuple(sorted(shared.items())))


def full_act(kind: str, space: GoalSpace, belief: list[Partition], summary: Summary) -> Act:
    """The full act of a summary act, on the top partition."""
    top = belief[0]
    if kind == "execute":
        return Act("execute", goal=space.goals[min(top.goals)])
    if kind == "confirm":
        if summary.top_goals == 1:
            return Act("confirm", goal=space.goals[min(top.goals)])
        if summary.shared:
            role, value = summary.shared[0]
            return Act("confirm", role=role, value=value)
    if kind == "request" and summary.action is not None:
        shared = dict(summary.shared)
        role = next((r for r in ARGUMENT_ORDER[summary.action] if r not in shared), None)
        if role is not None:
            return Act("request", role=role)
    return Act("repeat")


def static_act(summary: Summary) -> str:
    """Hand-written: execute when sure of one goal, confirm a likely one, request what is open,
    ask again when lost."""
    if summary.top_goals == 1 and summary.top >= 0.8:
        return "execute"
    if summary.action is None or summary.top < 0.1:
        return "repeat"
    if summary.uncertain > 0:
        return "request"
    return "confirm"
