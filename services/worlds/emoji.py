"""A world of real emoji images with their real, human-written names (section 5.3).

The analogue of Visual Genome: an open vocabulary of words written by people
(the Unicode CLDR names and the GitHub/Slack aliases of ``emoji.EMOJI_DATA``),
attached to real images (the Noto colour emoji glyphs).  Labels are sparse
and noisy: an emoji has exactly the predicates (word stems) of its names, and
any predicate missing from its names counts as negative, even where a person
would say it applies (a "red apple" is not annotated "fruit").

Objects are (emoji, view) pairs.  The usable emoji (single code point once
variation selectors are stripped, with a non-blank glyph) are ordered by a
seeded permutation and assigned round-robin: object ``i`` shows emoji
``order[i % n_emoji]`` in view ``i // n_emoji``.  Every view is a different
augmentation (scale, rotation, position, background, noise), drawn from a
generator seeded by ``(seed, object id)``, so objects are reproducible on
their own and a smaller world is a prefix of a bigger one.

Emoji have no haptic channel: ``haptic()`` returns an empty vector.
"""

from __future__ import annotations

import functools
import math
import re
import unicodedata
from dataclasses import dataclass
from typing import Callable

import emoji as emoji_lib
import numpy as np
from PIL import Image, ImageDraw, ImageFont

from services.worlds.predicates import extract_predicates, stem, tokenize
from services.worlds.tabletop import check_world_size, gaussian_noise, seeded_folds, typo

IMAGE_SIZE = 128
HAPTIC_DIM = 0
FONT_PATH = "/usr/share/fonts/truetype/noto/NotoColorEmoji.ttf"
FONT_SIZE = 109  # the only size the CBDT bitmap font supports
_GLYPH_CACHE_SIDE = 112  # glyphs are stored at the largest size a view uses
_SCALE_RANGE = (0.45, 0.85)  # glyph side as a fraction of the image side
_MAX_ROTATION = 20.0  # degrees
_TYPO_RATE = 0.04  # per word of three letters or more
_VARIATION_SELECTOR = "\ufe0f"

_ORDER_STREAM = 1
_FOLD_STREAM = 3
_DETERMINERS = ["the", "a", "that", "this"]


@dataclass(frozen=True)
class EmojiObject:
    id: int
    emoji: str  # the glyph, without variation selector
    view: int  # 0 for the first view of this emoji in the world, 1 for the second, ...
    names: tuple[str, ...]  # the emoji's name phrases ("red apple", "apple")
    attributes: dict[str, tuple[str, ...]]  # {"words": predicate stems}


@dataclass(frozen=True)
class _Emoji:
    char: str
    names: tuple[str, ...]  # name phrases, canonical (CLDR) name first
    predicates: tuple[str, ...]


def _phrase(name: str) -> str:
    """':man’s_shoe:' -> 'man s shoe', ':piñata:' -> 'pinata'; tokens as the NLU sees them."""
    text = unicodedata.normalize("NFKD", name.strip(":").replace("_", " "))
    text = "".join(c for c in text if not unicodedata.combining(c))
    return " ".join(tokenize(text))


@functools.cache
def _font() -> ImageFont.FreeTypeFont:
    return ImageFont.truetype(FONT_PATH, FONT_SIZE)


def _draw_glyph(char: str) -> Image.Image | None:
    """The glyph as RGBA cropped to its bounding box, or None if the font draws nothing."""
    canvas = Image.new("RGBA", (160, 160), (0, 0, 0, 0))
    ImageDraw.Draw(canvas).text((8, 8), char, font=_font(), embedded_color=True)
    box = canvas.getchannel("A").getbbox()
    if box is None:
        return None
    glyph = canvas.crop(box)
    if max(glyph.size) < 8:  # a dot or a sliver: nothing to look at
        return None
    return glyph


@functools.lru_cache(maxsize=2048)
def _glyph(char: str) -> Image.Image:
    """Base glyph (RGBA, longest side _GLYPH_CACHE_SIDE), rendered once per process."""
    glyph = _draw_glyph(char)
    if glyph is None:
        raise ValueError(f"the font renders {char!r} blank")
    factor = _GLYPH_CACHE_SIDE / max(glyph.size)
    size = (max(1, round(glyph.width * factor)), max(1, round(glyph.height * factor)))
    return glyph.resize(size, Image.LANCZOS)


