"""The `embedding` grounding backend for chapter 4/5 dialogs: a ClassifierBank whose predicates
are grounded by one joint embedding (chapter 8, embedding.py) instead of one SVM ensemble each.

  m(p, o) = (p(p, o) - t_p) / max(t_p, 1 - t_p)    in [-1, 1], p the calibrated probability (Eq. 8.6)
  t_p     = the threshold on p that best separates p's labelled objects (F1): Eq. 8.6's p can
            never exceed sigma(B(w)), which may be 1/2, so a fixed 1/2 would decide nothing
  C(p)    = agreement of the decisions p >= t_p with p's labels (kappa or F1, as the
            classifiers'), on the labelled objects; a word without enough labels, or never
            heard at all, gets the mean C and t of the words that have one: the space grounds
            it through its MiniLM vector (open vocabulary), where a per-predicate classifier
            could not.
The trainer refits the embedding on every label of the agent (label and example answers
move the projections); selection and policy see the same PredicateInfo as with classifiers.
With each version come two faiss indexes (section 8.3.2), built once and stored in the same
file: the world's images in the space (retrieval from a large collection: `nearest_objects`)
and the vocabulary's words (candidate clarification words near given images: `close_words`).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from services.models.artifacts import (BOOL, FLOAT, INT, TEXT, ArtifactError, check, load_npz, module_arrays, module_state,
                                require, require_module)
from services.skills.hierarchy.attribute_net import best_thresholds
from services.skills.objects.classifiers import MIN_PER_CLASS, ClassifierBank, PredicateModel, Usage, agreement
from services.skills.objects.embedding import EmbeddingSettings, JointEmbedding
from services.search.vector_index import VectorIndex, check_serialized

GROUNDED = np.zeros(0, dtype=np.float32)  # PredicateModel.weights of a word the embedding grounds
STEPS = 300  # gradient steps of a refit, at least


class EmbeddingBank(ClassifierBank):
    def __init__(self, models: dict[str, PredicateModel], dim: int, embedding: JointEmbedding,
                 vectors: dict[str, np.ndarray], thresholds: dict[str, float], usage: dict[str, Usage] | None = None,
                 dialogs: int = 0, encoder=None):
        super().__init__(models, dim, None, usage, dialogs)
        self.embedding = embedding
        self.vectors = vectors
        self.thresholds = thresholds
        self.encoder = encoder  # a TextEncoder for words never heard; None: they stay ungrounded
        trained = [w for w, m in models.items() if m.has_classifier and m.kappa > 0]
        self.prior = float(np.mean([models[w].kappa for w in trained])) if trained else 0.0
        self.prior_threshold = float(np.mean([thresholds[w] for w in trained])) if trained else 0.5
        self.image_index: VectorIndex | None = None  # set by `index` or `load`
        self.word_index: VectorIndex | None = None
        self._indexed_words: list[str] = []  # the word index's rows

    def index(self, features: np.ndarray) -> "EmbeddingBank":
        """Build the image and word indexes of this version."""
        words = sorted(self.vectors)
        self.image_index = VectorIndex(self.embedding.image_embeddings(features))
        if words:
            self.word_index = VectorIndex(self.embedding.word_embeddings(np.stack([self.vectors[w] for w in words])))
        self._indexed_words = words
        return self

    def nearest_objects(self, predicates: list[str], k: int) -> np.ndarray:
        """The k objects nearest to the mean of the words' points in the space."""
        vectors = np.stack([self.vector(p) for p in predicates])
        query = self.embedding.word_embeddings(vectors).mean(axis=0)
        return self.image_index.search(query, k, threads=1)[1][0]

    def close_words(self, object_ids: list[int], threshold: float, k: int = 64) -> list[str]:
        """Vocabulary words closer than `threshold` (cosine distance) to at least one of the objects,
        among each object's k nearest words."""
        if self.word_index is None:
            return []
        similarities, ids = self.word_index.search(self.image_index.vectors_of(object_ids), k)
        close = {int(i) for row_s, row_i in zip(similarities, ids) for s, i in zip(row_s, row_i) if 1 - s < threshold}
        return [self._indexed_words[i] for i in sorted(close)]

    def vector(self, predicate: str) -> np.ndarray | None:
        if predicate not in self.vectors and self.encoder is not None:
            self.vectors[predicate] = self.encoder.encode([predicate])[0]
        return self.vectors.get(predicate)

    def decision_function(self, predicate: str, X: np.ndarray) -> np.ndarray:
        vector = self.vector(predicate)
        if vector is None or self.kappa(predicate) <= 0:
            return np.zeros(len(X))
        model = self.models.get(predicate)
        t = self.thresholds[predicate] if model is not None and model.has_classifier else self.prior_threshold
        return (self.embedding.predict_proba(X, vector[None, :])[:, 0] - t) / max(t, 1.0 - t)

    def kappa(self, predicate: str) -> float:
        model = self.models.get(predicate)
        if model is not None and model.has_classifier and model.kappa > 0:
            return model.kappa
        return self.prior if predicate in self.vectors or self.encoder is not None else 0.0

    @classmethod
    def train(cls, labels_of: dict[str, dict[int, bool]], features: np.ndarray, encoder, seed: int = 0,
              confidence: str = "kappa", usage: dict[str, Usage] | None = None, dialogs: int = 0,
              settings: EmbeddingSettings | None = None) -> "EmbeddingBank":
        """Fit the embedding on every word's labels (object id -> value) and measure each C(p)."""
        words = sorted(labels_of)
        vectors = encoder.encode(words) if words else np.zeros((0, 384), dtype=np.float32)
        matrix = np.zeros((len(features), len(words)), dtype=np.int8)
        for j, word in enumerate(words):
            for obj, value in labels_of[word].items():
                matrix[obj, j] = int(value)
        if settings is None:  # at least STEPS updates, however few labels the agent has so far
            batches = max(1, -(-int(matrix.sum()) // EmbeddingSettings.batch_size))
            settings = EmbeddingSettings(seed=seed, epochs=max(EmbeddingSettings.epochs, -(-STEPS // batches)))
        embedding = JointEmbedding(features.shape[1], vectors.shape[1], settings)
        if matrix.any():
            embedding.fit(features, vectors, matrix)
        models, thresholds = {}, {}
        for j, word in enumerate(words):
            objects = np.array(sorted(labels_of[word]), dtype=np.int64)
            y = np.array([labels_of[word][o] for o in objects], dtype=int)
            positives, negatives = int(y.sum()), int(len(y) - y.sum())
            model = PredicateModel(word, positives, negatives, labeled=objects)
            thresholds[word] = 0.5
            if min(positives, negatives) >= MIN_PER_CLASS:
                p = embedding.predict_proba(features[objects], vectors[j:j + 1])
                thresholds[word] = float(best_thresholds(p, y[:, None])[0])
                model.kappa = agreement(y, (p[:, 0] >= thresholds[word]).astype(int), confidence)
                model.weights = GROUNDED
            models[word] = model
        return cls(models, features.shape[1], embedding, dict(zip(words, vectors)), thresholds, usage, dialogs,
                   encoder).index(features)

    # -- persistence: .npz, no pickle ----------------------------------------
    def arrays(self) -> dict[str, np.ndarray]:
        words = sorted(self.models)
        models = [self.models[w] for w in words]
        arrays = module_arrays(self.embedding.model, "embedding")
        arrays.update({
            "predicates": np.array(words, dtype=str),
            "positives": np.array([m.positives for m in models], dtype=np.int64),
            "negatives": np.array([m.negatives for m in models], dtype=np.int64),
            "kappa": np.array([m.kappa for m in models], dtype=np.float64),
            "thresholds": np.array([self.thresholds[w] for w in words], dtype=np.float64),
            "has_classifier": np.array([m.has_classifier for m in models], dtype=bool),
            "vectors": np.stack([self.vectors[w] for w in words]) if words else np.zeros((0, 384), np.float32),
            "labeled": np.concatenate([m.labeled for m in models]).astype(np.int64) if models
            else np.zeros(0, dtype=np.int64),
            "labeled_counts": np.array([len(m.labeled) for m in models], dtype=np.int64),
            "usage": np.array([[self.usage.get(w, Usage()).dialogs, self.usage.get(w, Usage()).successes]
                               for w in words], dtype=np.int64).reshape(-1, 2),
            "dim": np.array(self.dim, dtype=np.int64), "dialogs": np.array(self.dialogs, dtype=np.int64)})
        for name in ("image_index", "word_index"):
            index = getattr(self, name)
            if index is not None:
                arrays.update({f"{name}.{key}": value for key, value in index.to_arrays().items()})
        return arrays  # ClassifierBank's content_hash and save use it

    @staticmethod
    def validate(arrays: dict[str, np.ndarray], world: tuple[int, int] | None = None) -> None:
        """Refuse (ArtifactError) arrays that are no embedding bank: the embedding's parameters of
        one consistent shape, one row per word, thresholds in [0, 1], indexes as stored by
        `VectorIndex.to_arrays`. world: the (objects, feature dimensions) the bank must fit."""
        f = require(arrays, "embedding.f.weight", FLOAT, (None, None))
        g = require(arrays, "embedding.g.weight", FLOAT, (f.shape[0], None))
        check(world is None or f.shape[1] == world[1], f"embedding: images of {f.shape[1]} features, "
                                                       f"the world's have {world and world[1]}")
        require_module(arrays, "embedding",
                       JointEmbedding(f.shape[1], g.shape[1], EmbeddingSettings(dim=f.shape[0])).model)
        words = require(arrays, "predicates", TEXT, (None,))
        n = len(words)
        check(len(set(words.tolist())) == n, "predicates: a word appears twice")
        for name in ("positives", "negatives"):
            check((require(arrays, name, INT, (n,)) >= 0).all(), f"{name}: a negative count")
        for name in ("kappa", "thresholds"):
            values = require(arrays, name, FLOAT, (n,))
            check(((values >= 0) & (values <= 1)).all(), f"{name}: outside [0, 1]")
        require(arrays, "has_classifier", BOOL, (n,))
        require(arrays, "vectors", FLOAT, (n, g.shape[1]))
        counts = require(arrays, "labeled_counts", INT, (n,))
        labeled = require(arrays, "labeled", INT, (None,))
        check((counts >= 0).all() and int(counts.sum()) == len(labeled), "labeled_counts: do not add up")
        check((labeled >= 0).all() and (world is None or (labeled < world[0]).all()),
              "labeled: an object the world does not have")
        check((require(arrays, "usage", INT, (n, 2)) >= 0).all(), "usage: a negative count")
        check(int(require(arrays, "dim", INT, ())) == f.shape[1], "dim: not the embedding's image features")
        check(int(require(arrays, "dialogs", INT, ())) >= 0, "dialogs: a negative count")
        for name in ("image_index", "word_index"):
            if f"{name}.index" in arrays or f"{name}.ids" in arrays:
                blob = require(arrays, f"{name}.index", "u", (None,))
                require(arrays, f"{name}.ids", INT, (None,))
                try:
                    check_serialized(blob.tobytes())
                except ValueError as exc:
                    raise ArtifactError(f"{name}: {exc}") from None

    @classmethod
    def load(cls, path: Path, encoder=None, world: tuple[int, int] | None = None) -> "EmbeddingBank":
        return cls.from_arrays(load_npz(path), encoder, world)

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], encoder=None,
                    world: tuple[int, int] | None = None) -> "EmbeddingBank":
        cls.validate(arrays, world)
        state = module_state(arrays, "embedding")
        embedding = JointEmbedding(state["f.weight"].shape[1], state["g.weight"].shape[1],
                                   EmbeddingSettings(dim=state["f.weight"].shape[0]))
        embedding.model.load_state_dict(state)
        words = arrays["predicates"].tolist()
        labeled = np.split(arrays["labeled"], np.cumsum(arrays["labeled_counts"])[:-1]) if words else []
        models, usage = {}, {}
        for i, word in enumerate(words):
            models[word] = PredicateModel(word, int(arrays["positives"][i]), int(arrays["negatives"][i]),
                                          float(arrays["kappa"][i]),
                                          GROUNDED if arrays["has_classifier"][i] else None, labeled=labeled[i].copy())
            if arrays["usage"][i].any():
                usage[word] = Usage(int(arrays["usage"][i][0]), int(arrays["usage"][i][1]))
        bank = cls(models, int(arrays["dim"]), embedding, dict(zip(words, arrays["vectors"])),
                   dict(zip(words, arrays["thresholds"].tolist())), usage, int(arrays["dialogs"]), encoder)
        for name in ("image_index", "word_index"):
            if f"{name}.index" in arrays:
                setattr(bank, name, VectorIndex.from_arrays({"index": arrays[f"{name}.index"],
                                                             "ids": arrays[f"{name}.ids"]}))
        bank._indexed_words = words
        return bank


def bank_loader(encoder=None, world: tuple[int, int] | None = None):
    """How services read "<agent>.classifiers": as whichever kind the trainer wrote, so a
    deployment's backend follows its trainer's (switched live with `opal swap trainer`).
    encoder: the TextEncoder an embedding bank grounds unheard words with; world: the
    (objects, feature dimensions) of the features the bank grounds (checked when given)."""
    def load(path: Path) -> ClassifierBank:
        arrays = load_npz(path)
        if "embedding.f.weight" in arrays:
            return EmbeddingBank.from_arrays(arrays, encoder, world)
        return ClassifierBank.from_arrays(arrays, world)
    return load
