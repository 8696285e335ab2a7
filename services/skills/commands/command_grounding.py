"""grounding for chapter 3: each parse of the beam grounded in the knowledge base, interpreted
against the last system act, and folded into the HIS belief (services/skills/commands/his_belief.py)."""
from __future__ import annotations

import dataclasses

from schemas.messages import CommandGrounding, Understanding
from services.skills.commands.command_wire import act_of, belief_message, belief_of, hypotheses_message
from services.skills.commands.his_belief import GoalSpace, update
from services.skills.commands.knowledge_base import KnowledgeBase
from services.skills.commands.ccg.logic import read_term


def ground_command(understanding: Understanding, kb: KnowledgeBase, space: GoalSpace) -> CommandGrounding:
    state = understanding.state
    commands = state.commands
    act = act_of(commands.act)
    beam = [(kb.ground(read_term(p.logical_form), commands.speaker), p.score) for p in understanding.parses]
    hypotheses = space.hypotheses(beam, act)
    belief = update(belief_of(commands.belief, space), hypotheses, act)
    updated = dataclasses.replace(commands, belief=belief_message(belief))
    return CommandGrounding(state=dataclasses.replace(state, commands=updated),
                            hypotheses=hypotheses_message(hypotheses), model_versions=understanding.model_versions)
