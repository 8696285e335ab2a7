"""Simulated users of the command dialogs (section 3.6): a goal drawn from the building, and
commands and answers from a paraphrase generator far richer than the seed lexicon.

The generator varies verbs and frames ("bring dave a coffee", "deliver the coffee to dave",
"take yourself to the kitchen"), names a person by first, last or full name, nickname or title
("secretary ashcraft"), a place by possessive or "the office of", an item by any of its names
("day planner"), adds politeness, misspells words now and then ("calander"), and sometimes
replies off-topic ("5"). A user who has answered for many turns gives up with some probability.
All draws come from the generator the caller passes, so dialogs replay exactly.

`HeldoutParaphraser` gives commands from other templates (verbs, frames, politeness) that no
training user says; the chapter 3 experiment's `--test-users heldout` opens its test dialogs
and writes its held-out recall commands with it, so its test phase measures language the
agents never heard.
"""
from __future__ import annotations

import numpy as np

from services.grounding.his_belief import Act
from services.worlds.office import Goal, OfficeWorld

NAVIGATE_VERBS = ("go to", "walk to", "head to", "navigate to", "move to", "run to", "get over to",
                  "take yourself to", "proceed to", "go over to")
BRING_TO = ("bring", "take", "deliver", "carry", "give", "bring over")  # bring X to Y
BRING_RECIPIENT_FIRST = ("bring", "give", "get", "fetch", "hand")        # bring Y X
NEEDS = ("{recipient} wants {item}", "{recipient} needs {item}")       # frames no seed category expresses
PREFIXES = ("", "", "", "please ", "could you ", "can you please ", "would you ", "robot, ", "hey robot ")
SUFFIXES = ("", "", "", " please", " thanks", " for me")
YES = ("yes", "yeah", "yep", "sure", "correct", "right", "that's right", "yes please")
NO = ("no", "nope", "wrong", "not that", "no way", "incorrect")
OFF_TOPIC = ("5", "i don't know", "hmm", "what?", "whatever", "banana", "never mind that")
MISSPELLINGS = {"calendar": "calander", "coffee": "coffe", "stapler": "stappler", "hamburger": "hamburgur",
                "sandwich": "sandwhich", "office": "ofice", "conference": "conferance", "laptop": "labtop",
                "notebook": "notebok", "kitchen": "kitchin", "deliver": "delivr", "secretary": "secratary"}


def choose(options, rng: np.random.Generator):
    return options[int(rng.integers(len(options)))]


class Paraphraser:
    def __init__(self, world: OfficeWorld, misspelling_rate: float = 0.08, off_topic_rate: float = 0.05):
        self.world = world
        self.misspelling_rate = misspelling_rate
        self.off_topic_rate = off_topic_rate

    def person(self, person_id: str, rng: np.random.Generator) -> str:
        return choose(self.world.people[person_id].names, rng)

    def place(self, place_id: str, rng: np.random.Generator) -> str:
        place = self.world.places[place_id]
        if place.owner is None:
            return choose(("", "the "), rng) + choose(place.names, rng)
        name = self.person(place.owner, rng)
        return choose((f"{name}'s office", f"the office of {name}", f"{name}'s office"), rng)  # possessive: 2 in 3

    def item(self, item_id: str, rng: np.random.Generator) -> str:
        return choose(("", "a ", "the "), rng) + choose(self.world.items[item_id].names, rng)

    def argument(self, role: str, value: str, rng: np.random.Generator) -> str:
        return {"location": self.place, "item": self.item, "recipient": self.person}[role](value, rng)

    def command(self, goal: Goal, rng: np.random.Generator) -> str:
        args = goal.arguments
        if goal.action == "navigate":
            core = f"{choose(NAVIGATE_VERBS, rng)} {self.place(args['location'], rng)}"
        else:
            item, recipient = self.item(args["item"], rng), self.person(args["recipient"], rng)
            frame = rng.random()
            if frame < 0.45:
                core = f"{choose(BRING_TO, rng)} {item} to {recipient}"
            elif frame < 0.92:
                core = f"{choose(BRING_RECIPIENT_FIRST, rng)} {recipient} {item}"
            else:
                core = choose(NEEDS, rng).format(recipient=recipient, item=item)
        return self.misspell(choose(PREFIXES, rng) + core + choose(SUFFIXES, rng), rng)

    def misspell(self, text: str, rng: np.random.Generator) -> str:
        words = text.split(" ")
        for n, word in enumerate(words):
            if rng.random() >= self.misspelling_rate:
                continue
            if word in MISSPELLINGS:
                words[n] = MISSPELLINGS[word]
            elif len(word) >= 5 and word.isalpha():  # two neighbouring letters swapped
                at = int(rng.integers(1, len(word) - 2))
                words[n] = word[:at] + word[at + 1] + word[at] + word[at + 2:]
        return " ".join(words)


HELDOUT_NAVIGATE = ("make your way to {place}", "swing by {place}", "pop over to {place}", "drop by {place}",
                    "i need you at {place}", "your next stop is {place}", "travel to {place}", "stop at {place}")
HELDOUT_BRING = ("drop off {item} with {recipient}", "{recipient} has asked for {item}", "hand over {item} to {recipient}",
                 "pick up {item} for {recipient}", "run {item} over to {recipient}", "{recipient} could use {item}",
                 "get {item} to {recipient}", "{recipient} is waiting for {item}")
HELDOUT_PREFIXES = ("", "", "excuse me, ", "when you get a chance, ", "robot would you kindly ", "ok robot ")
HELDOUT_SUFFIXES = ("", "", " now", " asap", " if you can", " thank you")


class HeldoutParaphraser(Paraphraser):
    """Commands from templates kept out of training (none of them is a training user's)."""

    def command(self, goal: Goal, rng: np.random.Generator) -> str:
        args = goal.arguments
        if goal.action == "navigate":
            core = choose(HELDOUT_NAVIGATE, rng).format(place=self.place(args["location"], rng))
        else:
            core = choose(HELDOUT_BRING, rng).format(item=self.item(args["item"], rng),
                                                     recipient=self.person(args["recipient"], rng))
        return self.misspell(choose(HELDOUT_PREFIXES, rng) + core + choose(HELDOUT_SUFFIXES, rng), rng)


class CommandUser:
    """Answers the system's acts for one goal; `respond` returns None when the user gives up."""

    def __init__(self, paraphraser: Paraphraser, goal: Goal, patience: int = 8, give_up_rate: float = 0.3,
                 max_turns: int = 20):
        self.say = paraphraser
        self.goal = goal
        self.patience = patience
        self.give_up_rate = give_up_rate
        self.max_turns = max_turns

    def wants(self, act: Act) -> bool:
        """Whether a confirmation or execution matches the goal."""
        if act.goal is not None:
            return act.goal == self.goal
        return self.goal.arguments.get(act.role) == act.value

    def respond(self, act: Act, turn: int, rng: np.random.Generator) -> str | None:
        if turn >= self.max_turns or (turn >= self.patience and rng.random() < self.give_up_rate):
            return None
        if rng.random() < self.say.off_topic_rate:
            return choose(OFF_TOPIC, rng)
        if act.kind == "confirm":
            return choose(YES if self.wants(act) else NO, rng)
        if act.kind == "request" and act.role in self.goal.arguments and rng.random() < 0.8:
            value = self.goal.arguments[act.role]
            answer = self.say.argument(act.role, value, rng)
            return self.say.misspell(("to " + answer) if act.role == "recipient" and rng.random() < 0.2 else answer, rng)
        return self.say.command(self.goal, rng)
