"""The CCG lexicon of the office domain (sections 2.6, 3.4): a small seed lexicon built from the
knowledge base, and candidate entries for words it lacks.

The seed knows first, last and full names, each room's and item's first name, `office`, the
possessive, a few determiners and prepositions, the verbs `go`, `walk` and `bring`, and
`yes` / `no`. It does not know nicknames, titles, synonyms such as "day planner", other verbs,
politeness or misspellings: those are what the parser learns from dialogs.

A word outside the seed gets a candidate entry for every (category, meaning) pair of the seed
(so "frannie" may be NP : francis, "deliver" (S/PP)/NP like `bring`, "yeah" S : yes) and can be
skipped; every word can be skipped. Which candidate is right is left to the parser's weights,
which learning moves. Candidate features: the entry itself, an `unknown` indicator, and the
character similarity of the word to the seed words with that meaning (so "calander" starts
closer to calendar than to coffee).
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from difflib import SequenceMatcher

from services.nlu.ccg.categories import Category, category
from services.nlu.ccg.logic import And, App, Const, Lam, Term, The, Var, lam, pred
from services.worlds.office import OfficeWorld

MAX_PHRASE = 3  # longest multi-word entry, in tokens
CANDIDATES_PER_CATEGORY = 8  # an unknown word keeps, per category, its best-scored candidate entries
SKIP = Category(atom="SKIP")


@dataclass(frozen=True)
class Entry:
    words: tuple[str, ...]
    category: Category
    meaning: Term | None  # None for a skipped word
    features: tuple[tuple[str, float], ...] = field(compare=False)


def tokenize(text: str) -> tuple[str, ...]:
    """Lower case, the possessive 's split off, other punctuation dropped."""
    text = re.sub(r"(\w)'s\b", r"\1 's", text.lower().replace("’", "'"))
    return tuple(re.findall(r"'s|[a-z0-9]+", text))


def _possessive() -> Term:
    # λy.λf.the(λx.f(x) ∧ possess(y,x) ∧ person(y))
    return lam("yf", The(Lam("x", And((App(Var("f"), Var("x")), pred("possess", "y", "x"), pred("person", "y"))))))


def _of() -> Term:
    # "the office of dave": λy.λf.λx.f(x) ∧ possess(y,x) ∧ person(y)
    return lam("yfx", And((App(Var("f"), Var("x")), pred("possess", "y", "x"), pred("person", "y"))))


def seed_entries(world: OfficeWorld) -> list[tuple[str, str, Term]]:
    """(phrase, category, meaning) triples of the seed lexicon."""
    entries: list[tuple[str, str, Term]] = []
    for person in world.people.values():
        for name in {person.first.lower(), person.last.lower(), f"{person.first} {person.last}".lower()}:
            entries.append((name, "NP", Const(person.id)))
    for place in world.places.values():
        if place.owner is None:
            entries.append((place.names[0], "NP", Const(place.id)))
    for item in world.items.values():
        entries.append((item.names[0], "NP", Const(item.id)))
    identity = Lam("x", Var("x"))
    entries += [
        ("office", "N", Lam("x", pred("office", "x"))),
        ("'s", "(NP/N)\\NP", _possessive()),
        ("of", "(N\\N)/NP", _of()),
        ("the", "NP/N", Lam("f", The(Var("f")))),
        ("the", "NP/NP", identity), ("a", "NP/NP", identity), ("an", "NP/NP", identity),
        ("to", "PP/NP", identity),
        ("go", "S/PP", Lam("x", pred("navigate", "x"))),
        ("walk", "S/PP", Lam("x", pred("navigate", "x"))),
        ("bring", "(S/PP)/NP", lam("xy", pred("bring", "x", "y"))),    # bring a coffee | to dave
        ("bring", "(S/NP)/NP", lam("yx", pred("bring", "x", "y"))),    # bring dave | a coffee
        ("yes", "S", Const("yes")),
        ("no", "S", Const("no")),
    ]
    return entries


def similarity(word: str, other: str) -> float:
    return SequenceMatcher(None, word, other).ratio()


class Lexicon:
    def __init__(self, world: OfficeWorld):
        self.phrases: dict[tuple[str, ...], list[Entry]] = {}
        meanings: dict[tuple[Category, Term], set[str]] = {}
        for phrase, cat, meaning in seed_entries(world):
            words = tuple(phrase.split())
            key = (category(cat), meaning)
            self.phrases.setdefault(words, []).append(self._entry(words, key[0], meaning))
            meanings.setdefault(key, set()).update(words)
        self.seed_words = {w for words in self.phrases for w in words}
        self.meanings = meanings  # every (category, meaning) of the seed, with the words that carry it

    @staticmethod
    def _entry(words: tuple[str, ...], cat: Category, meaning: Term | None,
               extra: tuple[tuple[str, float], ...] = ()) -> Entry:
        lexical = f"lex|{' '.join(words)}|{cat}|{meaning}"
        return Entry(words, cat, meaning, ((lexical, 1.0), *extra))

    def candidates(self, word: str) -> tuple[Entry, ...]:
        """Candidate entries for a word outside the seed: one per seed (category, meaning)."""
        found = []
        for (cat, meaning), words in self.meanings.items():
            close = max(similarity(word, w) for w in words)
            found.append(self._entry((word,), cat, meaning, (("unknown", 1.0), ("similar", close))))
        return tuple(found)

    def skip(self, word: str) -> Entry:
        return Entry((word,), SKIP, None, ((f"skip|{word}", 1.0), ("skip", 1.0)))

    def leaves(self, tokens: tuple[str, ...], start: int, end: int) -> list[Entry]:
        """Seed entries spanning tokens[start:end], and a single word's skip entry (candidate
        entries for unknown words are the parser's to rank)."""
        words = tokens[start:end]
        found = list(self.phrases.get(words, ()))
        if end - start == 1:
            found.append(self.skip(words[0]))
        return found