@functools.cache
def _catalogue() -> tuple[_Emoji, ...]:
    """Usable emoji in code point order."""
    names: dict[str, list[str]] = {}
    for key, data in emoji_lib.EMOJI_DATA.items():
        char = key.replace(_VARIATION_SELECTOR, "")
        if len(char) != 1:
            continue
        phrases = names.setdefault(char, [])
        # The fully-qualified entry's name first; then the other entries' names and aliases.
        candidates = [data["en"], *data.get("alias", [])]
        if data.get("status") == emoji_lib.STATUS["fully_qualified"]:
            candidates.reverse()
            for phrase in map(_phrase, candidates):
                if phrase in phrases:
                    phrases.remove(phrase)
                phrases.insert(0, phrase)
        else:
            phrases.extend(p for p in map(_phrase, candidates) if p not in phrases)
    catalogue = []
    for char in sorted(names):
        phrases = [p for p in names[char] if p]
        predicates = extract_predicates(" ".join(phrases))
        if not predicates or _draw_glyph(char) is None:
            continue
        catalogue.append(_Emoji(char, tuple(phrases), tuple(predicates)))
    return tuple(catalogue)


class EmojiWorld:
    name = "emoji"
    HAPTIC_DIM = HAPTIC_DIM

    def __init__(self, n_objects: int = 2000, seed: int = 0):
        check_world_size(n_objects, seed)
        self.n_objects = n_objects
        self.seed = seed
        catalogue = _catalogue()
        self.n_emoji = len(catalogue)
        order = np.random.default_rng((seed, _ORDER_STREAM)).permutation(self.n_emoji)
        self._emoji: list[_Emoji] = [catalogue[order[i % self.n_emoji]] for i in range(n_objects)]
        self.objects: list[EmojiObject] = [
            EmojiObject(i, e.char, i // self.n_emoji, e.names, {"words": e.predicates})
            for i, e in enumerate(self._emoji)]

        # The vocabulary is that of the emoji present in this world.
        present = {e.char: e for e in self._emoji}
        forms: dict[str, list[str]] = {}
        for e in sorted(present.values(), key=lambda e: e.char):
            for phrase in e.names:
                for token in phrase.split():
                    predicate = stem(token)
                    if predicate in e.predicates and token not in forms.setdefault(predicate, []):
                        forms[predicate].append(token)
        self.attributes: list[str] = sorted(forms)
        self.families: dict[str, list[str]] = {"words": list(self.attributes)}
        self.synonyms: dict[str, list[str]] = {p: forms[p] for p in self.attributes}
        self._attribute_set = frozenset(self.attributes)
        self._predicate_sets = {char: frozenset(e.predicates) for char, e in present.items()}

    # ------------------------------------------------------------------ annotations
    def _object(self, object_id: int) -> EmojiObject:
        if not 0 <= object_id < self.n_objects:
            raise IndexError(f"object id {object_id} out of range [0, {self.n_objects})")
        return self.objects[object_id]

    def predicates(self, object_id: int) -> list[str]:
        """The object's predicate stems, in name order."""
        return list(self._object(object_id).attributes["words"])

    def has(self, object_id: int, attribute: str) -> bool:
        obj = self._object(object_id)
        if attribute not in self._attribute_set:
            raise ValueError(f"unknown attribute {attribute!r}")
        return attribute in self._predicate_sets[obj.emoji]

    def name_of(self, object_id: int) -> str:
        """The emoji and its CLDR name, "🍎 red apple"."""
        obj = self._object(object_id)
        return f"{obj.emoji} {obj.names[0]}"

    def attributes_for_word(self, word: str, stem: Callable[[str], str]) -> set[str]:
        target = stem(word.lower())
        return {a for a, words in self.synonyms.items() if any(stem(w) == target for w in words)}

    # ------------------------------------------------------------------ language
    def describe(self, object_id: int, rng: np.random.Generator) -> str:
        names = self._object(object_id).names
        # The CLDR name is the usual choice; aliases (":apple:", ":cat:") now and then.
        phrase = names[0] if len(names) == 1 or rng.random() < 0.6 else names[1 + rng.integers(len(names) - 1)]
        r = rng.random()
        if r < 0.25:
            phrase = f"the {phrase}"
        elif r < 0.4:
            phrase = ("an " if phrase[0] in "aeiou" else "a ") + phrase
        elif r < 0.45:
            phrase = f"{_DETERMINERS[2 + rng.integers(2)]} {phrase}"
        return re.sub(r"[a-z]{3,}", lambda m: typo(m.group(), rng, _TYPO_RATE), phrase)

    # ------------------------------------------------------------------ perception
    def render(self, object_id: int) -> np.ndarray:
        obj = self._object(object_id)
        rng = np.random.default_rng((self.seed, object_id))
        size = IMAGE_SIZE
        scene = _background(rng)

        glyph = _glyph(obj.emoji)
        side = rng.uniform(*_SCALE_RANGE) * size
        factor = side / max(glyph.size)
        glyph = glyph.resize((max(1, round(glyph.width * factor)), max(1, round(glyph.height * factor))),
                             Image.BILINEAR)
        glyph = glyph.rotate(rng.uniform(-_MAX_ROTATION, _MAX_ROTATION), resample=Image.BICUBIC, expand=True)
        # Anywhere fully inside the image; centred (and clipped) when the rotated glyph is bigger.
        x = int(rng.integers(0, size - glyph.width + 1)) if glyph.width <= size else (size - glyph.width) // 2
        y = int(rng.integers(0, size - glyph.height + 1)) if glyph.height <= size else (size - glyph.height) // 2
        scene.paste(glyph, (x, y), glyph)

        image = np.asarray(scene, np.float32)
        image *= np.float32(rng.uniform(0.85, 1.1))  # exposure
        image += gaussian_noise(rng, image.shape, sigma=rng.uniform(2, 8))
        return np.clip(image, 0, 255, out=image).astype(np.uint8)

    def haptic(self, object_id: int) -> np.ndarray:
        self._object(object_id)
        return np.zeros(0, np.float32)

    def folds(self, n_folds: int) -> list[np.ndarray]:
        return seeded_folds(self.n_objects, n_folds, (self.seed, self.n_objects, _FOLD_STREAM))


_YY, _XX = np.mgrid[0:IMAGE_SIZE, 0:IMAGE_SIZE].astype(np.float32) / IMAGE_SIZE - 0.5


def _background(rng: np.random.Generator) -> Image.Image:
    """A plain, gradient, striped, checkered or blotchy background in random colours."""
    size = IMAGE_SIZE
    a = rng.uniform(0, 255, 3).astype(np.float32)
    b = np.clip(a + rng.normal(0, 60, 3), 0, 255).astype(np.float32)
    kind = int(rng.integers(5))
    if kind == 0:  # plain
        weight = np.zeros((size, size), np.float32)
    elif kind == 1:  # linear gradient
        angle = rng.uniform(0, 2 * math.pi)
        weight = np.clip(_XX * math.cos(angle) + _YY * math.sin(angle) + 0.5, 0, 1)
    elif kind == 2:  # stripes
        angle = rng.uniform(0, math.pi)
        period = rng.uniform(0.06, 0.25)
        weight = ((_XX * math.cos(angle) + _YY * math.sin(angle)) / period % 1.0 < 0.5).astype(np.float32)
    elif kind == 3:  # checkerboard
        period = rng.uniform(0.08, 0.3)
        weight = (((_XX // period) + (_YY // period)) % 2).astype(np.float32)
    else:  # smooth blotches: upsampled low-resolution noise
        coarse = rng.random((int(rng.integers(3, 9)),) * 2).astype(np.float32)
        weight = np.asarray(Image.fromarray(coarse, "F").resize((size, size), Image.BICUBIC), np.float32)
        weight = np.clip(weight, 0, 1)
    pixels = a + weight[..., None] * (b - a)
    return Image.fromarray(np.clip(pixels, 0, 255).astype(np.uint8), "RGB")
