"""The CCG lexicon of the office domain (sections 2.6, 3.4): a seed lexicon built from the
knowledge base, and candidate entries for words it lacks.

The seed knows every name the building gives its entities: people by first, last and full
name, nickname, honorific and surname ("dr parker", "ms ashcraft"), and the role their title
names when only one person holds it ("the director"); rooms and items by each of their names.
It knows `office`, the possessive with or without the apostrophe ("walter's office", "walters
office"), "me" / "I" / "my" for the speaker (bound at grounding), a few determiners and
prepositions, the common verbs of going and bringing ("take me to" is going), requests phrased
as needs ("dave needs a coffee", "I'd like a coffee") or for oneself ("could I get a coffee"),
verbless commands ("coffee for bob"), and `yes` / `no`. Politeness, pronouns that only point
back ("could you please", "hey robot", "in her office"), contractions and the openings of side
clauses ("i'm thirsty, ...") are skipped at no cost. It does not know other verbs or
misspellings: those are what the parser learns from dialogs.

A word outside the seed gets a candidate entry for every (category, meaning) pair of the seed
(so "carry" (S/PP)/NP like `bring`, "yeah" S : yes) and can be skipped; every word can be
skipped. Which candidate is right is left to the parser's weights, which learning moves.
Candidate features: the entry itself, an `unknown` indicator, the character similarity of the
word to the seed words with that meaning (so "calander" starts closer to calendar than to
coffee), and, given a text encoder, the similarity of their meanings (so "carry" starts
closer to `bring` than to `go`: zero-shot, from the packaged MiniLM encoder).
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from difflib import SequenceMatcher

from services.skills.commands.ccg.categories import Category, category
from services.skills.commands.ccg.logic import SPEAKER, And, App, Const, Lam, Term, The, Var, apply, lam, pred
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
    """Lower case, the possessive 's and contractions ('m, 're, 'd, 'll, 've) split off, "->"
    kept (it says "to" in terse commands: "stapler -> walter"), other punctuation dropped."""
    text = re.sub(r"(\w)'(s|m|re|d|ll|ve)\b", r"\1 '\2", text.lower().replace("’", "'"))
    return tuple(re.findall(r"'(?:s|m|re|d|ll|ve)\b|->|[a-z0-9]+", text))


def _possessive() -> Term:
    # λy.λf.the(λx.f(x) ∧ possess(y,x) ∧ person(y))
    return lam("yf", The(Lam("x", And((App(Var("f"), Var("x")), pred("possess", "y", "x"), pred("person", "y"))))))


def _of() -> Term:
    # "the office of dave": λy.λf.λx.f(x) ∧ possess(y,x) ∧ person(y)
    return lam("yfx", And((App(Var("f"), Var("x")), pred("possess", "y", "x"), pred("person", "y"))))


BRING = ("bring", "take", "deliver", "get", "give", "hand", "drop off")
TO = ("to", "for", "->")
VERBLESS = "(S\\NP)/NP"  # "coffee | for bob": to / for as the verb
HONORIFICS = ("mr", "ms", "mrs", "miss")  # before any surname
DOCTOR = ("dr", "doctor")  # before a PhD's surname
# Words skipped at no cost: politeness, addressing the robot, and pronouns or phrases that only
# point back at what the command already named ("bob wants a coffee, bring it to him").
FILLERS = ("please", "could", "can", "would", "will", "you", "kindly", "hey", "hi", "hello", "robot", "thanks",
           "thank", "just", "now", "it", "her", "him", "them", "so", "in", "and", "really", "over",
           # contractions and the words opening a side clause ("if you're free, go to the lab")
           "'m", "'re", "'d", "'ll", "'ve", "if", "when", "once", "while")
# ... and the subject of a side clause ("i'm thirsty, bring me water")
FILLER_PHRASES = ("in her office", "in his office", "in their office", "bring it to", "take it to",
                  "i 'm", "we 're", "it 's", "i am", "we are",
                  "need you to", "want you to",  # "i need you to go to the lab": a request, not a need
                  "for me")  # a favour after a command ("take the mail to bob for me"), not its recipient


def person_names(world: OfficeWorld) -> list[tuple[str, str]]:
    """(phrase, person id) for every way the building names a person. A title naming one person
    only ("director") names them; "PhD" gives "dr" / "doctor" before the surname."""
    titles = [p.title.lower() for p in world.people.values() if p.title]
    names = []
    for person in world.people.values():
        first, last = person.first.lower(), person.last.lower()
        phrases = [*person.names, *(f"{h} {last}" for h in HONORIFICS)]
        title = person.title.lower() if person.title else None
        if title == "phd":
            phrases = [n for n in phrases if "phd" not in n.split()]
            phrases += [f"{d} {last}" for d in DOCTOR] + [f"{d} {first} {last}" for d in DOCTOR]
        elif title and titles.count(title) == 1:
            phrases.append(title)
        names += [(phrase, person.id) for phrase in dict.fromkeys(phrases)]
    return names


def person_named(world: OfficeWorld, text: str) -> str | None:
    """The person a short answer names ("alice", "I'm Dr Parker", "bob"), or an id; None if it
    names nobody or several people."""
    tokens = tokenize(text)
    if text.strip().lower() in world.people:
        return text.strip().lower()
    found = {person for name, person in person_names(world)
             if any(tokens[n:n + len(name.split())] == tuple(name.split()) for n in range(len(tokens)))}
    return found.pop() if len(found) == 1 else None


def seed_entries(world: OfficeWorld) -> list[tuple[str, str, Term]]:
    """(phrase, category, meaning) triples of the seed lexicon."""
    entries: list[tuple[str, str, Term]] = []
    for name, person in person_names(world):
        entries.append((name, "NP", Const(person)))
        # the possessive typed without its apostrophe: "walters office", "francis office"
        entries.append((f"{name}s", "NP/N", apply(_possessive(), Const(person))))
        if name.endswith("s"):
            entries.append((name, "NP/N", apply(_possessive(), Const(person))))
    for place in world.places.values():
        if place.owner is None:
            entries += [(name, "NP", Const(place.id)) for name in place.names]
    for item in world.items.values():
        entries += [(name, "NP", Const(item.id)) for name in item.names]
    identity = Lam("x", Var("x"))
    speaker = Const(SPEAKER)
    navigate = Lam("x", pred("navigate", "x"))
    needs = lam("yx", pred("bring", "y", "x"))  # "dave needs | a coffee": the item first, then who needs it
    entries += [
        ("me", "NP", speaker), ("i", "NP", speaker), ("myself", "NP", speaker),
        ("my", "NP/N", apply(_possessive(), speaker)),
        ("office", "N", Lam("x", pred("office", "x"))),
        ("'s", "(NP/N)\\NP", _possessive()),
        ("of", "(N\\N)/NP", _of()),
        ("the", "NP/N", Lam("f", The(Var("f")))),
        ("the", "NP/NP", identity), ("a", "NP/NP", identity), ("an", "NP/NP", identity),
        ("some", "NP/NP", identity),
        *((word, "PP/NP", identity) for word in (*TO, "with")),
        # verbless: "coffee for bob", "juice to the director"
        *((word, VERBLESS, lam("yx", pred("bring", "x", "y"))) for word in TO),
        # "take me to the lab": the speaker is the one taken
        *((verb, "S/PP", navigate) for verb in ("go", "walk", "head", "get", "take me", "walk me")),
        *((verb, "S/NP", navigate) for verb in ("find", "visit", "see")),  # a person: their office
        *((verb, "(S/PP)/NP", lam("xy", pred("bring", "x", "y"))) for verb in BRING),  # bring a coffee | to dave
        *((verb, "(S/NP)/NP", lam("yx", pred("bring", "x", "y"))) for verb in BRING),  # bring dave | a coffee
        *((verb, "(S\\NP)/NP", needs) for verb in ("need", "needs", "needed", "want", "wants", "would like",
                                                  "would love", "'d like", "'d love", "use")),  # "could use"
        # a request for oneself: "could i get a coffee", "can i have some water"
        *((f"{modal} i {verb}", "S/NP", Lam("x", pred("bring", "x", SPEAKER)))
          for modal in ("can", "could", "may") for verb in ("get", "have")),
        ("yes", "S", Const("yes")),
        ("no", "S", Const("no")),
    ]
    return entries


def similarity(word: str, other: str) -> float:
    return SequenceMatcher(None, word, other).ratio()


class Lexicon:
    """`encoder`: a text encoder (services/worlds/text_encoder.py) for the zero-shot `meaning`
    feature of candidate entries, or None for none."""

    def __init__(self, world: OfficeWorld, encoder=None):
        self.phrases: dict[tuple[str, ...], list[Entry]] = {}
        meanings: dict[tuple[Category, Term], set[str]] = {}
        self.carried: dict[tuple[Category, Term], set[str]] = {}  # the seed phrases of each meaning
        for phrase, cat, meaning in seed_entries(world):
            words = tuple(phrase.split())
            key = (category(cat), meaning)
            # a seed phrase of several words is the more specific reading ("take me | to the lab" is
            # navigate, not "take | me | to the lab"): the longest match is preferred, learnably
            extra = (("phrase", float(len(words) - 1)),) if len(words) > 1 else ()
            if phrase in TO and str(key[0]) == VERBLESS:
                extra += (("verbless", 1.0),)  # read only where no verb is: "go | to the lab" is not "X to Y"
            self.phrases.setdefault(words, []).append(self._entry(words, key[0], meaning, extra))
            meanings.setdefault(key, set()).update(words)
            self.carried.setdefault(key, set()).add(phrase)
        self.encoder = encoder
        self._candidates: dict[str, tuple[Entry, ...]] = {}
        self.applied: dict[tuple[str, str], Term] = {}  # the parsers' β-reductions, by (function, argument) text
        self.fillers = {tuple(phrase.split()) for phrase in (*FILLERS, *FILLER_PHRASES)}
        # words with a seed entry of their own (one-word fillers' is skipping): no candidates for them
        self.seed_words = {w for words in self.phrases for w in words} | {f[0] for f in self.fillers if len(f) == 1}
        self.meanings = meanings  # every (category, meaning) of the seed, with the words that carry it

    def __deepcopy__(self, memo) -> Lexicon:
        return self  # immutable but for caches of pure functions of a word: copies of a parser share it

    @staticmethod
    def _entry(words: tuple[str, ...], cat: Category, meaning: Term | None,
               extra: tuple[tuple[str, float], ...] = ()) -> Entry:
        lexical = f"lex|{' '.join(words)}|{cat}|{meaning}"
        return Entry(words, cat, meaning, ((lexical, 1.0), *extra))

    def candidates(self, word: str) -> tuple[Entry, ...]:
        """Candidate entries for a word outside the seed: one per seed (category, meaning)."""
        if word not in self._candidates:
            related = self.related(word)
            found = []
            for key, words in self.meanings.items():
                close = max(similarity(word, w) for w in words)
                extra = (("meaning", related[key]),) if related else ()
                found.append(self._entry((word,), key[0], key[1], (("unknown", 1.0), ("similar", close), *extra)))
            self._candidates[word] = tuple(found)
        return self._candidates[word]

    def related(self, word: str) -> dict[tuple[Category, Term], float]:
        """Zero-shot: how much closer in meaning (MiniLM cosine) the word is to each seed meaning's
        closest phrase than to the seed meanings on average ("take" is closer to `bring` than
        to `walk`); single-word cosines all sit near 0.3, so only the difference says anything."""
        if self.encoder is None:
            return {}
        keys = list(self.carried)
        phrases = sorted({p for key in keys for p in self.carried[key]})
        vectors = self.encoder.encode([word, *phrases])
        cosine = dict(zip(phrases, vectors[1:] @ vectors[0]))
        closest = {key: max(float(cosine[p]) for p in self.carried[key]) for key in keys}
        mean = sum(closest.values()) / len(closest)
        return {key: value - mean for key, value in closest.items()}

    def skip(self, words: tuple[str, ...]) -> Entry:
        """Skipping a word costs (`skip`), except a filler word or phrase."""
        filler = words in self.fillers
        return Entry(words, SKIP, None, ((f"skip|{' '.join(words)}", 1.0), *(() if filler else (("skip", 1.0),))))

    def leaves(self, tokens: tuple[str, ...], start: int, end: int) -> list[Entry]:
        """Seed entries spanning tokens[start:end], and the span's skip entry if it is one word
        or a filler phrase (candidate entries for unknown words are the parser's to rank)."""
        words = tokens[start:end]
        found = list(self.phrases.get(words, ()))
        if end - start == 1 or words in self.fillers:
            found.append(self.skip(words))
        return found
