"""Episodes for learning a dialog policy off-line, rebuilt from a log's dialog messages.

A step is one system decision: the actions it had (the guess and the candidate queries of
the `Candidates` message of that turn), the one it took (its `SystemAct`) and its reward
(`Rewards`: each query costs, the final guess pays by the dialog's `Outcome`). Re-asked
questions and requests are not decisions and are left out; a turn recorded twice counts once;
a dialog with a decision missing from the log (one step per answered query, plus the guess) is
left out, so no episode is learned from with a hole in it.
"""
from __future__ import annotations

from collections.abc import Iterable

from schemas.messages import Candidates, Outcome, SystemAct
from services.skills.objects.reinforce import Episode, Rewards, Step, action_features


def episodes_from_messages(messages: Iterable, rewards: Rewards = Rewards()) -> list[Episode]:
    """Episodes of every dialog that ended (has an Outcome), in session order."""
    candidates: dict[tuple[str, int], Candidates] = {}
    acts: dict[tuple[str, int], SystemAct] = {}
    outcomes: dict[str, Outcome] = {}
    for message in messages:
        if isinstance(message, Candidates):
            candidates[(message.state.session, message.state.turn)] = message
        elif isinstance(message, SystemAct):
            acts[(message.state.session, message.state.turn)] = message
        elif isinstance(message, Outcome):
            outcomes[message.state.session] = message
    episodes = []
    for session in sorted(outcomes):
        steps = []
        for turn in sorted(t for s, t in acts if s == session):
            step = _step(candidates.get((session, turn)), acts[(session, turn)], outcomes[session], rewards)
            if step is not None:
                steps.append(step)
        if steps and steps[-1].chosen == 0 and len(steps) == len(outcomes[session].state.asked) + 1:
            episodes.append(Episode(steps))
    return episodes


def _step(offered: Candidates | None, act: SystemAct, outcome: Outcome, rewards: Rewards) -> Step | None:
    if offered is None or offered.state.pending is not None:  # a re-asked question decides nothing
        return None
    if act.act == "guess":
        return Step(action_features(offered), 0, rewards.correct if outcome.success else rewards.wrong)
    if act.query is None:
        return None
    for index, query in enumerate(offered.queries, start=1):
        if (query.kind, query.predicate, query.object_id) == (act.query.kind, act.query.predicate, act.query.object_id):
            return Step(action_features(offered), index, rewards.query)
    return None
