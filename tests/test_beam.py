"""Section 5.4.3: candidate queries and the piecewise-linear F1 weight of the beam."""
from __future__ import annotations

import numpy as np
import pytest

from services.skills.objects.beam import BeamSettings, all_candidates, f1_weight, sample_beam


def test_weight_rises_to_w_max_at_k_max_and_falls_back_to_w_min():
    settings = BeamSettings(w_min=0.1, w_max=1.0, k_max=0.4)
    assert f1_weight([0.0, 0.2, 0.4, 0.7, 1.0], settings) == pytest.approx([0.1, 0.55, 1.0, 0.55, 0.1])


def test_all_candidates_are_label_queries_p_by_o_and_one_example_query_per_predicate():
    found = all_candidates(["red", "mug"], [1, 2, 3])
    assert len(found) == 2 * 3 + 2
    assert ("label", "mug", 3) in found and ("example", "red", None) in found


def test_beam_is_sampled_without_replacement_in_proportion_to_the_weight():
    settings = BeamSettings(size=1)
    f1 = {"half": 0.4, "known": 1.0}
    picks = [sample_beam(["half", "known"], [], f1, np.random.default_rng(i), settings)[0][1] for i in range(2000)]
    # only example queries (no training objects): weights 1.0 vs 0.1
    assert picks.count("half") / len(picks) == pytest.approx(1.0 / 1.1, abs=0.03)
    beam = sample_beam(["a", "b", "c"], [1, 2, 3], {}, np.random.default_rng(0), BeamSettings(size=5),
                       asked={("label", "a", 1)})
    assert len(beam) == len(set(beam)) == 5 and ("label", "a", 1) not in beam
    assert sample_beam(["a"], [1], {}, np.random.default_rng(0), BeamSettings(size=5)) == all_candidates(["a"], [1])
