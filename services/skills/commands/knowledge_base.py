"""Grounding logical forms in the office knowledge base (section 3.4).

A meaning grounds to a command (an action with its arguments, type-checked: navigate takes a
place, or a person meaning their office; bring an item and a person, or an office meaning whose
it is), an entity (a noun-phrase answer such as "dave daniel" or
"Bob's office"), or a confirmation (yes / no). Definite descriptions the(λx.φ) denote the one
entity satisfying every conjunct of φ, evaluated against the facts office(o), possess(p, o),
person(p), item(i) and room(r); a description that fits none or several entities does not
ground. The indexical constant `speaker` ("me", "my", "I") denotes the person talking, given
with each grounding (the dialog state carries it); unknown, it does not ground.
"""
from __future__ import annotations

from dataclasses import dataclass

from services.skills.commands.ccg.logic import SPEAKER, And, Const, Lam, Pred, Term, The, bind_constant, substitute
from services.worlds.office import Goal, OfficeWorld

ARGUMENT_KINDS = {"navigate": {"location": "place"}, "bring": {"item": "item", "recipient": "person"}}
ARGUMENT_ORDER = {"navigate": ("location",), "bring": ("item", "recipient")}


@dataclass(frozen=True)
class Grounded:
    kind: str  # "command" | "entity" | "yes" | "no"
    goal: Goal | None = None
    entity: str | None = None


class KnowledgeBase:
    def __init__(self, world: OfficeWorld):
        self.world = world
        self.entities = [*world.people, *world.places, *world.items]
        facts = {("person", p) for p in world.people} | {("item", i) for i in world.items}
        for place in world.places.values():
            if place.owner is None:
                facts.add(("room", place.id))
            else:
                facts |= {("office", place.id), ("possess", place.owner, place.id)}
        self.facts = facts

    def holds(self, term: Term) -> bool:
        if isinstance(term, And):
            return all(self.holds(part) for part in term.parts)
        if isinstance(term, Pred) and all(isinstance(a, Const) for a in term.args):
            return (term.name, *(a.name for a in term.args)) in self.facts
        return False

    def resolve(self, term: Term) -> str | None:
        """The entity a noun phrase denotes, or None."""
        if isinstance(term, Const):
            return term.name if term.name in self.world.people or term.name in self.world.places \
                or term.name in self.world.items else None
        if isinstance(term, The) and isinstance(term.description, Lam):
            description = term.description
            fits = [e for e in self.entities if self.holds(substitute(description.body, description.var, Const(e)))]
            return fits[0] if len(fits) == 1 else None
        return None

    def ground(self, meaning: Term | None, speaker: str | None = None) -> Grounded | None:
        """`speaker`: the person id "me" and "my" denote (None or "": unknown)."""
        if meaning is not None and speaker:
            meaning = bind_constant(meaning, SPEAKER, Const(speaker))
        if isinstance(meaning, Const) and meaning.name in ("yes", "no"):
            return Grounded(meaning.name)
        if isinstance(meaning, Pred) and meaning.name in ARGUMENT_ORDER:
            roles = ARGUMENT_ORDER[meaning.name]
            if len(meaning.args) != len(roles):
                return None
            args = {}
            for role, term in zip(roles, meaning.args):
                entity = self.resolve(term)
                if meaning.name == "navigate" and entity in self.world.people:  # "find dave": where he works
                    entity = self.world.people[entity].office
                if role == "recipient" and entity in self.world.places:  # "bring a pen to my office": its owner
                    entity = self.world.places[entity].owner
                if entity is None or self.world.kind(entity) != ARGUMENT_KINDS[meaning.name][role]:
                    return None
                args[role] = entity
            return Grounded("command", goal=Goal(meaning.name, tuple(sorted(args.items()))))
        entity = self.resolve(meaning) if meaning is not None else None
        return Grounded("entity", entity=entity) if entity is not None else None
