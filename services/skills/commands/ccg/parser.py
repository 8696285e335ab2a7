"""Probabilistic CKY parsing with perceptron weights (sections 2.6 and 3.4).

A parse's score is w · φ(parse), where φ sums the features of the lexical entries it uses
(the entries themselves, skipped words, candidate entries' `unknown` and `similar`, seed
phrases' length and the verbless reading's prior). CKY fills
the chart bottom-up: a span's items are its lexical entries and every combination of two
adjacent spans by forward or backward application (β-reducing the meanings), a skipped word
absorbed by its neighbour leaving the neighbour's category and meaning. Each cell keeps the
best item per (category, meaning) and the `cell_size` best overall. The beam is the top-n
complete parses (category S, NP or PP; the best category per meaning), with scores normalised
by a softmax over the beam.

Learning (structured perceptron, Zettlemoyer & Collins 2007): for a pair (utterance, logical
form), if the best parse's meaning is wrong and some parse in the chart has the right one,
  w <- w + φ(best parse with the right meaning) - φ(best parse).
"""
from __future__ import annotations

import copy
from collections import Counter
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

from services.models.artifacts import FLOAT, TEXT, check, content_hash, load_npz, require, save_npz
from services.skills.commands.ccg.categories import Category, category, combine
from services.skills.commands.ccg.lexicon import CANDIDATES_PER_CATEGORY, MAX_PHRASE, SKIP, Entry, Lexicon, tokenize
from services.skills.commands.ccg.logic import Term, apply
from services.worlds.office import OfficeWorld

ROOTS = (category("S"), category("NP"), category("PP"))
DEFAULT_ENCODER = object()  # the process-wide MiniLM encoder


@cache
def default_encoder():
    from services.worlds.text_encoder import TextEncoder
    return TextEncoder()


@cache
def shared_lexicon(world: OfficeWorld, encoder) -> Lexicon:
    """One lexicon per building and encoder: it depends on nothing else, and its candidate
    entries (character similarities, encoder calls) are worth computing once per process rather
    than once per retrained parser."""
    return Lexicon(world, encoder)


INITIAL_WEIGHTS = {"unknown": -1.0, "similar": 2.0, "meaning": 4.0, "skip": -0.5, "phrase": 0.5, "verbless": -0.25}


class Item:
    """A chart item: a category, its meaning and score, and the lexical entries it spans (a
    leaf's entry, or the two items it combines: the parser's hot path builds millions, so
    `leaves` is walked only when asked for, by learning)."""

    __slots__ = ("category", "meaning", "score", "_parts")

    def __init__(self, category: Category, meaning: Term | None, parts: tuple, score: float):
        self.category, self.meaning, self._parts, self.score = category, meaning, parts, score

    @property
    def leaves(self) -> tuple[Entry, ...]:
        """The entries, left to right."""
        if len(self._parts) == 1:
            return self._parts
        left, right = self._parts
        return left.leaves + right.leaves

    @property
    def logical_form(self) -> str:
        return "" if self.meaning is None else self.meaning.text

    def features(self) -> Counter:
        total: Counter = Counter()
        for entry in self.leaves:
            for name, value in entry.features:
                total[name] += value
        return total


@dataclass(frozen=True)
class Parse:
    logical_form: str
    meaning: Term
    category: str
    score: float  # normalised over the beam


def _keep(cell: dict, item: Item) -> None:
    """A cell keeps the best item per (category, meaning)."""
    key = (item.category.text, item.meaning.text if item.meaning is not None else None)  # str keys: hashed in C
    if key not in cell or cell[key].score < item.score:
        cell[key] = item


