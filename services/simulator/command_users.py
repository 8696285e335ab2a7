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

from services.skills.commands.his_belief import Act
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

    def yes(self, rng: np.random.Generator) -> str:
        return choose(YES, rng)

    def no(self, rng: np.random.Generator) -> str:
        return choose(NO, rng)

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


# People's language (the thesis protocol's users, section 3.6.1: Mechanical Turk users whose
# language was unrestricted, l.479), modelled on the hand-written commands
# (bench/data/commands_handwritten.jsonl): verbs, frames, names, politeness and answers the seed
# lexicon and its template pairs do not have. Each slot has words the training users say too
# (the parser can learn them from training dialogs) and words only test users say
# (HELDOUT_*: kept out of training altogether).
PEOPLE_NAVIGATE = ("drive to {place}", "roll over to {place}", "hurry to {place}", "return to {place}",
                   "zip over to {place}", "scoot to {place}", "go check {place}", "wander over to {place}")
PEOPLE_BRING = ("fetch {item} for {recipient}", "grab {recipient} {item}", "grab {item} for {recipient}",
                "carry {item} over to {recipient}", "send {item} to {recipient}", "pass {recipient} {item}",
                "{recipient} asked for {item}", "{recipient} requested {item}")
PEOPLE_PREFIXES = ("yo, ", "sorry to bother you, ", "hey there! ", "when you have a sec, ")
PEOPLE_SUFFIXES = (" when you have a sec", " for the meeting", " and wait there", " cheers")
PEOPLE_YES = ("yup", "absolutely", "exactly", "yes it is")
PEOPLE_NO = ("nah", "negative", "not quite", "no it isn't")
HELDOUT_YES = ("affirmative", "uh huh", "you got it", "spot on")
HELDOUT_NO = ("not at all", "definitely not", "nope, wrong one", "that is incorrect")
# per entity id of the default building (Figure 3.1's); other buildings' users use the generator's names
PEOPLE_ITEMS = {"hamburger": "cheeseburger", "calendar": "agenda", "coffee": "latte", "juice": "oj",
                "chips": "snacks", "stapler": "staple gun", "pen": "biro", "notebook": "jotter", "water": "h2o",
                "sandwich": "sammich", "laptop": "macbook", "mail": "envelope"}
HELDOUT_ITEMS = {"hamburger": "whopper", "calendar": "datebook", "coffee": "espresso", "juice": "smoothie",
                 "chips": "potato crisps", "stapler": "stapling thing", "pen": "marker", "notebook": "writing pad",
                 "water": "bottled water", "sandwich": "hoagie", "laptop": "thinkpad", "mail": "parcel"}
PEOPLE_ROOMS = {"kitchen": "pantry", "lab": "workshop", "conference_room": "boardroom"}
HELDOUT_ROOMS = {"kitchen": "kitchenette", "lab": "research lab", "conference_room": "meeting space"}
PEOPLE_OFFICES = ("{name}'s desk", "{name}'s place")
HELDOUT_OFFICES = ("{name}'s cubicle", "where {name} sits")


class PeopleParaphraser(Paraphraser):
    """The thesis protocol's users: each slot of a command or answer (the frame, a name, the
    politeness, a yes or no) comes with probability `people_rate` from people's language instead
    of the generator's. In the "test" phase half of those draws are HELDOUT_* words no training
    user says, and misspellings also drop letters ("kitchn"), which no training user does."""

    def __init__(self, world: OfficeWorld, phase: str, people_rate: float = 0.5, heldout_share: float = 0.5, **kw):
        super().__init__(world, **kw)
        if phase not in ("train", "test"):
            raise ValueError(f"phase: train or test, not {phase!r}")
        self.phase, self.people_rate, self.heldout_share = phase, people_rate, heldout_share

    def _source(self, rng: np.random.Generator) -> str:
        """"generator", "people" or "heldout"."""
        if rng.random() >= self.people_rate:
            return "generator"
        return "heldout" if self.phase == "test" and rng.random() < self.heldout_share else "people"

    def person(self, person_id: str, rng: np.random.Generator) -> str:
        source = self._source(rng)
        person = self.world.people[person_id]
        first, last = person.first.lower(), person.last.lower()
        title = (person.title or "").lower()
        if source == "people":
            return choose((f"{first} {last[0]}", f"professor {last}" if title == "phd" else f"our {title}" if title else f"{last} {first}"), rng)
        if source == "heldout":
            dropped = first[:-2] + first[-1] if len(first) > 3 else first  # "alce", "georg" -> "geoge"
            return choose((dropped, f"doc {last}" if title == "phd" else f"{first} the {title or 'colleague'}"), rng)
        return super().person(person_id, rng)

    def place(self, place_id: str, rng: np.random.Generator) -> str:
        source = self._source(rng)
        place = self.world.places[place_id]
        if source == "generator":
            return super().place(place_id, rng)
        if place.owner is not None:
            return choose(PEOPLE_OFFICES if source == "people" else HELDOUT_OFFICES, rng).format(
                name=self.person(place.owner, rng))
        names = (PEOPLE_ROOMS if source == "people" else HELDOUT_ROOMS).get(place_id)
        return "the " + names if names else super().place(place_id, rng)

    def item(self, item_id: str, rng: np.random.Generator) -> str:
        source = self._source(rng)
        name = {"people": PEOPLE_ITEMS, "heldout": HELDOUT_ITEMS}.get(source, {}).get(item_id)
        return choose(("", "a ", "the "), rng) + name if name else super().item(item_id, rng)

    def command(self, goal: Goal, rng: np.random.Generator) -> str:
        source = self._source(rng)
        if source == "generator":
            return super().command(goal, rng)
        args = goal.arguments
        if goal.action == "navigate":
            frames = PEOPLE_NAVIGATE if source == "people" else HELDOUT_NAVIGATE
            core = choose(frames, rng).format(place=self.place(args["location"], rng))
        else:
            frames = PEOPLE_BRING if source == "people" else HELDOUT_BRING
            core = choose(frames, rng).format(item=self.item(args["item"], rng),
                                              recipient=self.person(args["recipient"], rng))
        prefixes, suffixes = (PEOPLE_PREFIXES, PEOPLE_SUFFIXES) if source == "people" else \
            (HELDOUT_PREFIXES, HELDOUT_SUFFIXES)
        polite = rng.random() < 0.5
        return self.misspell((choose(prefixes, rng) if polite else "") + core + (choose(suffixes, rng) if polite else ""),
                             rng)

    def yes(self, rng: np.random.Generator) -> str:
        source = self._source(rng)
        return choose({"people": PEOPLE_YES, "heldout": HELDOUT_YES}.get(source, YES), rng)

    def no(self, rng: np.random.Generator) -> str:
        source = self._source(rng)
        return choose({"people": PEOPLE_NO, "heldout": HELDOUT_NO}.get(source, NO), rng)

    def misspell(self, text: str, rng: np.random.Generator) -> str:
        if self.phase == "train":
            return super().misspell(text, rng)
        words = text.split(" ")
        for n, word in enumerate(words):
            if rng.random() < self.misspelling_rate / 2 and len(word) >= 5 and word.isalpha():
                at = int(rng.integers(1, len(word) - 1))
                words[n] = word[:at] + word[at + 1:]  # a letter dropped: held out of training
        return super().misspell(" ".join(words), rng)


