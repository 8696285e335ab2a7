"""Per-turn random generators from the dialog's seed and turn: a replayed turn draws the same
numbers, whichever instance handles it."""
from __future__ import annotations

import zlib

import numpy as np


def turn_rng(*parts: object) -> np.random.Generator:
    return np.random.default_rng(zlib.crc32("/".join(map(str, parts)).encode()))
