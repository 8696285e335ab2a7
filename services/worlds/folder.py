"""A world from a folder of your own images (`--world images:DIR`).

Every image file in DIR (`.png`, `.jpg`, `.jpeg`, `.webp`, `.bmp`, `.gif`; sorted by name; the
first `n_objects`) is one object, shown at IMAGE_SIZE x IMAGE_SIZE (centre-cropped to a square).
What people may call it comes from an optional `annotations.jsonl` in DIR, one JSON object per
line:

    {"image": "mug.jpg", "words": ["red", "heavy", "mug"], "description": "the heavy red mug"}

- `image`: the file's name in DIR (required);
- `words`: what it is and what applies to it: names and attributes, as a person would write them;
- `description` (optional): a string, or a list of strings, a simulated user describes it with.

An image the file does not mention is named by its file name: `red_mug.jpg` is "red mug".
Predicates are the stems of the words (section 4.3); any predicate an image's words lack counts as
negative, as in the emoji and Visual Genome worlds. Mistakes are refused with the file and the line.
There is no haptic channel. The world's name carries the images' content hash, so the feature cache
(services/worlds/features.py) is recomputed when an image changes and shared when none did.
"""
from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from services.worlds.datasets import DatasetError, predicates_of
from services.worlds.predicates import stem, tokenize
from services.worlds.tabletop import seeded_folds

IMAGE_SIZE = 128  # what the extractors take (as the built-in worlds render)
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp", ".bmp", ".gif")
ANNOTATIONS = "annotations.jsonl"
_FOLD_STREAM = 5


@dataclass(frozen=True)
class FolderObject:
    id: int
    file: str  # the image's name in the folder
    words: tuple[str, ...]  # as written
    descriptions: tuple[str, ...]
    attributes: dict[str, tuple[str, ...]]  # {"words": predicate stems}


def words_of_file_name(name: str) -> list[str]:
    """`red_mug-2.jpg` -> ["red", "mug"]."""
    return [w for w in re.split(r"[^a-zA-Z]+", Path(name).stem.lower()) if w]


def read_annotations(path: Path, files: set[str]) -> dict[str, tuple[tuple[str, ...], tuple[str, ...]]]:
    """file name -> (words, descriptions), from a JSON Lines file; DatasetError names file and line."""
    found: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {}
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: cannot read it: {exc}") from None
    for number, line in enumerate(lines, 1):
        where = f"{path} line {number}"
        if not line.strip():
            continue
        try:
            entry = json.loads(line)
        except json.JSONDecodeError as exc:
            raise DatasetError(f"{where}: not JSON ({exc.msg}); each line is one object like "
                                 '{"image": "mug.jpg", "words": ["red", "mug"]}') from None
        if not isinstance(entry, dict) or not isinstance(entry.get("image"), str):
            raise DatasetError(f'{where}: needs "image", the name of an image file in {path.parent}')
        image = entry["image"]
        if image not in files:
            raise DatasetError(f"{where}: no image {image!r} in {path.parent}")
        if image in found:
            raise DatasetError(f"{where}: {image!r} is annotated twice")
        unknown = sorted(set(entry) - {"image", "words", "description"})
        if unknown:
            raise DatasetError(f'{where}: unknown field {unknown[0]!r} (fields: "image", "words", "description")')
        words = entry.get("words", [])
        if not isinstance(words, list) or not all(isinstance(w, str) for w in words):
            raise DatasetError(f'{where}: "words" must be a list of strings')
        descriptions = entry.get("description", [])
        descriptions = [descriptions] if isinstance(descriptions, str) else descriptions
        if not isinstance(descriptions, list) or not all(isinstance(d, str) and d.strip() for d in descriptions):
            raise DatasetError(f'{where}: "description" must be a string or a list of strings')
        found[image] = (tuple(words), tuple(descriptions))
    return found