class SemanticParser:
    def __init__(self, world: OfficeWorld, weights: dict[str, float] | None = None, beam_size: int = 10,
                 cell_size: int = 48, encoder=DEFAULT_ENCODER):
        """`encoder`: the text encoder of the zero-shot `meaning` feature (default: the packaged
        MiniLM, one per process, loaded when an unknown word first needs it), None for none."""
        self.world = world
        self.lexicon = shared_lexicon(world, default_encoder() if encoder is DEFAULT_ENCODER else encoder)
        self.weights = dict(INITIAL_WEIGHTS if weights is None else weights)
        self.beam_size = beam_size
        self.cell_size = cell_size
        self._charts: dict[tuple[str, ...], list[Item]] = {}
        self._candidates: dict[str, list[Entry]] = {}
        self._applied = self.lexicon.applied  # β-reductions already done (meanings are immutable): shared

    def __deepcopy__(self, memo) -> SemanticParser:
        """A copy learns on its own weights; the lexicon and the caches' immutable items are shared."""
        copied = copy.copy(self)
        copied.weights = dict(self.weights)
        copied._charts, copied._candidates = dict(self._charts), dict(self._candidates)
        return copied

    def __getstate__(self) -> dict:
        """Pickled without its caches (they are recomputed, and a chart's SKIP items would not
        be the lexicon module's SKIP once unpickled)."""
        return {**self.__dict__, "_charts": {}, "_candidates": {}}

    # --- scoring and parsing -------------------------------------------------------------

    def entry_score(self, entry: Entry) -> float:
        return sum(self.weights.get(name, 0.0) * value for name, value in entry.features)

    def candidates(self, word: str) -> list[Entry]:
        """An unknown word's best candidate entries of each category under the current weights
        (the seed has many noun phrases and few entries of any other category)."""
        if word not in self._candidates:
            by_category: dict[Category, list[Entry]] = {}
            for entry in sorted(self.lexicon.candidates(word), key=lambda entry: -self.entry_score(entry)):
                by_category.setdefault(entry.category, []).append(entry)
            self._candidates[word] = [e for group in by_category.values() for e in group[:CANDIDATES_PER_CATEGORY]]
        return self._candidates[word]

    def complete_parses(self, text: str) -> list[Item]:
        """Every complete parse left in the chart, best first (cached until the weights change)."""
        tokens = tokenize(text)
        if tokens not in self._charts:
            self._charts[tokens] = self._cky(tokens)
        return self._charts[tokens]

    def _cky(self, tokens: tuple[str, ...]) -> list[Item]:
        n = len(tokens)
        if n == 0:
            return []
        chart: dict[tuple[int, int], dict[Category, list[Item]]] = {}  # each cell grouped by category
        for length in range(1, n + 1):
            for start in range(n - length + 1):
                end = start + length
                best: dict[tuple[Category, str | None], Item] = {}
                if length <= MAX_PHRASE:
                    entries = self.lexicon.leaves(tokens, start, end)
                    if length == 1 and tokens[start] not in self.lexicon.seed_words:
                        entries += self.candidates(tokens[start])
                    for entry in entries:
                        _keep(best, Item(entry.category, entry.meaning, (entry,), self.entry_score(entry)))
                for split in range(start + 1, end):
                    for left_category, lefts in chart[(start, split)].items():
                        for right_category, rights in chart[(split, end)].items():
                            skips = left_category is SKIP or right_category is SKIP  # skips are SKIP itself
                            rule = None if skips else combine(left_category, right_category)
                            if not (skips or rule):
                                continue
                            for left in lefts:  # a cell's items are grouped by category: one rule for all
                                for right in rights:
                                    _keep(best, self._combine(left, right, rule))
                cell = sorted(best.values(), key=lambda item: -item.score)
                grouped: dict[Category, list[Item]] = {}
                for item in cell if length == 1 else cell[:self.cell_size]:
                    grouped.setdefault(item.category, []).append(item)
                chart[(start, end)] = grouped
        complete = sorted((item for cat in ROOTS for item in chart[(0, n)].get(cat, ())), key=lambda item: -item.score)
        best_per_meaning: dict[str, Item] = {}
        for item in complete:
            best_per_meaning.setdefault(item.logical_form, item)
        return list(best_per_meaning.values())

    def _combine(self, left: Item, right: Item, rule: tuple[Category, str] | None) -> Item:
        """The item of two adjacent ones: a skip keeps the other; otherwise `rule`, their
        categories' combination (`combine`)."""
        leaves, score = (left, right), left.score + right.score
        if right.category is SKIP:
            return Item(left.category, left.meaning, leaves, score)
        if left.category is SKIP:
            return Item(right.category, right.meaning, leaves, score)
        result, function = rule
        func, arg = (left.meaning, right.meaning) if function == "left" else (right.meaning, left.meaning)
        key = (func.text, arg.text)
        if key not in self._applied:
            self._applied[key] = apply(func, arg)
        return Item(result, self._applied[key], leaves, score)

    def parse(self, text: str, beam_size: int | None = None) -> list[Parse]:
        """The top-n parses with softmax-normalised scores."""
        items = self.complete_parses(text)[:beam_size or self.beam_size]
        if not items:
            return []
        scores = np.array([item.score for item in items])
        probabilities = np.exp(scores - scores.max())
        probabilities /= probabilities.sum()
        return [Parse(item.logical_form, item.meaning, str(item.category), float(p))
                for item, p in zip(items, probabilities)]

    # --- learning ------------------------------------------------------------------------

    def update(self, text: str, logical_form: str) -> bool | None:
        """One perceptron step; True if already right, False if updated, None if unreachable."""
        items = self.complete_parses(text)
        if not items:
            return None
        if items[0].logical_form == logical_form:
            return True
        gold = next((item for item in items if item.logical_form == logical_form), None)
        if gold is None:
            return None
        for name, value in gold.features().items():
            self.weights[name] = self.weights.get(name, 0.0) + value
        for name, value in items[0].features().items():
            self.weights[name] = self.weights.get(name, 0.0) - value
        self._charts.clear()
        self._candidates.clear()
        return False

    def fit(self, pairs: list[tuple[str, str]], epochs: int = 5) -> dict:
        """Perceptron epochs over (utterance, logical form) pairs; stops early once all are right."""
        outcome: Counter = Counter()
        for _ in range(epochs):
            outcome = Counter(self.update(text, form) for text, form in pairs)
            if not outcome[False]:
                break
        return {"pairs": len(pairs), "right": outcome[True], "unreachable": outcome[None]}

    # --- artifacts -----------------------------------------------------------------------

    def arrays(self) -> dict[str, np.ndarray]:
        names = sorted(self.weights)
        return {"names": np.array(names, dtype=str), "values": np.array([self.weights[n] for n in names])}

    def content_hash(self) -> str:
        return content_hash(self.arrays())

    def save(self, path: Path | str) -> None:
        save_npz(Path(path), self.arrays())

    @staticmethod
    def validate(arrays: dict[str, np.ndarray]) -> None:
        """Refuse (ArtifactError) arrays that are no parser: one finite weight per distinct feature name."""
        names = require(arrays, "names", TEXT, (None,))
        require(arrays, "values", FLOAT, (len(names),))
        check(len(set(names.tolist())) == len(names), "names: a feature appears twice")

    @classmethod
    def load(cls, world: OfficeWorld, path: Path | str, **kwargs) -> SemanticParser:
        arrays = load_npz(Path(path))
        cls.validate(arrays)
        return cls(world, dict(zip(arrays["names"].tolist(), arrays["values"].tolist())), **kwargs)
