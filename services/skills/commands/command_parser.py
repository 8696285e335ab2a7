"""The command dialogs' parser as a model: seed-initialised, or the trainer's latest version, and
its beam with groundings (what `opal parse` prints and nlu sends on)."""
from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

from schemas.messages import CommandParse, CommandTurn, Understanding, UserTurn
from services.skills.commands.knowledge_base import Grounded, KnowledgeBase
from services.skills.commands.ccg.parser import Parse, SemanticParser
from services.skills.commands.ccg.training import template_pairs
from services.worlds.office import Goal, OfficeWorld


def parser_model(agent: str) -> str:
    return f"{agent}.parser"


def seed_parser(world: OfficeWorld, goals: list[Goal] | None = None) -> tuple[SemanticParser, list[tuple[str, str]]]:
    """The seed lexicon's parser trained on template pairs for `goals` (default: every goal),
    and those pairs."""
    parser = SemanticParser(world)
    pairs = template_pairs(parser, KnowledgeBase(world), world.goals() if goals is None else goals)
    parser.fit(pairs)
    return parser, pairs


def current_parser(world: OfficeWorld, models_root: Path, agent: str,
                   refused: Callable[[str], None] = lambda error: None) -> tuple[SemanticParser, int]:
    """The latest trained parser of `agent` in a model store that loads, else the seed-initialised
    one (version 0); a corrupt version is quarantined and said to `refused`."""
    from services.models.store import ModelStore
    found = ModelStore(models_root).load_latest(parser_model(agent), lambda path: SemanticParser.load(world, path),
                                                refused)
    if found is None:
        return seed_parser(world)[0], 0
    version, parser = found
    return parser, version


def grounding_json(grounded: Grounded | None) -> tuple[str | None, dict[str, str]]:
    """The action and its arguments (`{"location": ..}` or `{"item": .., "recipient": ..}`);
    entity answers and confirmations have no action."""
    if grounded is None or grounded.kind != "command":
        return None, {}
    return grounded.goal.action, grounded.goal.arguments


def beam_json(beam: list[Parse], kb: KnowledgeBase, speaker: str | None = None) -> dict:
    """The beam with each parse's grounding, "me" meaning `speaker`."""
    rows = []
    for parse in beam:
        grounded = kb.ground(parse.meaning, speaker)
        action, args = grounding_json(grounded)
        row = {"logical_form": parse.logical_form, "score": round(parse.score, 6), "action": action, "args": args,
               "category": parse.category}
        if grounded is not None and grounded.kind != "command":
            row["grounding"] = grounded.entity or grounded.kind
        rows.append(row)
    return {"beam": rows}


def understand_command(turn: UserTurn, parser: SemanticParser, model_versions: dict[str, int]) -> Understanding:
    """nlu for chapter 3: the beam of the response, and the turn added to the dialog so far."""
    commands = turn.state.commands
    beam = parser.parse(turn.text, commands.beam_size)
    said = dataclasses.replace(commands, turns=[*commands.turns, CommandTurn(commands.act, turn.text)])
    return Understanding(state=dataclasses.replace(turn.state, commands=said),
                         intent="command" if beam else "unclear", model_versions=model_versions,
                         parses=[CommandParse(p.logical_form, p.score, p.category) for p in beam])