def generator_words(world: OfficeWorld) -> set[str]:
    """Every word the generator's users (`Paraphraser`) can say, before misspellings."""
    from services.skills.commands.ccg.lexicon import tokenize
    texts = (*NAVIGATE_VERBS, *BRING_TO, *BRING_RECIPIENT_FIRST, *NEEDS, *PREFIXES, *SUFFIXES, *YES, *NO, *OFF_TOPIC,
             *MISSPELLINGS.values(), "the office of 's a", *(n for p in world.people.values() for n in p.names),
             *(n for p in world.places.values() for n in p.names), *(n for i in world.items.values() for n in i.names))
    return {w for text in texts for w in tokenize(text.replace("{", " ").replace("}", " "))} - {"recipient", "item"}


def people_words(phase: str) -> set[str]:
    """The words of people's language that the users of `phase` ("train" or "heldout") say in
    frames, politeness, answers, and item and room names (not the names made from people's)."""
    texts = (PEOPLE_NAVIGATE + PEOPLE_BRING + PEOPLE_PREFIXES + PEOPLE_SUFFIXES + PEOPLE_YES + PEOPLE_NO
             + tuple(PEOPLE_ITEMS.values()) + tuple(PEOPLE_ROOMS.values()) + PEOPLE_OFFICES) if phase == "train" else \
        (HELDOUT_NAVIGATE + HELDOUT_BRING + HELDOUT_PREFIXES + HELDOUT_SUFFIXES + HELDOUT_YES + HELDOUT_NO
         + tuple(HELDOUT_ITEMS.values()) + tuple(HELDOUT_ROOMS.values()) + HELDOUT_OFFICES)
    from services.skills.commands.ccg.lexicon import tokenize
    words = {w for text in texts for w in tokenize(text.replace("{", " ").replace("}", " "))}
    return words - {"place", "item", "recipient", "name"}


class RecognitionNoise:
    """Speech-recognition-like noise on what the system hears: each word is, with probability
    `rate`, dropped (half the time) or heard as a similar-sounding word of `vocabulary` (the
    closest spellings, one drawn at random)."""

    def __init__(self, rate: float, vocabulary: set[str]):
        self.rate = rate
        self.vocabulary = sorted(vocabulary)
        self._close: dict[str, list[str]] = {}

    def similar(self, word: str) -> list[str]:
        if word not in self._close:
            from difflib import get_close_matches
            self._close[word] = [w for w in get_close_matches(word, self.vocabulary, n=4, cutoff=0.5) if w != word]
        return self._close[word]

    def hear(self, text: str, rng: np.random.Generator) -> str:
        if self.rate <= 0:
            return text
        heard = []
        for word in text.split():
            if rng.random() >= self.rate:
                heard.append(word)
            elif rng.random() < 0.5:
                continue  # dropped
            else:
                options = self.similar(word) or self.vocabulary
                heard.append(choose(options, rng))
        return " ".join(heard)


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
            return self.say.yes(rng) if self.wants(act) else self.say.no(rng)
        if act.kind == "request" and act.role in self.goal.arguments and rng.random() < 0.8:
            value = self.goal.arguments[act.role]
            answer = self.say.argument(act.role, value, rng)
            return self.say.misspell(("to " + answer) if act.role == "recipient" and rng.random() < 0.2 else answer, rng)
        return self.say.command(self.goal, rng)
