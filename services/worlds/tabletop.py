"""A procedural, seeded tabletop world of everyday objects.

Every object carries one value for each attribute family (category, colour,
size, pattern, weight, hardness, sound, contents).  Visual families show up in
``render()``; the non-visual ones are sensed only through ``haptic()``.  All
randomness is drawn from ``numpy.random.default_rng`` seeded by
``(seed, object id, stream)`` so every object is reproducible on its own,
independent of ``n_objects`` and of the order in which objects are queried.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from statistics import NormalDist
from typing import Callable

import numpy as np
from PIL import Image, ImageDraw

IMAGE_SIZE = 128
HAPTIC_DIM = 16

# Third seed word selecting an independent random stream.  Non-zero on
# purpose: numpy's SeedSequence treats trailing zeros as absent, so
# (seed, id, 0) would collide with render's (seed, id).
_ANNOTATION_STREAM = 1
_HAPTIC_STREAM = 2
_FOLD_STREAM = 3

# family -> {attribute: synonyms (first is canonical)}.  Synonyms are unique
# across attributes, also after Snowball stemming, so a user's word maps to
# at most one attribute.
_VOCABULARY: dict[str, dict[str, list[str]]] = {
    "category": {
        "mug": ["mug", "tankard"],
        "bottle": ["bottle", "flask"],
        "book": ["book", "novel", "volume"],
        "box": ["box", "carton", "crate"],
        "ball": ["ball", "sphere", "orb"],
        "can": ["can", "tin"],
        "bowl": ["bowl", "basin"],
        "cup": ["cup", "teacup", "tumbler"],
        "plate": ["plate", "dish", "platter"],
        "vase": ["vase", "urn"],
        "jar": ["jar", "canister"],
        "shoe": ["shoe", "sneaker", "boot"],
        "block": ["block", "cube", "brick"],
        "cone": ["cone"],
        "bucket": ["bucket", "pail"],
    },
    "colour": {
        "red": ["red", "scarlet", "crimson"],
        "orange": ["orange", "tangerine", "amber"],
        "yellow": ["yellow", "lemon", "golden"],
        "green": ["green", "emerald", "grassy"],
        "teal": ["teal", "turquoise", "aqua"],
        "blue": ["blue", "azure", "cobalt"],
        "purple": ["purple", "violet", "lilac"],
        "pink": ["pink", "rosy", "fuchsia"],
        "brown": ["brown", "chocolate", "tan"],
        "black": ["black", "ebony", "inky"],
        "white": ["white", "ivory", "snowy"],
        "grey": ["grey", "gray", "silver"],
    },
    "size": {
        "small": ["small", "little", "tiny", "mini"],
        "medium": ["medium", "midsize", "average"],
        "big": ["big", "large", "huge", "giant"],
    },
    "pattern": {
        "plain": ["plain", "unpatterned", "patternless"],
        "striped": ["striped", "stripy", "banded"],
        "dotted": ["dotted", "spotted", "spotty"],
        "checkered": ["checkered", "chequered", "checked", "plaid"],
        "zigzag": ["zigzag", "zigzagged", "chevron"],
    },
    "weight": {
        "heavy": ["heavy", "hefty", "weighty"],
        "light": ["light", "lightweight"],
    },
    "hardness": {
        "soft": ["soft", "squishy", "spongy"],
        "hard": ["hard", "rigid", "firm", "stiff"],
    },
    "sound": {
        "rattles": ["rattles", "rattly", "rattling", "noisy"],
        "silent": ["silent", "quiet", "noiseless"],
    },
    "contents": {
        "full": ["full", "filled", "loaded", "stuffed"],
        "empty": ["empty", "hollow", "unfilled"],
    },
}
VISUAL_FAMILIES = ("category", "colour", "size", "pattern")

# Verbs cannot stand before a noun ("the rattles mug"); they go in a clause.
_VERB_WORDS = {"rattles"}

_COLOUR_RGB = {
    "red": (200, 35, 35),
    "orange": (225, 105, 25),
    "yellow": (225, 200, 40),
    "green": (45, 150, 60),
    "teal": (25, 140, 135),
    "blue": (40, 75, 195),
    "purple": (115, 55, 175),
    "pink": (230, 120, 165),
    "brown": (125, 80, 45),
    "black": (30, 30, 32),
    "white": (235, 235, 228),
    "grey": (128, 128, 128),
}
_SIZE_FRACTION = {"small": 0.35, "medium": 0.55, "big": 0.8}
_TABLE_RGB = [(186, 160, 122), (168, 163, 150), (150, 160, 140), (140, 115, 90)]
_WALL_RGB = [(200, 200, 195), (180, 190, 200), (210, 195, 175)]

_CONTAINERS = {"mug", "bottle", "box", "can", "bowl", "cup", "vase", "jar", "bucket"}
# Log-odds offsets making dense categories more often heavy and squashy ones
# more often soft; every combination stays possible.
_HEAVY_BIAS = {"book": 0.8, "block": 0.8, "jar": 0.5, "can": 0.4, "bottle": 0.3,
               "vase": 0.3, "ball": -0.6, "cup": -0.6, "plate": -0.4, "shoe": -0.3,
               "cone": -0.5}
_SOFT_PROB = {"ball": 0.6, "shoe": 0.6, "box": 0.35, "book": 0.3, "cone": 0.3}

# Silhouettes in object units: (0, 0) is the centre, the shape spans about
# [-0.5, 0.5].  "sil" primitives build the mask (and receive the pattern),
# "det" primitives are drawn on top in a darker shade of the object colour.
_VASE_PROFILE = [(-0.5, 0.17), (-0.44, 0.12), (-0.32, 0.1), (-0.15, 0.22),
                 (0.05, 0.3), (0.25, 0.28), (0.42, 0.18), (0.5, 0.15)]
_SHAPES: dict[str, dict[str, list[tuple]]] = {
    "mug": {
        "sil": [("rect", (-0.42, -0.4, 0.18, 0.45)), ("ellipse", (-0.42, -0.47, 0.18, -0.33)),
                ("ellipse", (-0.42, 0.38, 0.18, 0.52)), ("ring", (0.0, -0.26, 0.46, 0.22), 0.09)],
        "det": [("ring", (-0.42, -0.47, 0.18, -0.33), 0.025)],
    },
    "cup": {
        "sil": [("poly", [(-0.36, -0.3), (0.36, -0.3), (0.22, 0.22), (-0.22, 0.22)]),
                ("ellipse", (-0.36, -0.36, 0.36, -0.24)), ("ellipse", (-0.5, 0.16, 0.5, 0.34))],
        "det": [("ring", (-0.36, -0.36, 0.36, -0.24), 0.025), ("ring", (-0.5, 0.16, 0.5, 0.34), 0.02)],
    },
    "bottle": {
        "sil": [("rect", (-0.2, -0.1, 0.2, 0.5)),
                ("poly", [(-0.2, -0.1), (0.2, -0.1), (0.08, -0.3), (-0.08, -0.3)]),
                ("rect", (-0.08, -0.42, 0.08, -0.29)), ("rect", (-0.1, -0.5, 0.1, -0.41))],
        "det": [("rect", (-0.1, -0.5, 0.1, -0.41))],
    },
    "book": {
        "sil": [("rect", (-0.3, -0.5, 0.3, 0.5))],
        "det": [("rect", (-0.3, -0.5, -0.2, 0.5)), ("line", [(-0.2, -0.5), (-0.2, 0.5)], 0.02),
                ("line", [(0.3, -0.5), (0.3, 0.5)], 0.03)],
    },
    "box": {
        "sil": [("rect", (-0.5, -0.22, 0.5, 0.35)), ("rect", (-0.53, -0.35, 0.53, -0.2))],
        "det": [("line", [(-0.53, -0.2), (0.53, -0.2)], 0.03), ("line", [(0.0, -0.35), (0.0, 0.35)], 0.05)],
    },
    "ball": {
        "sil": [("ellipse", (-0.5, -0.5, 0.5, 0.5))],
        "det": [("arc", (-0.5, -0.2, 0.5, 0.2), 0, 180, 0.025)],
    },
    "can": {
        "sil": [("rect", (-0.27, -0.38, 0.27, 0.4)), ("ellipse", (-0.27, -0.46, 0.27, -0.3)),
                ("ellipse", (-0.27, 0.32, 0.27, 0.48))],
        "det": [("ring", (-0.27, -0.46, 0.27, -0.3), 0.03), ("line", [(-0.27, -0.25), (0.27, -0.25)], 0.02),
                ("line", [(-0.27, 0.3), (0.27, 0.3)], 0.02)],
    },
    "bowl": {
        "sil": [("chord", (-0.5, -0.45, 0.5, 0.35), 0, 180), ("ellipse", (-0.5, -0.13, 0.5, 0.03)),
                ("rect", (-0.15, 0.28, 0.15, 0.38))],
        "det": [("ring", (-0.5, -0.13, 0.5, 0.03), 0.025)],
    },
    "plate": {
        "sil": [("ellipse", (-0.5, -0.15, 0.5, 0.15))],
        "det": [("ring", (-0.33, -0.09, 0.33, 0.09), 0.025)],
    },
    "vase": {
        "sil": [("poly", [(w, y) for y, w in _VASE_PROFILE] + [(-w, y) for y, w in reversed(_VASE_PROFILE)])],
        "det": [("line", [(-0.1, -0.32), (0.1, -0.32)], 0.03)],
    },
    "jar": {
        "sil": [("rrect", (-0.3, -0.3, 0.3, 0.48), 0.1), ("rect", (-0.25, -0.48, 0.25, -0.3))],
        "det": [("rect", (-0.25, -0.48, 0.25, -0.3))],
    },
    "shoe": {
        "sil": [("poly", [(-0.5, 0.22), (0.5, 0.22), (0.5, 0.08), (0.38, -0.02), (0.08, -0.08),
                          (-0.12, -0.32), (-0.46, -0.32), (-0.5, -0.05)])],
        "det": [("rect", (-0.5, 0.14, 0.5, 0.22)), ("line", [(-0.05, -0.15), (0.12, -0.02)], 0.025)],
    },
    "block": {
        "sil": [("poly", [(-0.5, -0.2), (-0.2, -0.5), (0.5, -0.5), (0.5, 0.2), (0.2, 0.5), (-0.5, 0.5)])],
        "det": [("line", [(-0.5, -0.2), (0.2, -0.2), (0.5, -0.5)], 0.025),
                ("line", [(0.2, -0.2), (0.2, 0.5)], 0.025)],
    },
    "cone": {
        "sil": [("poly", [(0.0, -0.5), (0.35, 0.4), (-0.35, 0.4)]), ("ellipse", (-0.35, 0.32, 0.35, 0.48))],
        "det": [],
    },
    "bucket": {
        "sil": [("poly", [(-0.38, -0.15), (0.38, -0.15), (0.28, 0.5), (-0.28, 0.5)]),
                ("ellipse", (-0.38, -0.21, 0.38, -0.09)), ("arc", (-0.34, -0.55, 0.34, 0.2), 180, 360, 0.04)],
        "det": [("ring", (-0.38, -0.21, 0.38, -0.09), 0.025)],
    },
}

_STOP_PREFIXES = ["um", "uh", "okay", "hmm", "i think", "i'd say", "so", "well"]
_STOP_SUFFIXES = ["please", "over there", "on the table", "i guess", "i think"]
_INTENSIFIERS = ["very", "really", "kind of", "pretty", "quite", "sort of"]
_DEFAULT_NOUNS = ["one", "thing", "object", "item"]

_MEAN_TABLE_RGB = np.mean(_TABLE_RGB, axis=0)
_YY, _XX = np.mgrid[0:IMAGE_SIZE, 0:IMAGE_SIZE].astype(np.float32) / IMAGE_SIZE - 0.5
_NORMAL_QUANTILES = np.array([NormalDist().inv_cdf((k + 0.5) / 256) for k in range(256)], np.float32)


def _footprint(primitives: list[tuple]) -> tuple[float, float, float]:
    """(left, right, bottom) of a silhouette in object units, to place its shadow."""
    xs, ys = [], []
    for kind, *args in primitives:
        points = args[0] if kind in ("poly", "line") else [args[0][:2], args[0][2:]]
        xs += [x for x, _ in points]
        ys += [y for _, y in points]
    return min(xs), max(xs), max(ys)


_FOOTPRINT = {category: _footprint(shape["sil"]) for category, shape in _SHAPES.items()}


@dataclass(frozen=True)
class WorldObject:
    id: int
    attributes: dict[str, str]  # family -> value


class TabletopWorld:
    name = "tabletop"

    def __init__(self, n_objects: int = 3000, seed: int = 0):
        check_world_size(n_objects, seed)
        self.n_objects = n_objects
        self.seed = seed
        self.families: dict[str, list[str]] = {f: list(v) for f, v in _VOCABULARY.items()}
        self.attributes: list[str] = [a for values in self.families.values() for a in values]
        self.synonyms: dict[str, list[str]] = {
            a: list(words) for values in _VOCABULARY.values() for a, words in values.items()}
        self._family_of = {a: f for f, values in self.families.items() for a in values}
        self.objects: list[WorldObject] = [self._sample_object(i) for i in range(n_objects)]

    # ------------------------------------------------------------------ annotations
    def _sample_object(self, object_id: int) -> WorldObject:
        rng = np.random.default_rng((self.seed, object_id, _ANNOTATION_STREAM))
        pick = lambda family: self.families[family][rng.integers(len(self.families[family]))]
        category, colour, size, pattern = (pick(f) for f in VISUAL_FAMILIES)
        full = rng.random() < (0.55 if category in _CONTAINERS else 0.2)
        # Bigger, fuller and denser things tend to be heavy, but not always.
        heavy_logit = _HEAVY_BIAS.get(category, 0.0) + (self.families["size"].index(size) - 1) \
            + (0.8 if full else -0.4)
        heavy = rng.random() < 1.0 / (1.0 + math.exp(-heavy_logit))
        soft = rng.random() < _SOFT_PROB.get(category, 0.15)
        rattles = rng.random() < (0.55 if full else 0.15)
        return WorldObject(object_id, {
            "category": category, "colour": colour, "size": size, "pattern": pattern,
            "weight": "heavy" if heavy else "light",
            "hardness": "soft" if soft else "hard",
            "sound": "rattles" if rattles else "silent",
            "contents": "full" if full else "empty",
        })

    def _object(self, object_id: int) -> WorldObject:
        if not 0 <= object_id < self.n_objects:
            raise IndexError(f"object id {object_id} out of range [0, {self.n_objects})")
        return self.objects[object_id]

    def has(self, object_id: int, attribute: str) -> bool:
        family = self._family_of.get(attribute)
        if family is None:
            raise ValueError(f"unknown attribute {attribute!r}")
        return self._object(object_id).attributes[family] == attribute

    def name_of(self, object_id: int) -> str:
        """What it is called: its visible attributes, "large red striped mug"."""
        attributes = self._object(object_id).attributes
        return " ".join(attributes[f] for f in ("size", "colour", "pattern", "category") if f in attributes)

    def attributes_for_word(self, word: str, stem: Callable[[str], str]) -> set[str]:
        target = stem(word.lower())
        return {a for a, words in self.synonyms.items() if any(stem(w) == target for w in words)}

    # ------------------------------------------------------------------ language
    def describe(self, object_id: int, rng: np.random.Generator) -> str:
        attrs = self._object(object_id).attributes
        n_attrs = int(rng.integers(1, 5))
        with_category = rng.random() < 0.7
        others = [f for f in self.families if f != "category"]
        chosen = [others[i] for i in rng.permutation(len(others))[:n_attrs - 1 if with_category else n_attrs]]
        words = [self._synonym(attrs[f], rng) for f in chosen]
        noun = self._synonym(attrs["category"], rng) if with_category else None
        adjs = [self._intensify(w, rng) for w in words if w not in _VERB_WORDS]
        verbs = [w for w in words if w in _VERB_WORDS]
        text = self._template(adjs, verbs, noun, rng)
        if rng.random() < 0.2:
            text = f"{_STOP_PREFIXES[rng.integers(len(_STOP_PREFIXES))]} {text}"
        if rng.random() < 0.15:
            text = f"{text} {_STOP_SUFFIXES[rng.integers(len(_STOP_SUFFIXES))]}"
        return re.sub(r"[a-z]{3,}", lambda m: typo(m.group(), rng), text)

    def _synonym(self, attribute: str, rng: np.random.Generator) -> str:
        words = self.synonyms[attribute]
        # The canonical word is the most common choice, as in real speech.
        return words[0] if rng.random() < 0.5 else words[rng.integers(len(words))]

    @staticmethod
    def _intensify(word: str, rng: np.random.Generator) -> str:
        if rng.random() < 0.12:
            return f"{_INTENSIFIERS[rng.integers(len(_INTENSIFIERS))]} {word}"
        return word

    @staticmethod
    def _template(adjs: list[str], verbs: list[str], noun: str | None, rng: np.random.Generator) -> str:
        det = ["the", "a", "that", "this"][rng.integers(4)]
        head = noun or _DEFAULT_NOUNS[rng.integers(len(_DEFAULT_NOUNS))]
        clause = f" that {' and '.join(verbs)}" if verbs else ""
        listed = " and ".join(adjs) if len(adjs) <= 2 else ", ".join(adjs[:-1]) + " and " + adjs[-1]
        options = [
            _article(det, " ".join(adjs + [head])) + clause,  # "the heavy scarlet mug"
            "it's " + _article("a", " ".join(adjs + [head])) + clause,  # "it's a small dotted thing"
        ]
        if adjs:
            # "a mug that is red and striped", "the cup that is hard and rattles"
            options.append(_article(det, head) + " that is " + listed + "".join(f" and {v}" for v in verbs))
        if noun is None:
            options.append("something" + (f" {listed}" if adjs else "") + clause)  # "something big and soft"
        else:
            options.append("i'm looking for " + _article("a", " ".join(adjs + [noun])) + clause)
            if adjs:
                options.append(f"the {noun}, {listed}" + clause)  # "the vase, pink and heavy"
        return options[rng.integers(len(options))]

    # ------------------------------------------------------------------ perception
    def render(self, object_id: int) -> np.ndarray:
        attrs = self._object(object_id).attributes
        rng = np.random.default_rng((self.seed, object_id))
        size = IMAGE_SIZE

        scene = _table_background(rng)
        extent = _SIZE_FRACTION[attrs["size"]] * size * rng.uniform(0.93, 1.07)
        slack = max(2.0, (size - extent) / 2 * 0.7)
        cx, cy = size / 2 + rng.uniform(-slack, slack, size=2)
        pose = _Pose(cx, cy, extent, math.radians(rng.uniform(-25, 25)))

        left, right, bottom = _FOOTPRINT[attrs["category"]]
        shadow = Image.new("L", (size, size), 0)
        ImageDraw.Draw(shadow).ellipse((cx + left * extent, cy + (bottom - 0.06) * extent,
                                        cx + right * extent, cy + (bottom + 0.06) * extent), fill=77)
        scene.paste((0, 0, 0), (0, 0), shadow)  # black at 77/255 darkens the table by 30%
        _draw_clutter(ImageDraw.Draw(scene), rng)

        colour = np.clip(np.array(_COLOUR_RGB[attrs["colour"]]) + rng.normal(0, 8, 3), 0, 255)
        luminance = colour @ np.array([0.299, 0.587, 0.114]) / 255
        # Pattern and details contrast with the fill: darker on light colours,
        # lighter on dark ones, keeping the hue so the colour stays nameable.
        shade = colour * 0.6 if luminance > 0.45 else colour + (255 - colour) * 0.4
        fill, shade = tuple(int(c) for c in colour), tuple(int(c) for c in shade)

        shape = _SHAPES[attrs["category"]]
        # The silhouette is drawn at 2x and box-filtered down: cheap anti-aliasing.
        mask = Image.new("L", (2 * size, 2 * size), 0)
        _draw_primitives(ImageDraw.Draw(mask), shape["sil"], pose.scaled(2), 255)
        layer = Image.new("RGB", (size, size), fill)
        layer_draw = ImageDraw.Draw(layer)
        _draw_pattern(layer_draw, attrs["pattern"], pose, shade, rng)
        _draw_primitives(layer_draw, shape["det"], pose, shade)
        scene.paste(layer, (0, 0), mask.reduce(2))

        # Lighting: a brightness ramp in a random direction and a warm/cool tint.
        direction = rng.uniform(0, 2 * math.pi)
        brightness = (_XX * math.cos(direction) + _YY * math.sin(direction)) * np.float32(rng.uniform(0, 0.25)) \
            + np.float32(rng.uniform(0.85, 1.1))
        temperature = rng.uniform(-0.06, 0.06)
        image = np.asarray(scene, np.float32)
        image *= brightness[..., None]
        image *= np.array([1 + temperature, 1, 1 - temperature], np.float32)
        image += gaussian_noise(rng, image.shape, sigma=rng.uniform(2, 7))
        return np.clip(image, 0, 255, out=image).astype(np.uint8)

    def haptic(self, object_id: int) -> np.ndarray:
        attrs = self._object(object_id).attributes
        rng = np.random.default_rng((self.seed, object_id, _HAPTIC_STREAM))
        w = 1.0 if attrs["weight"] == "heavy" else -1.0
        h = 1.0 if attrs["hardness"] == "hard" else -1.0
        r = 1.0 if attrs["sound"] == "rattles" else -1.0
        c = 1.0 if attrs["contents"] == "full" else -1.0
        s = self.families["size"].index(attrs["size"]) - 1.0
        # Each property drives a few noisy, partly shared sensor channels, so
        # they are learnable but no single channel is a perfect oracle.
        signal = np.array([
            0.9 * w + 0.2 * s,   # lift force
            0.6 * w + 0.4 * h,   # grip pressure
            -0.9 * h,            # compliance under squeeze
            0.5 * h + 0.3 * c,   # tap pitch
            1.0 * r,             # shake: rattle energy
            0.8 * c + 0.3 * w,   # shake: sloshing inertia
            0.5 * r - 0.3 * h,   # shake: noise spectrum
            0.7 * s,             # grip width
        ])
        noise_scale = np.array([0.6, 0.7, 0.6, 0.8, 0.7, 0.7, 0.8, 0.5])
        out = np.empty(HAPTIC_DIM, np.float32)
        out[:8] = signal + rng.normal(0, 1, 8) * noise_scale
        out[8:] = rng.normal(0, 1, HAPTIC_DIM - 8)  # uninformative sensor channels
        return out

    def folds(self, n_folds: int) -> list[np.ndarray]:
        return seeded_folds(self.n_objects, n_folds, (self.seed, self.n_objects, _FOLD_STREAM))


def check_world_size(n_objects: int, seed: int) -> None:
    """The arguments every world takes (shared by the worlds)."""
    if n_objects < 1:
        raise ValueError(f"n_objects must be >= 1, got {n_objects}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")


def seeded_folds(n_objects: int, n_folds: int, key) -> list[np.ndarray]:
    """Disjoint folds covering every object id, shuffled by `key` (shared by the worlds)."""
    if not 1 <= n_folds <= n_objects:
        raise ValueError(f"n_folds must be in [1, {n_objects}], got {n_folds}")
    order = np.random.default_rng(key).permutation(n_objects)
    return [np.sort(fold) for fold in np.array_split(order, n_folds)]


def _article(det: str, phrase: str) -> str:
    if det == "a" and phrase[0] in "aeiou":
        return f"an {phrase}"
    return f"{det} {phrase}"


def typo(word: str, rng: np.random.Generator, rate: float = 0.05) -> str:
    """With probability `rate`, swap two neighbouring letters or drop one (shared by the worlds)."""
    if rng.random() >= rate:
        return word
    i = int(rng.integers(len(word) - 1))
    if rng.random() < 0.5:
        return word[:i] + word[i + 1] + word[i] + word[i + 2:]
    return word[:i] + word[i + 1:]


def gaussian_noise(rng: np.random.Generator, shape: tuple[int, ...], sigma: float) -> np.ndarray:
    # Random bytes through an inverse-CDF table: normal noise quantised to
    # 256 levels, several times cheaper than rng.normal.
    table = _NORMAL_QUANTILES * np.float32(sigma)
    return table[np.frombuffer(rng.bytes(math.prod(shape)), np.uint8)].reshape(shape)


def _table_background(rng: np.random.Generator) -> Image.Image:
    size = IMAGE_SIZE
    table = np.array(_TABLE_RGB[rng.integers(len(_TABLE_RGB))]) + rng.normal(0, 6, 3)
    # Wood-like grain: smooth random streaks along rows (pixel noise comes later).
    grain = np.convolve(rng.normal(0, 1, size + 8), np.ones(9) / 3, mode="valid")[:size]
    rows = table + grain[:, None] * 6
    wall_rows = int(rng.integers(0, 36))
    if wall_rows:
        rows[:wall_rows] = np.array(_WALL_RGB[rng.integers(len(_WALL_RGB))]) + rng.normal(0, 6, 3)
    column = Image.fromarray(np.clip(rows, 0, 255).astype(np.uint8)[:, None, :])
    return column.resize((size, size), Image.NEAREST)


def _draw_clutter(draw: ImageDraw.ImageDraw, rng: np.random.Generator) -> None:
    for _ in range(int(rng.integers(2, 6))):
        # Muted: mostly a table colour with a tint of a random hue.
        tint = tuple(int(v) for v in 0.7 * _MEAN_TABLE_RGB + 0.3 * rng.uniform(0, 255, 3))
        x, y = rng.uniform(0, IMAGE_SIZE, 2)
        r = rng.uniform(2, 7)
        kind = rng.integers(3)
        if kind == 0:
            draw.ellipse((x - r, y - r, x + r, y + r), fill=tint)
        elif kind == 1:
            draw.rectangle((x - r, y - r / 2, x + r, y + r / 2), fill=tint)
        else:
            x2, y2 = x + rng.uniform(-15, 15), y + rng.uniform(-15, 15)
            draw.line((x, y, x2, y2), fill=tint, width=int(rng.integers(1, 3)))


class _Pose:
    """Maps object units (centre (0, 0), shape within about [-0.5, 0.5]) to
    image pixels: scale by the object's extent, rotate, translate.  Drawing
    primitives directly in posed coordinates avoids rotating raster layers."""

    def __init__(self, cx: float, cy: float, extent: float, angle: float, scale: float = 1.0):
        self.cx, self.cy, self.extent, self.angle, self.scale = cx, cy, extent, angle, scale
        self.px_per_unit = extent * scale
        c, s = math.cos(angle) * self.px_per_unit, math.sin(angle) * self.px_per_unit
        self._matrix = np.array([[c, -s], [s, c]])
        self._offset = np.array([cx, cy]) * scale

    def scaled(self, scale: float) -> _Pose:
        return _Pose(self.cx, self.cy, self.extent, self.angle, scale)

    def __call__(self, points) -> list[tuple[float, float]]:
        return [tuple(p) for p in (np.asarray(points, float) @ self._matrix.T + self._offset).tolist()]

    def width(self, units: float) -> int:
        return max(1, round(units * self.px_per_unit))


def _ellipse_points(box: tuple, start: float = 0.0, stop: float = 360.0, n: int = 32) -> np.ndarray:
    """Points along an ellipse inscribed in box, angles in degrees clockwise from 3 o'clock (as PIL)."""
    x0, y0, x1, y1 = box
    t = np.radians(np.linspace(start, stop, max(3, round(n * (stop - start) / 360)) + 1))
    return np.stack([(x0 + x1) / 2 + (x1 - x0) / 2 * np.cos(t), (y0 + y1) / 2 + (y1 - y0) / 2 * np.sin(t)], 1)


