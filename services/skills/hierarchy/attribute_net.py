"""Multilabel attribute classifier (chapter 6, section 6.4.1): the `attribute-net` grounding backend.

From pretrained CNN features phi(i), two branches, each two fully connected layers with a
ReLU between them, give one logit per attribute; they are summed:
  f(i)   = psi(phi(i)) + psi'(phi(i))
  p(i)   = sigma(f(i) / tau)          the attribute probabilities p_w(i)
  p'(i)  = sigma(psi'(phi(i)) / tau')  a second head that only ever sees positive labels
with learned temperature vectors tau, tau' (kept positive as exp of a parameter).
  L = (1 - lambda) * BCE(p, y) over every known label
      + lambda * mean over known positive labels of -log p'          lambda = 0.9
Pretraining: RMSProp with an exponentially decayed learning rate. Between batches of
dialogs: one epoch over the images whose labels changed, in batches of 128.
A validation set chooses each attribute's decision threshold (the one that maximises its
F1 there); designs are compared by the mean per-attribute F1, which, unlike a multilabel
(micro) F1, a constant predictor cannot inflate.
Labels are partial: a mask marks which (image, attribute) labels are known.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from sklearn.metrics import precision_recall_curve
from torch import nn


@dataclass(frozen=True)
class AttributeNetSettings:
    hidden: int = 256
    positive_weight: float = 0.9  # lambda
    learning_rate: float = 1e-3
    decay: float = 0.95  # learning rate x decay after each pretraining epoch
    epochs: int = 30
    batch_size: int = 128
    seed: int = 0


class _Network(nn.Module):
    def __init__(self, dim: int, attributes: int, hidden: int):
        super().__init__()
        self.psi = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Linear(hidden, attributes))
        self.psi_prime = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Linear(hidden, attributes))
        self.log_tau = nn.Parameter(torch.zeros(attributes))
        self.log_tau_prime = nn.Parameter(torch.zeros(attributes))

    def forward(self, phi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Logits of p and of p'."""
        second = self.psi_prime(phi)
        return (self.psi(phi) + second) / self.log_tau.exp(), second / self.log_tau_prime.exp()


def attribute_loss(logits: torch.Tensor, positive_logits: torch.Tensor, labels: torch.Tensor,
                   known: torch.Tensor, positive_weight: float) -> torch.Tensor:
    """L = (1 - lambda) BCE(p, y) over known labels + lambda * (-log p') over known positives."""
    known = known.float()
    bce = nn.functional.binary_cross_entropy_with_logits(logits, labels, reduction="none")
    bce = (bce * known).sum() / known.sum().clamp(min=1.0)
    positives = known * labels
    positive_term = -(nn.functional.logsigmoid(positive_logits) * positives).sum() / positives.sum().clamp(min=1.0)
    return (1.0 - positive_weight) * bce + positive_weight * positive_term


def best_thresholds(probabilities: np.ndarray, labels: np.ndarray, known: np.ndarray | None = None) -> np.ndarray:
    """Per attribute, the threshold among the validation probabilities that maximises F1
    (0.5 for an attribute without a known positive)."""
    known = np.ones_like(labels, dtype=bool) if known is None else known.astype(bool)
    thresholds = np.full(labels.shape[1], 0.5)
    for w in range(labels.shape[1]):
        p, y = probabilities[known[:, w], w], labels[known[:, w], w]
        if not y.any():
            continue
        precision, recall, candidates = precision_recall_curve(y, p)  # predicting p >= candidate
        with np.errstate(invalid="ignore"):
            scores = np.nan_to_num(2 * precision * recall / (precision + recall))[:len(candidates)]
        thresholds[w] = float(candidates[int(np.argmax(scores))])
    return thresholds


def attribute_metrics(decisions: np.ndarray, labels: np.ndarray, known: np.ndarray | None = None
                      ) -> dict[str, np.ndarray | float]:
    """Per-attribute precision, recall and F1 over the known labels, and their mean F1 (the
    design criterion). As sklearn's precision_recall_fscore_support with zero_division=0
    (F1 = 2 tp / (true + predicted)), for every attribute at once."""
    known = np.ones(np.shape(labels), dtype=bool) if known is None else np.asarray(known, dtype=bool)
    predicted = np.asarray(decisions).astype(bool) & known
    true = np.asarray(labels).astype(bool) & known
    tp, predicted, true = (predicted & true).sum(axis=0), predicted.sum(axis=0), true.sum(axis=0)

    def divide(numerator, denominator):
        return np.divide(numerator, denominator, out=np.zeros(len(numerator)), where=denominator > 0)

    precision, recall = divide(tp, predicted), divide(tp, true)
    f1 = divide(2.0 * tp, true.astype(np.float64) + predicted)
    return {"precision": precision, "recall": recall, "f1": f1, "mean_f1": float(np.mean(f1))}


