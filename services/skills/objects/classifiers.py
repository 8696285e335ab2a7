"""One binary classifier per predicate (chapter 4, section 4.4; guess rule of section 5.4.1).

As on the thesis' robot, a predicate's classifier is an ensemble of linear SVMs, one per
feature context (here: the CNN's view, the haptic channel), each weighted by its Cohen's
kappa from cross-validation on the labels acquired so far. For predicate p and object o:

  f_c(p, o)                 the margin of the SVM of context c, clipped to [-1, 1],
  m(p, o)  = sum_c k_c f_c(p, o) / sum_c k_c      the kappa-weighted vote, in [-1, 1],
  d(p, o)  = sign m(p, o)   in {-1, 1},
  C(p)                      Cohen's kappa of the ensemble's cross-validated decisions
                            (0 when no better than chance, or without a classifier),
  kappa(p, o) = C(p) * |m(p, o)|   the confidence on one object (objects inside the
                            margins are those the classifier is unsure of; used by Eq. 4.1),
  best guess = argmax_o sum_p d(p, o) * C(p).
Chapter 5 (section 5.4.1) estimates the confidences with the F1 of the cross-validated
decisions instead of kappa: `confidence="f1"`.
A predicate with fewer than `min_per_class` positive or negative labels has no classifier yet.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from sklearn.metrics import cohen_kappa_score
from sklearn.svm import _libsvm as libsvm

from services.models.artifacts import BOOL, FLOAT, INT, TEXT, check, content_hash, load_npz, require, require_optional, save_npz

MIN_PER_CLASS = 2
CV_FOLDS = 3

Contexts = dict[str, tuple[int, int]]  # context name -> column range of the feature matrix


@dataclass
class PredicateModel:
    predicate: str
    positives: int
    negatives: int
    kappa: float = 0.0  # C(p)
    weights: np.ndarray | None = None  # (d,): each context's SVM weights in its own columns
    biases: np.ndarray | None = None  # (contexts,)
    context_kappa: np.ndarray | None = None  # (contexts,): k_c
    labeled: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # the labelled objects' ids

    @property
    def has_classifier(self) -> bool:
        return self.weights is not None


def linear_svm(X: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, float]:
    """(w, b) of a linear SVM, C = 1, classes weighted as "balanced" (labels are imbalanced: "none
    of these" yields many negatives at once). The same libsvm call that sklearn's
    SVC(kernel="linear", class_weight="balanced").fit makes, without its per-call validation,
    which cost 20x the fit on the few labels of a dialog (a test checks both agree)."""
    y = np.asarray(y, dtype=np.float64)
    class_weight = len(y) / (2 * np.bincount(y.astype(np.int64), minlength=2).astype(np.float64))  # "balanced"
    libsvm.set_verbosity_wrap(0)  # a process-wide setting, which SVC.fit also sets each time
    support, vectors, _, dual, intercept = libsvm.fit(
        np.ascontiguousarray(X, dtype=np.float64), y, svm_type=0, sample_weight=np.empty(0),
        class_weight=class_weight, kernel="linear", C=1.0, nu=0.5, probability=False, degree=3, shrinking=True,
        tol=1e-3, cache_size=200, coef0=0.0, gamma=1.0 / X.shape[1], epsilon=0.1, max_iter=-1, random_seed=0)[:5]
    return -(dual @ vectors)[0], -float(intercept[0])  # libsvm's sign is sklearn's, flipped for two classes


def stratified_folds(y: np.ndarray, n_splits: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(fit on, held out) index pairs of StratifiedKFold(n_splits, shuffle=True, random_state=seed),
    computed as sklearn does (classes in order of appearance, dealt round robin, each class's
    fold labels shuffled by RandomState(seed)), without its input checks (a test checks both agree)."""
    _, first, inverse = np.unique(y, return_index=True, return_inverse=True)
    encoded = np.unique(first, return_inverse=True)[1][inverse]  # 0: the class appearing first
    order = np.sort(encoded)
    allocation = np.array([np.bincount(order[i::n_splits], minlength=len(first)) for i in range(n_splits)])
    rng = np.random.RandomState(seed)
    test_folds = np.empty(len(y), dtype=int)
    for k in range(len(first)):
        folds = np.arange(n_splits).repeat(allocation[:, k])
        rng.shuffle(folds)
        test_folds[encoded == k] = folds
    return [(np.flatnonzero(test_folds != i), np.flatnonzero(test_folds == i)) for i in range(n_splits)]


def _vote(margins: np.ndarray, context_kappa: np.ndarray) -> np.ndarray:
    """m(p, o): (objects, contexts) clipped margins -> kappa-weighted vote in [-1, 1]."""
    total = context_kappa.sum()
    if total <= 0:
        return np.zeros(len(margins))
    return np.clip(margins, -1.0, 1.0) @ context_kappa / total


def agreement(y: np.ndarray, predicted: np.ndarray, confidence: str) -> float:
    """How far cross-validated decisions agree with the labels: Cohen's kappa (ch. 4) or F1 (ch. 5),
    0 at or below chance."""
    if confidence == "kappa":
        return max(0.0, float(cohen_kappa_score(y, predicted)))
    if confidence == "f1":  # sklearn's f1_score(zero_division=0), without its validation
        true_positives = int(np.sum((y == 1) & (predicted == 1)))
        wrong = int(np.sum(y != predicted))
        return 2 * true_positives / (2 * true_positives + wrong) if true_positives else 0.0
    raise ValueError(f"unknown confidence {confidence!r}; use 'kappa' or 'f1'")


def fit_predicate(predicate: str, X: np.ndarray, y: np.ndarray, contexts: Contexts | None = None, seed: int = 0,
                  min_per_class: int = MIN_PER_CLASS, confidence: str = "kappa") -> PredicateModel:
    """Fit the per-context SVMs for one predicate from labelled objects X (n, d), y in {0, 1}."""
    y = np.asarray(y, dtype=int)
    positives, negatives = int(y.sum()), int(len(y) - y.sum())
    if min(positives, negatives) < min_per_class:
        return PredicateModel(predicate, positives, negatives)
    contexts = contexts or {"all": (0, X.shape[1])}
    folds = stratified_folds(y, min(CV_FOLDS, positives, negatives), seed)
    weights = np.zeros(X.shape[1], dtype=np.float32)
    biases, context_kappa, held_out_margins = [], [], []
    for start, end in contexts.values():
        block = np.asarray(X[:, start:end], dtype=np.float64)
        held_out = np.zeros(len(y))  # cross-validated margins
        for fit_on, held in folds:
            w, b = linear_svm(block[fit_on], y[fit_on])
            held_out[held] = block[held] @ w + b
        context_kappa.append(agreement(y, (held_out >= 0).astype(int), confidence))  # k_c
        held_out_margins.append(held_out)
        w, b = linear_svm(block, y)
        weights[start:end] = w
        biases.append(b)
    context_kappa = np.array(context_kappa)
    ensemble = _vote(np.stack(held_out_margins, axis=1), context_kappa)
    kappa = agreement(y, (ensemble > 0).astype(int), confidence) if context_kappa.sum() > 0 else 0.0  # C(p)
    return PredicateModel(predicate, positives, negatives, kappa, weights, np.array(biases), context_kappa)


def fit_labels(predicate: str, labels: dict[int, bool], features: np.ndarray, contexts: Contexts | None = None,
               seed: int = 0, confidence: str = "kappa") -> PredicateModel:
    """fit_predicate on the objects labelled so far (object id -> label), remembering which they are."""
    objects = np.array(sorted(labels), dtype=np.int64)
    y = np.array([labels[o] for o in objects], dtype=int)
    model = fit_predicate(predicate, features[objects], y, contexts, seed, confidence=confidence)
    model.labeled = objects
    return model


@dataclass(frozen=True)
class Usage:
    """How earlier dialogs used a predicate (a query feature of section 5.4.6)."""

    dialogs: int = 0  # earlier dialogs whose description had it
    successes: int = 0  # of those, the ones whose guess was right


class ClassifierBank:
    """The classifiers of one agent, over every predicate it has heard, and how many of its
    dialogs used each."""

    def __init__(self, models: dict[str, PredicateModel], dim: int, contexts: Contexts | None = None,
                 usage: dict[str, Usage] | None = None, dialogs: int = 0):
        self.models = models
        self.dim = dim
        self.contexts = contexts or {"all": (0, dim)}
        self.usage = usage or {}
        self.dialogs = dialogs  # the agent's dialogs so far

    def __contains__(self, predicate: str) -> bool:
        return predicate in self.models

    @property
    def predicates(self) -> list[str]:
        return list(self.models)

    def context_margins(self, predicate: str, X: np.ndarray) -> np.ndarray:
        """f_c(p, o) for each object and context."""
        model = self.models[predicate]
        return np.stack([X[:, s:e] @ model.weights[s:e] + b
                         for (s, e), b in zip(self.contexts.values(), model.biases)], axis=1)

    def decision_function(self, predicate: str, X: np.ndarray) -> np.ndarray:
        """m(p, o) in [-1, 1]; 0 for a predicate without a classifier."""
        model = self.models.get(predicate)
        if model is None or not model.has_classifier:
            return np.zeros(len(X))
        return _vote(self.context_margins(predicate, X), model.context_kappa)

    def predict(self, predicate: str, X: np.ndarray) -> np.ndarray:
        """d(p, o) in {-1, 1}."""
        return self.decision_of(self.decision_function(predicate, X))

    @staticmethod
    def decision_of(margins: np.ndarray) -> np.ndarray:
        """d(p, o) from margins already computed."""
        return np.where(margins >= 0, 1, -1)

    def kappa(self, predicate: str) -> float:
        model = self.models.get(predicate)
        return model.kappa if model is not None and model.has_classifier else 0.0

    def confidence(self, predicate: str, X: np.ndarray) -> np.ndarray:
        """kappa(p, o) = C(p) * |m(p, o)|."""
        return self.confidence_of(predicate, self.decision_function(predicate, X))

    def confidence_of(self, predicate: str, margins: np.ndarray) -> np.ndarray:
        """kappa(p, o) from margins m(p, o) already computed."""
        return self.kappa(predicate) * np.abs(margins)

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
        n_contexts = len(self.contexts)
        weights = np.zeros((len(models), self.dim), dtype=np.float32)
        biases = np.zeros((len(models), n_contexts))
        context_kappa = np.zeros((len(models), n_contexts))
        for i, model in enumerate(models):
            if model.has_classifier:
                weights[i], biases[i], context_kappa[i] = model.weights, model.biases, model.context_kappa
        return {"predicates": np.array([m.predicate for m in models], dtype=str),
                "positives": np.array([m.positives for m in models], dtype=np.int64),
                "negatives": np.array([m.negatives for m in models], dtype=np.int64),
                "kappa": np.array([m.kappa for m in models], dtype=np.float64),
                "has_classifier": np.array([m.has_classifier for m in models], dtype=bool),
                "weights": weights, "biases": biases, "context_kappa": context_kappa,
                "context_names": np.array(list(self.contexts), dtype=str),
                "context_ranges": np.array(list(self.contexts.values()), dtype=np.int64).reshape(-1, 2),
                "dim": np.array(self.dim, dtype=np.int64),
                "labeled": np.concatenate([m.labeled for m in models]).astype(np.int64) if models
                else np.zeros(0, dtype=np.int64),
                "labeled_counts": np.array([len(m.labeled) for m in models], dtype=np.int64),
                "usage": np.array([[self.usage.get(m.predicate, Usage()).dialogs,
                                    self.usage.get(m.predicate, Usage()).successes] for m in models],
                                  dtype=np.int64).reshape(-1, 2),
                "dialogs": np.array(self.dialogs, dtype=np.int64)}

    def content_hash(self) -> str:
        return content_hash(self.arrays())

    def save(self, path: Path) -> None:
        save_npz(path, self.arrays())

    @staticmethod
    def validate(arrays: dict[str, np.ndarray], world: tuple[int, int] | None = None) -> None:
        """Refuse (ArtifactError) arrays that are no bank: one row per predicate in every per-predicate
        array, context ranges inside the features, counts never negative, C(p) in [0, 1], labelled
        objects that exist. world: the (objects, feature dimensions) the bank must fit."""
        predicates = require(arrays, "predicates", TEXT, (None,))
        n = len(predicates)
        check(len(set(predicates.tolist())) == n, "predicates: a predicate appears twice")
        dim = int(require(arrays, "dim", INT, ()))
        check(world is None or dim == world[1], f"dim {dim}: the world's features have {world and world[1]}")
        contexts = len(require(arrays, "context_names", TEXT, (None,)))
        ranges = require(arrays, "context_ranges", INT, (contexts, 2))
        check(all(0 <= start <= end <= dim for start, end in ranges.tolist()), "context_ranges: outside the features")
        for name in ("positives", "negatives"):
            check((require(arrays, name, INT, (n,)) >= 0).all(), f"{name}: a negative count")
        kappa = require(arrays, "kappa", FLOAT, (n,))
        check(((kappa >= 0) & (kappa <= 1)).all(), "kappa: outside [0, 1]")
        require(arrays, "has_classifier", BOOL, (n,))
        require(arrays, "weights", FLOAT, (n, dim))
        require(arrays, "biases", FLOAT, (n, contexts))
        require(arrays, "context_kappa", FLOAT, (n, contexts))
        counts = require_optional(arrays, "labeled_counts", INT, (n,))
        labeled = require_optional(arrays, "labeled", INT, (None,))
        if counts is not None:
            check(labeled is not None and (counts >= 0).all() and int(counts.sum()) == len(labeled),
                  "labeled_counts: do not add up to the labelled objects")
        if labeled is not None:
            check((labeled >= 0).all() and (world is None or (labeled < world[0]).all()),
                  "labeled: an object the world does not have")
        usage = require_optional(arrays, "usage", INT, (n, 2))
        check(usage is None or (usage >= 0).all(), "usage: a negative count")
        dialogs = require_optional(arrays, "dialogs", INT, ())
        check(dialogs is None or int(dialogs) >= 0, "dialogs: a negative count")

    @classmethod
    def load(cls, path: Path, world: tuple[int, int] | None = None) -> "ClassifierBank":
        return cls.from_arrays(load_npz(path), world)

    @classmethod
    def from_arrays(cls, data: dict[str, np.ndarray], world: tuple[int, int] | None = None) -> "ClassifierBank":
        cls.validate(data, world)
        contexts = {str(n): (int(s), int(e)) for n, (s, e) in zip(data["context_names"], data["context_ranges"])}
        predicates = data["predicates"].tolist()
        # files of earlier versions lack the labelled objects and the usage
        counts = data["labeled_counts"] if "labeled_counts" in data else np.zeros(len(predicates), dtype=np.int64)
        labeled = np.split(data["labeled"], np.cumsum(counts)[:-1]) if len(predicates) and "labeled" in data \
            else [np.zeros(0, dtype=np.int64)] * len(predicates)
        usage_rows = data["usage"] if "usage" in data else np.zeros((len(predicates), 2), dtype=np.int64)
        models, usage = {}, {}
        for i, predicate in enumerate(predicates):
            trained = bool(data["has_classifier"][i])
            models[predicate] = PredicateModel(
                predicate, int(data["positives"][i]), int(data["negatives"][i]), float(data["kappa"][i]),
                data["weights"][i].copy() if trained else None, data["biases"][i].copy() if trained else None,
                data["context_kappa"][i].copy() if trained else None, labeled[i].copy())
            if usage_rows[i].any():
                usage[predicate] = Usage(int(usage_rows[i][0]), int(usage_rows[i][1]))
        dialogs = int(data["dialogs"]) if "dialogs" in data else 0
        return cls(models, int(data["dim"]), contexts, usage, dialogs)