def _rounded_rect_points(box: tuple, radius: float) -> np.ndarray:
    x0, y0, x1, y1 = box
    r = radius
    corners = [((x1 - r, y1 - r), 0), ((x0 + r, y1 - r), 90), ((x0 + r, y0 + r), 180), ((x1 - r, y0 + r), 270)]
    return np.concatenate([_ellipse_points((x - r, y - r, x + r, y + r), a, a + 90, 24) for (x, y), a in corners])


def _rect_points(box: tuple) -> list[tuple[float, float]]:
    x0, y0, x1, y1 = box
    return [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]


def _draw_primitives(draw: ImageDraw.ImageDraw, primitives: list[tuple], pose: _Pose, colour) -> None:
    for kind, *args in primitives:
        if kind == "rect":
            draw.polygon(pose(_rect_points(args[0])), fill=colour)
        elif kind == "rrect":
            draw.polygon(pose(_rounded_rect_points(args[0], args[1])), fill=colour)
        elif kind == "ellipse":
            draw.polygon(pose(_ellipse_points(args[0])), fill=colour)
        elif kind == "ring":
            draw.line(pose(_ellipse_points(args[0])), fill=colour, width=pose.width(args[1]), joint="curve")
        elif kind == "chord":
            draw.polygon(pose(_ellipse_points(args[0], args[1], args[2])), fill=colour)
        elif kind == "arc":
            draw.line(pose(_ellipse_points(args[0], args[1], args[2])), fill=colour, width=pose.width(args[3]),
                      joint="curve")
        elif kind == "poly":
            draw.polygon(pose(args[0]), fill=colour)
        elif kind == "line":
            draw.line(pose(args[0]), fill=colour, width=pose.width(args[1]))
        else:
            raise ValueError(f"unknown primitive {kind!r}")


