"""Information gain of a clarification (chapter 6, section 6.4.9), for every attribute at once.

A clarification asks whether attribute w applies to the target. Under the belief b over
the active test images and the classifier's p_w(i):
  P(yes | w)   = sum_i b(i) p_w(i)
  b_yes(i)     = b(i) p_w(i) / P(yes | w),      b_no(i) = b(i) (1 - p_w(i)) / P(no | w)
  J(w)         = H(b) - P(yes | w) H(b_yes) - P(no | w) H(b_no)
the expected drop in the belief's entropy (nats). A pure function over arrays, in the style
of baal's heuristics.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import entr


def entropy(belief: np.ndarray, axis: int = 0) -> np.ndarray:
    return entr(belief).sum(axis=axis)


def answer_beliefs(belief: np.ndarray, probabilities: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """P(yes | w) (attributes,), and the beliefs after yes and after no (images, attributes)."""
    joint_yes = belief[:, None] * probabilities
    joint_no = belief[:, None] * (1.0 - probabilities)
    p_yes = joint_yes.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        after_yes = np.where(p_yes > 0, joint_yes / p_yes, 0.0)
        after_no = np.where(p_yes < 1, joint_no / (1.0 - p_yes), 0.0)
    return p_yes, after_yes, after_no


@dataclass
class Answers:
    """A clarification's answers for every attribute at once: P(yes | w), the beliefs after yes
    and after no, and the entropies H(b), H(b_yes), H(b_no); computed once per turn, shared by
    J and the clarification features."""
    p_yes: np.ndarray
    after_yes: np.ndarray
    after_no: np.ndarray
    entropy_now: float
    entropy_yes: np.ndarray
    entropy_no: np.ndarray

    @classmethod
    def of(cls, belief: np.ndarray, probabilities: np.ndarray) -> "Answers":
        p_yes, after_yes, after_no = answer_beliefs(belief, probabilities)
        return cls(p_yes, after_yes, after_no, entropy(belief), entropy(after_yes), entropy(after_no))

    def gains(self) -> np.ndarray:
        expected = self.p_yes * self.entropy_yes + (1.0 - self.p_yes) * self.entropy_no
        return np.maximum(self.entropy_now - expected, 0.0)  # >= 0 up to rounding


def information_gain(belief: np.ndarray, probabilities: np.ndarray) -> np.ndarray:
    """J(w) for each attribute (column of the (images, attributes) probabilities)."""
    return Answers.of(belief, probabilities).gains()
