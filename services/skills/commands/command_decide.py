"""policy for chapter 3: the static choice, or KTD-Q's (epsilon-greedy in a learning agent's
training dialogs), drawn from the dialog's seed and turn so that any instance decides alike."""
from __future__ import annotations

import dataclasses

import numpy as np

from schemas.messages import CommandCandidates, CommandStep, SystemAct
from services.skills.commands.command_wire import act_of, act_text
from services.skills.commands.command_ktdq import CommandPolicy
from services.skills.commands.command_summary import SUMMARY_ACTS
from services.runtime.seeding import turn_rng


def decide_command(candidates: CommandCandidates, policy: CommandPolicy | None, world,
                   model_versions: dict[str, int]) -> SystemAct:
    """`policy` None: the static policy acts."""
    state = candidates.state
    commands = state.commands
    turn = len(commands.turns)
    if policy is None or commands.policy == "static":
        chosen = candidates.static
    else:
        rng = turn_rng("commands-policy", commands.dialog_seed, turn)
        chosen = SUMMARY_ACTS.index(policy.choose(np.array(candidates.features), rng, commands.explore))
    act = candidates.acts[chosen]
    belief_top = commands.belief[0].goals if commands.belief else []
    decided = dataclasses.replace(commands, act=act, previous_top=belief_top,
                                  steps=[*commands.steps, CommandStep(candidates.features, chosen)])
    return SystemAct(state=dataclasses.replace(state, commands=decided, turn=turn), act=act.kind,
                     text=act_text(act_of(act), world), command=act,
                     model_versions={**candidates.model_versions, **model_versions})
