"""Grounding and retrieval with attribute probabilities (chapter 6, sections 6.4.2-6.4.3).

W_d: the attributes of the target's description (string matched against the attribute
names and their synonyms); W_p / W_n: attributes the user confirmed / denied for the target
in clarifications. With p_w(i) from the attribute classifier:
  b(i) = prod_{w in W_d} p_w(i) * prod_{w in W_p} p_w(i) * prod_{w in W_n} (1 - p_w(i))   (Eq. 6.1-6.2)
normalised over the active test images, computed in log space; guess = argmax_i b(i) (Eq. 6.3).
Initial retrieval ranks a pool by the thresholded decisions d_w(i) of the description's
attributes, as written in section 6.4.3:
  s(i) = c1 * |{w in W_d : d_w(i) = 1}| + c2 * |{w in W_d : d_w(i) = 0}|      c1 = 0.9, c2 = 0.1
"""
from __future__ import annotations

import re

import numpy as np

from services.runtime.seeding import turn_rng

EPSILON = 1e-12  # keeps log p finite for probabilities that round to 0 or 1


def description_attributes(text: str, synonyms: dict[str, list[str]]) -> list[str]:
    """W_d: attributes whose name or a synonym occurs in the text as whole words, in the
    order of the attribute list. `synonyms`: attribute -> its other names."""
    lowered = " " + " ".join(re.findall(r"[a-z0-9]+", text.lower())) + " "
    return [attribute for attribute, others in synonyms.items()
            if any(f" {name.lower()} " in lowered for name in [attribute, *others])]


def logsumexp(a: np.ndarray, axis: int | None = None) -> np.ndarray:
    """scipy.special.logsumexp of a real array, computed as scipy computes it (the maxima kept out
    of the sum, log1p), to the last bit, without its per-call dispatch (a third of a dialog's
    time: it runs several times a turn on a few hundred numbers)."""
    a = np.asarray(a, dtype=np.float64)
    axes = tuple(range(a.ndim)) if axis is None else axis
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        a_max = np.max(a, axis=axes, keepdims=True)
        maxima = a == a_max
        count = np.sum(maxima.astype(a.dtype), axis=axes, keepdims=True, dtype=a.dtype)
        shifted = np.exp(np.where(maxima, -np.inf, a) - a_max)
        total = np.sum(shifted, axis=axes, keepdims=True, dtype=shifted.dtype)
        total = np.where(total == 0, total, total / count)
        out = np.log1p(total) + np.log(count) + a_max
        finite = np.isfinite(out)
        if not finite.all():  # scipy's fallback for infinite and nan maxima
            out = np.where(finite, out, np.log(np.sum(np.exp(a), axis=axes, keepdims=True)))
    out = np.squeeze(out, axis=axes)
    return out[()] if out.ndim == 0 else out


def log_belief(probabilities: np.ndarray, described: list[int], confirmed: list[int] = (),
               denied: list[int] = ()) -> np.ndarray:
    """log b(i) over the images (rows of `probabilities`, columns = attributes), normalised."""
    p = np.clip(np.asarray(probabilities, dtype=np.float64), EPSILON, 1.0 - EPSILON)  # 1 - 1e-12 is 1 in float32
    positive = list(described) + list(confirmed)
    scores = np.log(p[:, positive]).sum(axis=1) + np.log1p(-p[:, list(denied)]).sum(axis=1)
    return scores - logsumexp(scores)


def guess(log_b: np.ndarray) -> int:
    return int(np.argmax(log_b))


def retrieval_scores(decisions: np.ndarray, described: list[int], c1: float = 0.9, c2: float = 0.1) -> np.ndarray:
    """s(i) for each row of the (images, attributes) 0/1 decisions."""
    matched = decisions[:, list(described)].sum(axis=1)
    return c1 * matched + c2 * (len(described) - matched)


def retrieve(decisions: np.ndarray, described: list[int], k: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of the top-k rows by s(i), ties broken at random."""
    scores = retrieval_scores(decisions, described)
    order = np.lexsort((rng.random(len(scores)), -scores))
    return order[:k]


def random_candidates(pool: np.ndarray, target: int, k: int, rng: np.random.Generator) -> np.ndarray:
    """Chapter 7's active test set (l.1309): k random images of the pool with the target among
    them, in random order (the same as drawing k images, then the target among them)."""
    others = rng.choice(pool[pool != target], min(k, len(pool)) - 1, replace=False)
    return rng.permutation(np.append(others, target))


def active_sets(net, features: np.ndarray, pools: dict[str, np.ndarray], described: list[int], k: int,
                seed: str, target: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Section 6.4.3: the active test set (image ids: retrieval's top k of the classifier-test
    pool by the net's decisions; given the target, chapter 7's k random images with it among
    them) and the active training set (k random places in the classifier-training pool), drawn
    from the dialog's seed."""
    test_pool, train_pool = pools["classifier-test"], pools["classifier-train"]
    if target is None:
        test = test_pool[retrieve(net.predict(features[test_pool]), described, k, turn_rng(seed, "retrieval"))]
    else:
        test = random_candidates(test_pool, target, k, turn_rng(seed, "candidates"))
    positions = turn_rng(seed, "training-images").choice(len(train_pool), min(k, len(train_pool)), replace=False)
    return test, positions
