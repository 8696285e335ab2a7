"""Worlds from users' local copies of the thesis' datasets, with their precomputed features.

- Visual Genome (chapter 5): `attributes.json` (per image, objects with `names` and
  `attributes`), optionally `region_descriptions.json` (phrases). An object's predicates are
  the stems of its names and attributes; an object without a predicate is skipped; a
  predicate absent from an object's list counts as negative (section 5.3).
- iMaterialist (chapter 6): the competition's `train.json` / `validation.json`
  (`{"images": [{"imageId", "url"}], "annotations": [{"imageId", "labelId": [..]}]}`) and a
  label-names file (`label_names.json`: `{labelId: name}`; the competition's json holds ids
  only, and users describe with words). An image's predicates are the stems of its label names.
- Features: `features.npz` with arrays `ids` (the object ids / image ids, as strings) and
  `features` (n, d), or `features.npy` plus `ids.txt` (one id per line). Rows are matched to
  objects by id; objects without features are dropped. Loaded with allow_pickle=False.

Both worlds expose the same interface as the tabletop world (objects, attributes,
synonyms, has, describe, folds), so simulated users and experiments run on them unchanged.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.worlds.predicates import STOP_WORDS, stem, tokenize
from services.worlds.tabletop import seeded_folds


class DatasetError(ValueError):
    pass


@dataclass(frozen=True)
class DatasetObject:
    id: int  # index in the world
    source_id: str  # the dataset's own id
    words: tuple[str, ...]  # names / attributes / label names, as written
    attributes: dict[str, str]  # {"words": " ".join(predicates)}, like the tabletop world's families


def load_features(directory: Path) -> dict[str, np.ndarray]:
    """source id -> feature vector."""
    directory = Path(directory)
    if (directory / "features.npz").exists():
        with np.load(directory / "features.npz", allow_pickle=False) as data:
            ids, features = [str(i) for i in data["ids"].tolist()], data["features"]
    elif (directory / "features.npy").exists() and (directory / "ids.txt").exists():
        features = np.load(directory / "features.npy", allow_pickle=False)
        ids = (directory / "ids.txt").read_text().split()
    else:
        raise DatasetError(f"{directory}: no features.npz (ids, features) or features.npy + ids.txt")
    if len(ids) != len(features):
        raise DatasetError(f"{directory}: {len(ids)} ids but {len(features)} feature rows")
    return dict(zip(ids, np.asarray(features, dtype=np.float32)))


def predicates_of(words) -> list[str]:
    """The stems of the words' tokens, without stop words, in order."""
    found = []
    for word in words:
        for token in tokenize(word):
            if token not in STOP_WORDS and len(token) > 1 and stem(token) not in found:
                found.append(stem(token))
    return found


class DatasetWorld:
    """Objects with word lists and precomputed features."""

    name = "dataset"

    def __init__(self, entries: list[tuple[str, list[str]]], features: dict[str, np.ndarray], seed: int = 0):
        self.seed = seed
        self.objects: list[DatasetObject] = []
        rows = []
        for source_id, words in entries:
            predicates = predicates_of(words)
            if predicates and source_id in features:
                self.objects.append(DatasetObject(len(self.objects), source_id, tuple(words),
                                                  {"words": " ".join(predicates)}))
                rows.append(features[source_id])
        if not self.objects:
            raise DatasetError("no object has both predicates and features")
        self.features = np.stack(rows)
        self.n_objects = len(self.objects)
        self._predicates = [set(o.attributes["words"].split()) for o in self.objects]
        forms: dict[str, set[str]] = {}
        for obj in self.objects:
            for word in obj.words:
                for token in tokenize(word):
                    forms.setdefault(stem(token), set()).add(token)
        self.attributes = sorted(set().union(*self._predicates))
        self.synonyms = {p: sorted(forms.get(p, {p})) for p in self.attributes}
        self.families = {"words": self.attributes}

    def has(self, object_id: int, attribute: str) -> bool:
        return attribute in self._predicates[object_id]

    def name_of(self, object_id: int) -> str:
        """Its words, and the dataset's own id."""
        obj = self.objects[object_id]
        return f"{' '.join(obj.words)} ({obj.source_id})"

    def haptic(self, object_id: int) -> np.ndarray:
        return np.zeros(0, np.float32)  # precomputed visual features only

    def predicates_of(self, object_id: int) -> list[str]:
        return self.objects[object_id].attributes["words"].split()

    def describe(self, object_id: int, rng: np.random.Generator) -> str:
        """Some of the object's own words, in the dataset's wording."""
        words = list(self.objects[object_id].words)
        chosen = [words[i] for i in sorted(rng.choice(len(words), size=int(rng.integers(1, min(3, len(words)) + 1)),
                                                      replace=False))]
        return " ".join(chosen)

    def folds(self, n_folds: int) -> list[np.ndarray]:
        return seeded_folds(self.n_objects, n_folds, self.seed)


def _read_json(path: Path):
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DatasetError(f"cannot read {path}: {exc}") from None


class VisualGenomeWorld(DatasetWorld):
    name = "visual-genome"

    def __init__(self, directory: str | Path, seed: int = 0):
        directory = Path(directory)
        entries = []
        for image in _read_json(directory / "attributes.json"):
            for obj in image.get("attributes", []):
                words = list(obj.get("attributes", [])) + list(obj.get("names", []))
                entries.append((str(obj["object_id"]), words))
        super().__init__(entries, load_features(directory), seed)
        phrases = directory / "region_descriptions.json"
        self.regions = sum(len(i.get("regions", [])) for i in _read_json(phrases)) if phrases.exists() else 0


class IMaterialistWorld(DatasetWorld):
    name = "imaterialist"

    def __init__(self, directory: str | Path, split: str = "train", seed: int = 0):
        directory = Path(directory)
        data = _read_json(directory / f"{split}.json")
        names_file = directory / "label_names.json"
        if not names_file.exists():
            raise DatasetError(f"{names_file} is missing: a {{labelId: name}} map is needed to talk about labels")
        names = {str(k): v for k, v in _read_json(names_file).items()}
        entries = [(str(a["imageId"]), [names[str(label)] for label in a.get("labelId", []) if str(label) in names])
                   for a in data.get("annotations", [])]
        super().__init__(entries, load_features(directory), seed)
