"""Simulated users who answer from the world's annotations (section 4.5).

A predicate (a stem) applies to an object when it is the stem of a word for one of the
object's attributes; anything else (typos, words the world has no attribute for) does not.
"""
from __future__ import annotations

import numpy as np

from services.worlds.predicates import stem


class SimulatedUser:
    def __init__(self, world):
        self.world = world
        self.attributes_of_stem: dict[str, set[str]] = {}
        for attribute, words in world.synonyms.items():
            for word in words:
                for token in word.split():
                    self.attributes_of_stem.setdefault(stem(token), set()).add(attribute)

    def applies(self, predicate: str, object_id: int) -> bool:
        return any(self.world.has(object_id, a) for a in self.attributes_of_stem.get(predicate, ()))

    def describe(self, object_id: int, rng: np.random.Generator) -> str:
        return self.world.describe(object_id, rng)

    def answer_label(self, predicate: str, object_id: int) -> str:
        return "yes" if self.applies(predicate, object_id) else "no"

    def answer_example(self, predicate: str, offered: list[int], rng: np.random.Generator) -> str:
        fitting = [o for o in offered if self.applies(predicate, o)]
        return f"this one: {int(rng.choice(fitting))}" if fitting else "none of these"
