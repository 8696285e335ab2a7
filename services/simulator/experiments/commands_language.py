"""Chapter 3's parser and dialogs on language no generator of opal's produced: a file of
commands written by people (JSON Lines, one {"text", "action", "args", "speaker", "style"} a
line; "speaker" is the person saying it, whom "me" names, or null), measured as

- Recall@1 / Recall@10: a parse among the top k grounds to the command's goal (section 3.7's
  Table 3.3 measure), for the seed parser `opal chat` starts from and for each agent the
  chapter 3 experiment trains;
- first-turn understanding: the seed agent's (seed parser, static policy) first act after the
  opening sentence executes the right goal or confirms the whole right goal;
- dialog success: a simulated user (services/simulator/command_users.py) opens with the
  sentence, then answers the robot's questions as in the experiment; for a trained agent also
  with its parser under the static policy.

Nothing is tuned on such a set: it is read only to score it.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from schemas.messages import UserTurn
from services.skills.commands.command_wire import act_of
from services.skills.commands.ccg.parser import SemanticParser
from services.skills.commands.command_parser import seed_parser
from services.skills.commands.command_ktdq import CommandPolicy
from services.simulator.experiments.commands import (CommandAgent, CommandDomain, CommandExperiment,
                                                      in_process_turn, recall, run_dialog, run_experiment)
from services.skills.commands import command_dialog_state
from services.worlds.office import Goal, OfficeWorld


@dataclass(frozen=True)
class Command:
    text: str
    goal: Goal
    speaker: str | None
    style: str


def load_commands(path: Path | str, world: OfficeWorld) -> list[Command]:
    """The commands of a JSON Lines file, checked against the building."""
    commands = []
    for number, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip():
            continue
        row = json.loads(line)
        goal = Goal(row["action"], tuple(sorted(row["args"].items())))
        if goal not in world.goals():
            raise ValueError(f"{path}:{number}: {row['action']} {row['args']} is no goal of the building")
        speaker = row.get("speaker") or None
        if speaker is not None and speaker not in world.people:
            raise ValueError(f"{path}:{number}: speaker {speaker!r} is nobody of the building")
        commands.append(Command(row["text"], goal, speaker, row.get("style", "")))
    return commands


def parser_recall(parser: SemanticParser, domain: CommandDomain, commands: list[Command]) -> dict[str, float]:
    pairs = [(c.text, c.goal) for c in commands]
    speakers = [c.speaker for c in commands]
    return {f"recall_at_{k}": float(recall(parser, domain.kb, pairs, k, speakers).mean()) for k in (1, 10)}


def first_turn(domain: CommandDomain, agent: CommandAgent, command: Command) -> bool:
    """The agent's first act after the opening sentence executes the goal or confirms all of it."""
    state = command_dialog_state("first-turn", "first-turn", command.text, agent.static, False, 10, command.speaker or "")
    act = act_of(in_process_turn(domain, agent)(UserTurn(state=state, text=command.text)).command)
    return act.kind in ("execute", "confirm") and act.goal == command.goal


def dialog_success(domain: CommandDomain, agent: CommandAgent, commands: list[Command]) -> dict[str, float]:
    dialogs = [run_dialog(domain, agent, c.goal, f"language/{n}", explore=False, opening=c.text,
                          speaker=c.speaker or "") for n, c in enumerate(commands)]
    successes = [d for d in dialogs if d.success]
    return {"dialog_success": float(np.mean([d.success for d in dialogs])),
            "avg_success_length": float(np.mean([d.length for d in successes])) if successes else None}


def evaluate(world: OfficeWorld, commands: list[Command], config: CommandExperiment | None = None,
             tick=lambda: None) -> dict:
    """The seed agent's figures, and, given an experiment `config`, every trained agent's."""
    domain = CommandDomain(world)
    parser, _ = seed_parser(world)
    seed = CommandAgent(parser, CommandPolicy(), static=True)
    rows = [{"agent": "seed", **parser_recall(parser, domain, commands),
             "first_turn": float(np.mean([first_turn(domain, seed, c) for c in commands])),
             **dialog_success(domain, seed, commands)}]
    if config is not None:
        results = run_experiment(world, config, tick)
        for name, measured in results["agents"].items():
            agent = measured["agent"]
            # the same parser under the static policy separates what the parser learned from what
            # the policy learned
            static = dialog_success(domain, CommandAgent(agent.parser, CommandPolicy(), static=True), commands)
            rows.append({"agent": name, **parser_recall(agent.parser, domain, commands),
                         **dialog_success(domain, agent, commands),
                         "dialog_success_static_policy": static["dialog_success"]})
    return {"commands": len(commands), "rows": rows}
