"""Features of chapter 6's hierarchical policy (sections 6.4.6-6.4.8), as arrays.

Belief summary of a belief b over the active test images: its entropy, the two highest
beliefs and their difference, and max - mean.
  clarification w (6.4.6): the summary of the current belief, of the belief after "yes" and
      after "no", J(w), and the attribute's F1;
  active-learning query (6.4.7): the attribute's F1, the fraction of earlier dialogs whose
      description used it and their success rate, off-topic (not in the description), and
      for label queries |p_w(i) - 0.5|, the image's density and the fraction of its nearest
      neighbours unlabeled for w (0 for example queries), with the query's kind;
  decision (6.4.8): the current belief summary, J of the best clarification, the margin of
      the best label query, the F1 of those two queries' attributes, the mean F1 of the
      description's attributes, and the turns so far (over the length limit).
"""
from __future__ import annotations

import numpy as np

from services.search.information_gain import Answers, entropy

BELIEF_FEATURES = ("entropy", "top", "second", "top_minus_second", "max_minus_mean")
CLARIFICATION_FEATURES = (*BELIEF_FEATURES, *(f"yes_{n}" for n in BELIEF_FEATURES),
                          *(f"no_{n}" for n in BELIEF_FEATURES), "gain", "f1")
AL_FEATURES = ("is_label", "is_example", "f1", "usage", "success", "off_topic", "uncertainty", "density",
               "unlabeled_neighbours")
DECISION_FEATURES = (*BELIEF_FEATURES, "best_gain", "best_label_margin", "clarification_f1", "al_f1",
                     "description_f1", "turns")


def belief_summary(belief: np.ndarray, entropies: np.ndarray | None = None) -> np.ndarray:
    """(5,) for a belief vector, or (5, k) for k beliefs in the columns of an (images, k) array;
    `entropies`: their entropies if already known."""
    if len(belief) > 1:  # the two highest: a partition, not a sort
        second, top = np.partition(belief, len(belief) - 2, axis=0)[-2:]
    else:
        top = belief[0]
        second = np.zeros_like(top)
    return np.stack([entropy(belief) if entropies is None else entropies, top, second, top - second,
                     top - belief.mean(axis=0)])


def clarification_features(belief: np.ndarray, test_probabilities: np.ndarray, f1: np.ndarray,
                           answers: Answers | None = None) -> np.ndarray:
    """(attributes, len(CLARIFICATION_FEATURES)): one row per candidate clarification
    (`answers`: `Answers.of(belief, test_probabilities)` if already computed)."""
    answers = answers or Answers.of(belief, test_probabilities)
    attributes = test_probabilities.shape[1]
    now = np.repeat(belief_summary(belief, answers.entropy_now)[None, :], attributes, axis=0)
    return np.column_stack([now, belief_summary(answers.after_yes, answers.entropy_yes).T,
                            belief_summary(answers.after_no, answers.entropy_no).T, answers.gains(), f1])


def reduced_al_queries(train_probabilities: np.ndarray, asked: set[tuple]
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Section 6.4.4's reduced active-learning action space: per attribute one example query
    and one label query on the image whose p_w(i) is closest to 0.5, each unless asked
    already. Returns is_label, attribute and image (-1 for example queries) per query."""
    distance = np.abs(np.asarray(train_probabilities, dtype=np.float64) - 0.5)
    for kind, attribute, *image in asked:
        if kind == "label":
            distance[image[0], attribute] = np.inf
    attributes = np.arange(distance.shape[1])
    closest = distance.argmin(axis=0)
    label = attributes[np.isfinite(distance[closest, attributes])]
    example = np.array([w for w in attributes if ("example", int(w)) not in asked], dtype=int)
    is_label = np.concatenate([np.zeros(len(example), dtype=bool), np.ones(len(label), dtype=bool)])
    images = np.concatenate([np.full(len(example), -1), closest[label]])
    return is_label, np.concatenate([example, label]), images


def al_feature_rows(is_label: np.ndarray, attributes: np.ndarray, f1: np.ndarray, usage: np.ndarray,
                    success: np.ndarray, described: set[int], uncertainty: np.ndarray, density: np.ndarray,
                    unlabeled: np.ndarray) -> np.ndarray:
    """(queries, len(AL_FEATURES)). uncertainty = |p_w(i) - 0.5|, density and unlabeled
    neighbours: of each label query's image (ignored for example queries)."""
    label = np.asarray(is_label, dtype=float)
    off_topic = np.array([float(int(w) not in described) for w in attributes])
    return np.column_stack([label, 1.0 - label, f1[attributes], usage[attributes], success[attributes], off_topic,
                            label * uncertainty, label * density, label * unlabeled])


def decision_features(summary: np.ndarray, best_gain: float, best_label_margin: float, clarification_f1: float,
                      al_f1: float, description_f1: float, turn: int, max_turns: int) -> np.ndarray:
    """summary: belief_summary of the current belief."""
    return np.concatenate([summary, [best_gain, best_label_margin, clarification_f1, al_f1,
                                                    description_f1, min(1.0, turn / max_turns)]])
