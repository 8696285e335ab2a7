"""Predicate extraction for descriptions (section 4.3): every token that is not a
stop word (sklearn's list plus dialog fillers) is a perceptual predicate, identified by its stem."""
from __future__ import annotations

import re
import threading
import unicodedata

import snowballstemmer
from sklearn.feature_extraction.text import ENGLISH_STOP_WORDS

_local = threading.local()  # snowball stemmers keep state while stemming: one per thread
# Spoken-dialog fillers and generic nouns, on top of sklearn's written-English stop words:
# they describe nothing, and as predicates they would soak up the agent's questions.
DIALOG_FILLERS = frozenset({
    "um", "uh", "hmm", "er", "okay", "ok", "guess", "think", "say", "please", "like", "really", "pretty",
    "quite", "kind", "sort", "thing", "things", "object", "objects", "item", "items", "table", "look", "looks"})
STOP_WORDS = ENGLISH_STOP_WORDS | DIALOG_FILLERS
_TOKEN = re.compile(r"[^\W\d_]+")  # runs of letters, of any script


def tokenize(text: str) -> list[str]:
    """Lower-case words; accents dropped ("rötlich" -> "rotlich", as the emoji world's names), so that
    a letter outside a-z never splits a word into pieces the person did not type ("r", "tlich")."""
    decomposed = unicodedata.normalize("NFKD", text.lower())
    return _TOKEN.findall("".join(c for c in decomposed if not unicodedata.combining(c)))


def stem(word: str) -> str:
    stemmer = getattr(_local, "stemmer", None)
    if stemmer is None:
        stemmer = _local.stemmer = snowballstemmer.stemmer("english")
    return stemmer.stemWord(word.lower())


def predicate_words(text: str) -> dict[str, str]:
    """Each predicate (the stem of a non-stop-word token: its identity, shared by "stripes" and
    "striped") -> the word the user typed first for it (what a question should say back), in
    first occurrence order."""
    words: dict[str, str] = {}
    for token in tokenize(text):
        if token not in STOP_WORDS and len(token) >= 2:
            words.setdefault(stem(token), token)
    return words


def extract_predicates(text: str) -> list[str]:
    """Stems of the non-stop-word tokens, first occurrence order, no repeats."""
    return list(predicate_words(text))
