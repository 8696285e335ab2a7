"""Chapter 6's belief (Eq. 6.1-6.3), retrieval (section 6.4.3) and information gain J(q) (6.4.9)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from services.skills.hierarchy.attribute_belief import (description_attributes, guess, log_belief, retrieval_scores,
                                                 retrieve)
from services.search.information_gain import entropy, information_gain


def test_description_attributes_match_names_and_synonyms_as_whole_words():
    synonyms = {"red": ["scarlet", "crimson"], "striped": ["stripy"], "long sleeve": [], "ted": []}
    assert description_attributes("A Scarlet, stripy shirt with long sleeve", synonyms) == \
        ["red", "striped", "long sleeve"]
    assert description_attributes("a reddish shirt", synonyms) == []  # "red" is not a word here


def test_the_belief_multiplies_described_confirmed_and_denied_attributes_in_log_space():
    p = np.array([[0.9, 0.2, 0.5], [0.4, 0.9, 0.5], [0.1, 0.1, 0.9]])
    log_b = log_belief(p, described=[0], confirmed=[2], denied=[1])
    unnormalised = p[:, 0] * p[:, 2] * (1 - p[:, 1])
    assert np.exp(log_b) == pytest.approx(unnormalised / unnormalised.sum())
    assert guess(log_b) == 0
    # hundreds of attributes underflow a product of probabilities, not the log belief
    tiny = np.full((2, 400), 0.01)
    tiny[1] = 0.02
    assert np.exp(log_belief(tiny, described=list(range(400)))) == pytest.approx([0.0, 1.0])


def test_retrieval_scores_as_written_and_the_top_k_with_random_ties():
    decisions = np.array([[1, 1, 0], [1, 0, 0], [0, 0, 0], [1, 1, 1], [0, 1, 0]])
    assert retrieval_scores(decisions, [0, 1]) == pytest.approx([1.8, 1.0, 0.2, 1.8, 1.0])
    top = retrieve(decisions, [0, 1], k=3, rng=np.random.default_rng(0))
    assert set(top[:2]) == {0, 3} and top[2] in (1, 4)
    seen = {int(retrieve(decisions, [0, 1], 3, np.random.default_rng(s))[2]) for s in range(20)}
    assert seen == {1, 4}


def brute_force_gain(belief, p):
    gains = []
    for w in range(p.shape[1]):
        p_yes = sum(b * q for b, q in zip(belief, p[:, w]))
        h_yes = h_no = 0.0
        for b, q in zip(belief, p[:, w]):
            y, n = b * q / p_yes, b * (1 - q) / (1 - p_yes)
            h_yes -= y * math.log(y) if y > 0 else 0.0
            h_no -= n * math.log(n) if n > 0 else 0.0
        h = -sum(b * math.log(b) for b in belief if b > 0)
        gains.append(h - p_yes * h_yes - (1 - p_yes) * h_no)
    return gains


def test_information_gain_matches_its_definition():
    rng = np.random.default_rng(2)
    belief = rng.dirichlet(np.ones(20))
    p = rng.uniform(0.05, 0.95, (20, 7))
    assert information_gain(belief, p) == pytest.approx(brute_force_gain(belief, p))
    assert np.all(information_gain(belief, p) >= 0)


def test_information_gain_of_a_perfect_split_is_one_bit_and_of_a_constant_attribute_zero():
    belief = np.full(8, 1 / 8)
    p = np.zeros((8, 3))
    p[:4, 0] = 1.0  # splits the images in half, certainly
    p[:, 1] = 0.7  # the same for every image: says nothing about which
    p[0, 2] = 1.0  # singles out one image
    gains = information_gain(belief, p)
    assert gains[0] == pytest.approx(math.log(2)) and gains[1] == pytest.approx(0.0, abs=1e-12)
    assert 0 < gains[2] < gains[0]
    assert entropy(belief) == pytest.approx(math.log(8))


def test_a_denied_attribute_the_classifier_is_sure_of_does_not_zero_every_belief():
    """In float32, 1 - 1e-12 is 1 and log(1 - p) is -inf for every image: no guess is better
    than another any more."""
    p = np.array([[1.0, 0.9], [1.0, 0.1]], dtype=np.float32)
    log_b = log_belief(p, described=[1], denied=[0])
    assert np.all(np.isfinite(log_b)) and guess(log_b) == 0


def test_chapter_7s_candidates_are_random_images_with_the_target_among_them():
    from services.skills.hierarchy.attribute_belief import random_candidates
    pool = np.arange(100, 400)
    seen = np.zeros(400, dtype=int)
    for draw in range(200):
        target = int(pool[draw % len(pool)])
        candidates = random_candidates(pool, target, 100, np.random.default_rng(draw))
        assert len(set(candidates.tolist())) == 100 and target in candidates and np.isin(candidates, pool).all()
        seen[candidates] += 1
    # uniform over the pool: every image is drawn, none far more often than 200 x 100 / 300 ~ 67 times
    assert (seen[pool] > 0).all() and seen[pool].max() < 120 and not seen[:100].any()
    assert len(random_candidates(pool[:30], 100, 100, np.random.default_rng(0))) == 30  # a pool smaller than K
