"""Answers to the system's questions: yes/no for label queries, an object or
"none of these" for example queries."""
from __future__ import annotations

import re

from services.worlds.predicates import tokenize

YES = {"yes", "yeah", "yep", "yup", "sure", "correct", "right", "definitely", "absolutely", "y", "true"}
NO = {"no", "nope", "nah", "not", "never", "n", "false", "wrong"}
NONE_OF_THESE = re.compile(r"\b(none|nothing|neither|no\s+(?:one|object|such))\b")
NUMBER = re.compile(r"\b(\d+)\b")
CANNOT_TELL = re.compile(r"\b(?:can\W?t|cannot|can not|couldn\W?t|don\W?t|do not) (?:tell|know|say|see)\b|\bnot sure\b"
                         r"|\bunsure\b|\bno idea\b")


def cannot_tell(text: str) -> bool:
    """The person cannot tell (a property a picture cannot show: "light", "soft"): an answer,
    but neither yes nor no."""
    return bool(CANNOT_TELL.search(text.lower()))


def parse_yes_no(text: str) -> bool | None:
    """True / False, or None when the text says neither (or both)."""
    tokens = set(tokenize(text))
    yes, no = bool(tokens & YES), bool(tokens & NO)
    return yes if yes != no else None


def parse_example(text: str, offered: list[int]) -> int | str | None:
    """An object id among `offered`, "none" for "none of these" (or a plain "no": "can you show
    me one?" - "no"), or None if unclear."""
    lowered = text.lower()
    ids = list(dict.fromkeys(int(m) for m in NUMBER.findall(lowered) if int(m) in offered))
    if len(ids) == 1:
        return ids[0]
    if not ids and not cannot_tell(lowered) and (NONE_OF_THESE.search(lowered) or parse_yes_no(lowered) is False):
        return "none"
    return None
