"""Chapter 8's joint embedding of images and words (section 8.3.1), grounding backend `embedding`.

  f(i) = W_f phi(i) + b_f,   g(w) = W_g v(w) + b_g        both into one space of `dim` dimensions
  d(i, w) = 1 - cos(f(i), g(w))                            cosine distance
  ranking (constraint 8.1), a random image i- without w as the negative:
      L_r = mean max(0, m + d(i+, w) - d(i-, w))           [+ the same with a word negative w-, optional]
  calibration: p(w, i) = sigma(-A(w) d(f(i), g(w)) + B(w)),  A(w) = sigma(theta_A^T v(w)),  B(w) = ReLU(theta_B^T v(w))
  L_l = log loss of p on the positive and the negative pairs  (Eq. 8.6)
  L   = alpha L_l + L_r,  alpha = 10
phi(i): the world's image features; v(w): the MiniLM vector of the word (text_encoder.py).
scikit-learn style: fit, partial_fit (one epoch, e.g. on the answers of a batch of dialogs),
predict_proba(images, words) -> p(w, i), distances; a torch state dict loaded with
weights_only=True.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn


@dataclass(frozen=True)
class EmbeddingSettings:
    dim: int = 64
    margin: float = 0.2
    alpha: float = 10.0
    epochs: int = 30
    batch_size: int = 256
    learning_rate: float = 1e-3
    word_negatives: bool = False  # the thesis found they did not help; kept as an option
    seed: int = 0


class _Model(nn.Module):
    def __init__(self, image_dim: int, word_dim: int, dim: int):
        super().__init__()
        self.f = nn.Linear(image_dim, dim)
        self.g = nn.Linear(word_dim, dim)
        self.theta_a = nn.Linear(word_dim, 1, bias=False)
        self.theta_b = nn.Linear(word_dim, 1, bias=False)

    def distance(self, images: torch.Tensor, words: torch.Tensor) -> torch.Tensor:
        """d for aligned rows (pairs)."""
        return 1.0 - nn.functional.cosine_similarity(self.f(images), self.g(words), dim=-1)

    def logit(self, distance: torch.Tensor, words: torch.Tensor) -> torch.Tensor:
        a = torch.sigmoid(self.theta_a(words)).squeeze(-1)
        b = torch.relu(self.theta_b(words)).squeeze(-1)
        return -a * distance + b


class JointEmbedding:
    def __init__(self, image_dim: int, word_dim: int, settings: EmbeddingSettings = EmbeddingSettings()):
        self.settings = settings
        torch.manual_seed(settings.seed)
        self.model = _Model(image_dim, word_dim, settings.dim)
        self.optimiser = torch.optim.Adam(self.model.parameters(), lr=settings.learning_rate)
        self._generator = np.random.default_rng(settings.seed)

    def _loss(self, images: torch.Tensor, words: torch.Tensor, negative_images: torch.Tensor,
              negative_words: torch.Tensor | None) -> torch.Tensor:
        model, s = self.model, self.settings
        positive = model.distance(images, words)
        negative = model.distance(negative_images, words)
        ranking = torch.relu(s.margin + positive - negative).mean()
        if negative_words is not None:
            ranking = ranking + torch.relu(s.margin + positive - model.distance(images, negative_words)).mean()
        bce = nn.functional.binary_cross_entropy_with_logits
        log_loss = (bce(model.logit(positive, words), torch.ones_like(positive))
                    + bce(model.logit(negative, words), torch.zeros_like(negative))) / 2
        return s.alpha * log_loss + ranking

    def _epoch(self, X: np.ndarray, V: np.ndarray, labels: np.ndarray, pairs: np.ndarray) -> float:
        """pairs: (image, word) positives; labels (images, words) 0/1 keeps negatives negative."""
        rng, s = self._generator, self.settings
        self.model.train()
        order = rng.permutation(len(pairs))
        total = 0.0
        for start in range(0, len(order), s.batch_size):
            batch = pairs[order[start:start + s.batch_size]]
            negatives = rng.integers(len(X), size=len(batch))
            for _ in range(5):  # redraw the few negatives that have the word
                clash = labels[negatives, batch[:, 1]] == 1
                if not clash.any():
                    break
                negatives[clash] = rng.integers(len(X), size=int(clash.sum()))
            negative_words = None
            if s.word_negatives:
                drawn = rng.integers(V.shape[0], size=len(batch))
                clash = labels[batch[:, 0], drawn] == 1
                drawn[clash] = rng.integers(V.shape[0], size=int(clash.sum()))  # one redraw: rare clashes stay
                negative_words = torch.as_tensor(V[drawn])
            loss = self._loss(torch.as_tensor(X[batch[:, 0]]), torch.as_tensor(V[batch[:, 1]]),
                              torch.as_tensor(X[negatives]), negative_words)
            self.optimiser.zero_grad()
            loss.backward()
            self.optimiser.step()
            total += float(loss.detach()) * len(batch)
        return total / max(len(pairs), 1)

    def fit(self, X: np.ndarray, V: np.ndarray, labels: np.ndarray, progress=None) -> list[float]:
        """X: (images, image_dim) features; V: (words, word_dim) vectors; labels: (images, words)
        0/1, its ones the positive pairs. Returns the loss per epoch."""
        X, V = np.asarray(X, dtype=np.float32), np.asarray(V, dtype=np.float32)
        pairs = np.argwhere(labels == 1)
        losses = []
        for _ in range(self.settings.epochs):
            losses.append(self._epoch(X, V, labels, pairs))
            if progress is not None:
                progress()
        return losses

    def partial_fit(self, X: np.ndarray, V: np.ndarray, labels: np.ndarray) -> float:
        """One epoch (lifelong updates between batches of dialogs)."""
        return self._epoch(np.asarray(X, dtype=np.float32), np.asarray(V, dtype=np.float32), labels,
                           np.argwhere(labels == 1))

    @torch.no_grad()
    def image_embeddings(self, X: np.ndarray) -> np.ndarray:
        self.model.eval()
        return nn.functional.normalize(self.model.f(torch.as_tensor(np.asarray(X, dtype=np.float32))), dim=-1).numpy()

    @torch.no_grad()
    def word_embeddings(self, V: np.ndarray) -> np.ndarray:
        self.model.eval()
        return nn.functional.normalize(self.model.g(torch.as_tensor(np.asarray(V, dtype=np.float32))), dim=-1).numpy()

    def distances(self, X: np.ndarray, V: np.ndarray) -> np.ndarray:
        """(images, words) d(f(i), g(w))."""
        return 1.0 - self.image_embeddings(X).astype(np.float64) @ self.word_embeddings(V).astype(np.float64).T

    @torch.no_grad()
    def calibration(self, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A(w) and B(w) for each word."""
        words = torch.as_tensor(np.asarray(V, dtype=np.float32))
        return (torch.sigmoid(self.model.theta_a(words)).squeeze(-1).double().numpy(),
                torch.relu(self.model.theta_b(words)).squeeze(-1).double().numpy())

    def decision_function(self, X: np.ndarray, V: np.ndarray) -> np.ndarray:
        a, b = self.calibration(V)
        return -a[None, :] * self.distances(X, V) + b[None, :]

    def predict_proba(self, X: np.ndarray, V: np.ndarray) -> np.ndarray:
        """(images, words) p(w, i), float64."""
        return 1.0 / (1.0 + np.exp(-self.decision_function(X, V)))

    # -- persistence: a torch state dict, loaded with weights_only=True --------
    def save(self, path: Path) -> None:
        torch.save(self.model.state_dict(), path)

    @classmethod
    def load(cls, path: Path, settings: EmbeddingSettings = EmbeddingSettings()) -> "JointEmbedding":
        state = torch.load(path, weights_only=True)
        image_dim, word_dim = state["f.weight"].shape[1], state["g.weight"].shape[1]
        embedding = cls(image_dim, word_dim, EmbeddingSettings(**{**settings.__dict__,
                                                                 "dim": state["f.weight"].shape[0]}))
        embedding.model.load_state_dict(state)
        return embedding