def load_image(path: Path) -> np.ndarray:
    """uint8 (IMAGE_SIZE, IMAGE_SIZE, 3): the image centre-cropped to a square; DatasetError if
    it is no image."""
    try:
        with Image.open(path) as image:
            image = ImageOps.exif_transpose(image).convert("RGB")  # as the camera held it
            return np.asarray(ImageOps.fit(image, (IMAGE_SIZE, IMAGE_SIZE), Image.BILINEAR), np.uint8)
    except (OSError, UnidentifiedImageError, Image.DecompressionBombError, SyntaxError) as exc:
        raise DatasetError(f"{path}: not an image opal can read ({exc})") from None


class ImageFolderWorld:
    HAPTIC_DIM = 0

    def __init__(self, directory: str | Path, n_objects: int | None = None, seed: int = 0):
        self.directory = Path(directory)
        if not self.directory.is_dir():
            raise DatasetError(f"{self.directory}: no such folder (--world images:DIR takes a folder of images)")
        files = sorted(p.name for p in self.directory.iterdir()
                       if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)[:n_objects]
        if not files:
            raise DatasetError(f"{self.directory}: no images ({', '.join(IMAGE_SUFFIXES)})")
        annotations_file = self.directory / ANNOTATIONS
        annotated = read_annotations(annotations_file, set(files)) if annotations_file.exists() else {}
        self.seed = seed
        self.n_objects = len(files)
        self.objects: list[FolderObject] = []
        for i, file in enumerate(files):
            words, descriptions = annotated.get(file, (tuple(words_of_file_name(file)), ()))
            self.objects.append(FolderObject(i, file, words, descriptions, {"words": tuple(predicates_of(words))}))
        digest = hashlib.sha256()
        for file in files:  # the images' bytes, not their annotations: the features depend on the pixels only
            digest.update(file.encode() + b"\0" + hashlib.sha256((self.directory / file).read_bytes()).digest())
        self.name = f"images-{digest.hexdigest()[:16]}"
        forms: dict[str, list[str]] = {}
        for obj in self.objects:
            for token in (t for w in obj.words for t in tokenize(w)):
                if stem(token) in obj.attributes["words"] and token not in forms.setdefault(stem(token), []):
                    forms[stem(token)].append(token)
        self.attributes: list[str] = sorted(forms)
        self.families: dict[str, list[str]] = {"words": list(self.attributes)}
        self.synonyms: dict[str, list[str]] = {p: forms[p] for p in self.attributes}
        self._attribute_set = frozenset(self.attributes)
        self._predicate_sets = [frozenset(o.attributes["words"]) for o in self.objects]

    def _object(self, object_id: int) -> FolderObject:
        if not 0 <= object_id < self.n_objects:
            raise IndexError(f"object id {object_id} out of range [0, {self.n_objects})")
        return self.objects[object_id]

    def file_of(self, object_id: int) -> str:
        """The image's file name in the folder."""
        return self._object(object_id).file

    def name_of(self, object_id: int) -> str:
        """The photo: its file name."""
        return self.file_of(object_id)

    def predicates(self, object_id: int) -> list[str]:
        return list(self._object(object_id).attributes["words"])

    def has(self, object_id: int, attribute: str) -> bool:
        if attribute not in self._attribute_set:
            raise ValueError(f"unknown attribute {attribute!r}")
        return attribute in self._predicate_sets[self._object(object_id).id]

    def describe(self, object_id: int, rng: np.random.Generator) -> str:
        """One of its descriptions, else "the" and some of its words (its file name's words at least)."""
        obj = self._object(object_id)
        if obj.descriptions:
            return obj.descriptions[int(rng.integers(len(obj.descriptions)))]
        words = list(obj.words) or [Path(obj.file).stem]
        count = int(rng.integers(1, min(3, len(words)) + 1))
        return "the " + " ".join(words[i] for i in sorted(rng.choice(len(words), size=count, replace=False)))

    def render(self, object_id: int) -> np.ndarray:
        return load_image(self.directory / self._object(object_id).file)

    def haptic(self, object_id: int) -> np.ndarray:
        self._object(object_id)
        return np.zeros(0, np.float32)

    def folds(self, n_folds: int) -> list[np.ndarray]:
        return seeded_folds(self.n_objects, n_folds, (self.seed, self.n_objects, _FOLD_STREAM))
