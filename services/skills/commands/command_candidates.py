"""selection for chapter 3: the summary state of Table 3.1 and the full act each summary act
would be this turn (services/skills/commands/command_summary.py), with the static policy's choice."""
from __future__ import annotations

from schemas.messages import CommandCandidates, CommandGrounding
from services.skills.commands.command_wire import act_message, belief_of, hypotheses_of
from services.skills.commands.his_belief import GoalSpace
from services.skills.commands.command_summary import SUMMARY_ACTS, full_act, static_act, summarise


def command_candidates(grounding: CommandGrounding, space: GoalSpace) -> CommandCandidates:
    state = grounding.state
    commands = state.commands
    belief = belief_of(commands.belief, space)
    previous = frozenset(commands.previous_top) if commands.previous_top else None
    summary = summarise(space, belief, previous, hypotheses_of(grounding.hypotheses), len(commands.turns))
    acts = [act_message(full_act(kind, space, belief, summary)) for kind in SUMMARY_ACTS]
    return CommandCandidates(state=state, features=summary.vector().tolist(), acts=acts,
                             static=SUMMARY_ACTS.index(static_act(summary)), model_versions=grounding.model_versions)
