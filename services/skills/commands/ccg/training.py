"""Training pairs for the parser (section 3.4, Figure 3.2).

Pairs are (utterance, logical form). The parser never needs logical forms written by hand: a
pair is the best parse of an utterance among those that ground to what the utterance is known
to mean. The seed pairs come from templates over the seed lexicon with known goals. After a
dialog, each user response is paired with its best parse that grounds to the dialog's final
action (a command), one of its arguments (an answer), or the right confirmation; responses
with no such parse are dropped.
"""
from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from services.skills.commands.his_belief import Act
from services.skills.commands.knowledge_base import Grounded, KnowledgeBase
from services.skills.commands.ccg.parser import SemanticParser
from services.worlds.office import Goal, OfficeWorld


@dataclass(frozen=True)
class Target:
    """What an utterance should ground to: a goal, one of a goal's arguments, or yes / no."""

    goal: Goal
    kind: str  # "command" | "argument" | "yes" | "no"

    def matches(self, grounded: Grounded | None, world: OfficeWorld) -> bool:
        if grounded is None:
            return False
        if self.kind == "command":
            return grounded.kind == "command" and grounded.goal == self.goal
        if self.kind == "argument":
            values = set(self.goal.arguments.values())
            entity = grounded.entity
            return grounded.kind == "entity" and (entity in values or (
                entity in world.people and world.people[entity].office in values))
        return grounded.kind == self.kind


def best_pair(parser: SemanticParser, kb: KnowledgeBase, text: str, target: Target,
              speaker: str | None = None) -> tuple[str, str] | None:
    """The best parse of `text` that grounds to `target`, "me" meaning `speaker`."""
    for item in parser.complete_parses(text):
        if target.matches(kb.ground(item.meaning, speaker), kb.world):
            return text, item.logical_form
    return None


def response_target(goal: Goal, act: Act) -> Target:
    """What a response to act m should mean, given the goal the dialog ended with."""
    if act.kind == "confirm":
        confirmed = act.goal == goal if act.goal is not None else goal.arguments.get(act.role) == act.value
        return Target(goal, "yes" if confirmed else "no")
    return Target(goal, "argument" if act.kind == "request" else "command")


def induced_pairs(parser: SemanticParser, kb: KnowledgeBase, turns: list[tuple[Act, str]],
                  final: Goal, speaker: str | None = None) -> list[tuple[str, str]]:
    """Figure 3.2: pairs from a dialog that ended executing `final`, the user agreeing; "me"
    is the dialog's `speaker`. A command given in answer to a request is also accepted as a
    command."""
    pairs = []
    for act, text in turns:
        target = response_target(final, act)
        pair = best_pair(parser, kb, text, target, speaker)
        if pair is None and target.kind == "argument":
            pair = best_pair(parser, kb, text, Target(final, "command"), speaker)
        if pair is not None:
            pairs.append(pair)
    return pairs


def retrain(current: SemanticParser, kb: KnowledgeBase, seed_weights: dict[str, float],
            seed_pairs: list[tuple[str, str]], finished: Iterable[tuple[list[tuple[Act, str]], Goal, str]],
            epochs: int = 3) -> tuple[SemanticParser, dict[str, float]]:
    """Section 3.4's retraining: from the seed weights, on the seed pairs plus the pairs induced
    (with the `current` parser) from each successful dialog, given as (its turns, the goal it
    executed, its speaker or ""). Returns the new parser and what it was fit on."""
    pairs = list(seed_pairs)
    for turns, goal, speaker in finished:
        pairs += induced_pairs(current, kb, turns, goal, speaker)
    parser = SemanticParser(kb.world, weights=seed_weights)
    fit = parser.fit(pairs, epochs=epochs)
    return parser, {"pairs": float(len(pairs)), "induced": float(len(pairs) - len(seed_pairs)),
                    "right": float(fit["right"])}


def template_pairs(parser: SemanticParser, kb: KnowledgeBase, goals: list[Goal]) -> list[tuple[str, str]]:
    """Seed pairs: commands and answers written with the seed lexicon's words only."""
    world = kb.world
    pairs = []

    def add(text: str, target: Target) -> None:
        pair = best_pair(parser, kb, text, target)
        if pair is not None:
            pairs.append(pair)

    def person_names(person_id: str) -> list[str]:
        person = world.people[person_id]
        return [person.first.lower(), f"{person.first} {person.last}".lower()]

    for goal in goals:
        args = goal.arguments
        if goal.action == "navigate":
            place = world.places[args["location"]]
            phrases = [f"the {place.names[0]}"] if place.owner is None else \
                [f"{name}'s office" for name in person_names(place.owner)]
            for phrase in phrases:
                add(f"go to {phrase}", Target(goal, "command"))
                add(f"take me to {phrase}", Target(goal, "command"))  # navigate, not bring(speaker, ...)
                add(phrase, Target(goal, "argument"))
        else:
            item = world.items[args["item"]].names[0]
            for name in person_names(args["recipient"]):
                add(f"bring {name} a {item}", Target(goal, "command"))
                add(f"bring the {item} to {name}", Target(goal, "command"))
                add(name, Target(goal, "argument"))
            add(f"a {item}", Target(goal, "argument"))
    goal = goals[0]
    add("yes", Target(goal, "yes"))
    add("no", Target(goal, "no"))
    return list(dict.fromkeys(pairs))
