"""One binary classifier per predicate (chapter 4, section 4.4; guess rule of section 5.4.1).

For predicate p and object o:
  d(p, o) in {-1, 1}        the SVM's decision,
  C(p)                      Cohen's kappa of cross-validated predictions on the labels so far
                            (0 when the classifier is no better than chance, or does not exist),
  kappa(p, o) = C(p) * min(1, |f(p, o)|)
                            the confidence on one object, f the SVM margin: objects inside the
                            margin are the ones the classifier is unsure of (used by Eq. 4.1),
  best guess = argmax_o sum_p d(p, o) * C(p).
A predicate with fewer than `min_per_class` positive or negative labels has no classifier yet.
"""
from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from sklearn.metrics import cohen_kappa_score
from sklearn.model_selection import StratifiedKFold, cross_val_predict
from sklearn.svm import SVC

MIN_PER_CLASS = 2
CV_FOLDS = 3


@dataclass
class PredicateModel:
    predicate: str
    positives: int
    negatives: int
    kappa: float = 0.0  # C(p)
    weights: np.ndarray | None = None  # linear SVM: f(p, o) = w . x_o + b
    bias: float = 0.0

    @property
    def has_classifier(self) -> bool:
        return self.weights is not None


def _svm() -> SVC:
    # labels are imbalanced ("none of these" yields many negatives at once)
    return SVC(kernel="linear", C=1.0, class_weight="balanced")


def fit_predicate(predicate: str, X: np.ndarray, y: np.ndarray, seed: int = 0,
                  min_per_class: int = MIN_PER_CLASS) -> PredicateModel:
    """Fit the SVM for one predicate from labelled objects X (n, d), y in {0, 1}."""
    y = np.asarray(y, dtype=int)
    positives, negatives = int(y.sum()), int(len(y) - y.sum())
    if min(positives, negatives) < min_per_class:
        return PredicateModel(predicate, positives, negatives)
    folds = StratifiedKFold(n_splits=min(CV_FOLDS, positives, negatives), shuffle=True, random_state=seed)
    held_out = cross_val_predict(_svm(), X, y, cv=folds)
    kappa = max(0.0, float(cohen_kappa_score(y, held_out)))  # C(p): negative agreement is no confidence
    svm = _svm().fit(X, y)
    return PredicateModel(predicate, positives, negatives, kappa,
                          svm.coef_[0].astype(np.float32), float(svm.intercept_[0]))


class ClassifierBank:
    """The classifiers of one agent, over every predicate it has heard."""

    def __init__(self, models: dict[str, PredicateModel], dim: int):
        self.models = models
        self.dim = dim

    def __contains__(self, predicate: str) -> bool:
        return predicate in self.models

    @property
    def predicates(self) -> list[str]:
        return list(self.models)

    def decision_function(self, predicate: str, X: np.ndarray) -> np.ndarray:
        """The margin f(p, o); 0 for a predicate without a classifier."""
        model = self.models.get(predicate)
        if model is None or not model.has_classifier:
            return np.zeros(len(X))
        return X @ model.weights + model.bias

    def predict(self, predicate: str, X: np.ndarray) -> np.ndarray:
        """d(p, o) in {-1, 1}."""
        return np.where(self.decision_function(predicate, X) >= 0, 1, -1)

    def kappa(self, predicate: str) -> float:
        model = self.models.get(predicate)
        return model.kappa if model is not None and model.has_classifier else 0.0

    def confidence(self, predicate: str, X: np.ndarray) -> np.ndarray:
        """kappa(p, o) = C(p) * min(1, |f(p, o)|)."""
        return self.kappa(predicate) * np.minimum(1.0, np.abs(self.decision_function(predicate, X)))

    def scores(self, predicates: list[str], X: np.ndarray) -> np.ndarray:
        """sum_p d(p, o) * C(p) for each object (section 5.4.1)."""
        total = np.zeros(len(X))
        for predicate in predicates:
            if self.kappa(predicate) > 0:
                total += self.predict(predicate, X) * self.kappa(predicate)
        return total

    # -- persistence: .npz, no pickle ----------------------------------------
    def arrays(self) -> dict[str, np.ndarray]:
        models = [self.models[p] for p in sorted(self.models)]
        weights = np.zeros((len(models), self.dim), dtype=np.float32)
        for i, model in enumerate(models):
            if model.has_classifier:
                weights[i] = model.weights
        return {"predicates": np.array([m.predicate for m in models], dtype=str),
                "positives": np.array([m.positives for m in models], dtype=np.int64),
                "negatives": np.array([m.negatives for m in models], dtype=np.int64),
                "kappa": np.array([m.kappa for m in models], dtype=np.float64),
                "has_classifier": np.array([m.has_classifier for m in models], dtype=bool),
                "weights": weights,
                "bias": np.array([m.bias for m in models], dtype=np.float64),
                "dim": np.array(self.dim, dtype=np.int64)}

    def content_hash(self) -> str:
        digest = hashlib.sha256()
        for name, array in sorted(self.arrays().items()):
            digest.update(name.encode())
            digest.update(np.ascontiguousarray(array).tobytes())
        return digest.hexdigest()

    def save(self, path: Path) -> None:
        """Atomic: a reader never sees a half-written model."""
        tmp = Path(f"{path}.tmp.npz")
        np.savez(tmp, **self.arrays())
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: Path) -> "ClassifierBank":
        with np.load(path, allow_pickle=False) as data:
            models = {}
            for i, predicate in enumerate(data["predicates"].tolist()):
                models[predicate] = PredicateModel(
                    predicate, int(data["positives"][i]), int(data["negatives"][i]), float(data["kappa"][i]),
                    data["weights"][i].copy() if data["has_classifier"][i] else None, float(data["bias"][i]))
            return cls(models, int(data["dim"]))