class AttributeNet:
    """scikit-learn style: fit (pretraining), partial_fit (one epoch on changed images),
    predict_proba -> p_w(i), decision_function -> logits, calibrate (thresholds), predict."""

    def __init__(self, dim: int, attributes: int, settings: AttributeNetSettings = AttributeNetSettings()):
        self.settings = settings
        torch.manual_seed(settings.seed)
        self.network = _Network(dim, attributes, settings.hidden)
        self.thresholds = np.full(attributes, 0.5)
        self._generator = torch.Generator().manual_seed(settings.seed)
        self._optimiser: torch.optim.Optimizer | None = None

    def _epoch(self, X: torch.Tensor, Y: torch.Tensor, known: torch.Tensor, optimiser: torch.optim.Optimizer) -> float:
        self.network.train()
        order = torch.randperm(len(X), generator=self._generator)
        total = 0.0
        for start in range(0, len(X), self.settings.batch_size):
            batch = order[start:start + self.settings.batch_size]
            logits, positive_logits = self.network(X[batch])
            loss = attribute_loss(logits, positive_logits, Y[batch], known[batch], self.settings.positive_weight)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            total += float(loss.detach()) * len(batch)
        return total / max(1, len(X))

    @staticmethod
    def _tensors(X, Y, known):
        Y = np.asarray(Y, dtype=np.float32)
        known = np.ones_like(Y, dtype=bool) if known is None else np.asarray(known, dtype=bool)
        return (torch.as_tensor(np.asarray(X, dtype=np.float32)), torch.as_tensor(Y), torch.as_tensor(known))

    def fit(self, X: np.ndarray, Y: np.ndarray, known: np.ndarray | None = None, progress=None) -> list[float]:
        """Pretraining: `epochs` of RMSProp, the learning rate decayed after each; returns the losses."""
        X, Y, known = self._tensors(X, Y, known)
        self._optimiser = optimiser = torch.optim.RMSprop(self.network.parameters(), lr=self.settings.learning_rate)
        schedule = torch.optim.lr_scheduler.ExponentialLR(optimiser, gamma=self.settings.decay)
        losses = []
        for _ in range(self.settings.epochs):
            losses.append(self._epoch(X, Y, known, optimiser))
            schedule.step()
            if progress is not None:
                progress()
        return losses

    def partial_fit(self, X: np.ndarray, Y: np.ndarray, known: np.ndarray | None = None) -> float:
        """One epoch over the images whose labels changed (section 6.4.1's update between batches),
        continuing pretraining's optimiser at its decayed rate: a fresh RMSProp takes steps of
        about lr / sqrt(1 - alpha) on every weight at once and undoes the pretraining."""
        X, Y, known = self._tensors(X, Y, known)
        if self._optimiser is None:
            self._optimiser = torch.optim.RMSprop(self.network.parameters(), lr=self.settings.learning_rate)
        return self._epoch(X, Y, known, self._optimiser)

    @torch.no_grad()
    def decision_function(self, X: np.ndarray) -> np.ndarray:
        self.network.eval()
        logits, _ = self.network(torch.as_tensor(np.asarray(X, dtype=np.float32)))
        return logits.numpy()

    def predict_proba(self, X: np.ndarray) -> np.ndarray:
        """p_w(i): (images, attributes), in float64 (in float32 a confident p rounds to exactly 1)."""
        return 1.0 / (1.0 + np.exp(-self.decision_function(X).astype(np.float64)))

    def calibrate(self, X: np.ndarray, Y: np.ndarray, known: np.ndarray | None = None) -> dict:
        """Choose each attribute's threshold on a validation set; returns the metrics there."""
        probabilities = self.predict_proba(X)
        self.thresholds = best_thresholds(probabilities, np.asarray(Y), known)
        return attribute_metrics(probabilities >= self.thresholds, np.asarray(Y), known)

    def predict(self, X: np.ndarray) -> np.ndarray:
        """d_w(i) in {0, 1}, by the calibrated thresholds."""
        return (self.predict_proba(X) >= self.thresholds).astype(int)

    # -- persistence: a torch state dict, loaded with weights_only=True --------
    def save(self, path: Path) -> None:
        state = dict(self.network.state_dict())
        state["thresholds"] = torch.as_tensor(self.thresholds)
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(path).with_suffix(".part")
        torch.save(state, tmp)
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path, settings: AttributeNetSettings = AttributeNetSettings()) -> "AttributeNet":
        state = torch.load(path, weights_only=True)
        dim = state["psi.0.weight"].shape[1]
        attributes = state["psi.2.weight"].shape[0]
        net = cls(dim, attributes, AttributeNetSettings(**{**settings.__dict__,
                                                           "hidden": state["psi.0.weight"].shape[0]}))
        net.thresholds = state.pop("thresholds").numpy().copy()
        net.network.load_state_dict(state)
        return net