def _draw_pattern(draw: ImageDraw.ImageDraw, pattern: str, pose: _Pose, colour, rng: np.random.Generator) -> None:
    """Draws the pattern over the object's area; the silhouette mask clips it later."""
    if pattern == "plain":
        return
    # Pattern scale follows the object so that small objects still show it (>= 5 px period).
    period = max(5.0 / pose.extent, 1 / 6)
    steps = np.arange(-0.6 - rng.uniform(0, period), 0.6 + period, period)
    if pattern == "striped":
        for y in steps:
            draw.polygon(pose(_rect_points((-0.6, y, 0.6, y + period / 2))), fill=colour)
    elif pattern == "dotted":
        r = period * 0.28 * pose.extent
        for row, y in enumerate(steps):
            for px, py in pose([(x, y) for x in steps + (period / 2 if row % 2 else 0)]):
                draw.ellipse((px - r, py - r, px + r, py + r), fill=colour)
    elif pattern == "checkered":
        for row, y in enumerate(steps):
            for col, x in enumerate(steps):
                if (row + col) % 2 == 0:
                    draw.polygon(pose(_rect_points((x, y, x + period, y + period))), fill=colour)
    elif pattern == "zigzag":
        xs = np.arange(steps[0], 0.6 + period, period / 2)
        for y in steps[::2]:
            points = [(x, y + (period / 2 if k % 2 else 0)) for k, x in enumerate(xs)]
            draw.line(pose(points), fill=colour, width=pose.width(period / 4), joint="curve")
    else:
        raise ValueError(f"unknown pattern {pattern!r}")
