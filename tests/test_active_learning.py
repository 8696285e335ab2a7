"""services/selection (Eq. 4.1 label queries, example queries, `select`) and services/skills/objects/static.py."""
from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest
from scipy.stats import chisquare

from schemas.messages import CandidateQuery, Candidates, DialogState, Grounding, PredicateInfo, Query
from services.skills.objects.static import MAX_REQUESTS, AGENTS, StaticAgent, agent_for, choose_query, decide
from services.skills.objects.active_learning import example_queries, label_queries, label_query_distribution
from services.skills.objects.stages import select

INF = np.inf


def rngs(n):
    return (np.random.default_rng(seed) for seed in range(n))


def test_eq_4_1_on_a_hand_made_matrix():
    confidences = np.array([[0.9, 0.2, 0.5],
                            [0.6, INF, 0.8],
                            [INF, INF, INF]])
    o_min, p = label_query_distribution(confidences, np.random.default_rng(0))
    assert o_min[:2].tolist() == [1, 0]
    # P(p) ~ 1 - kappa(p, o_min(p)) = 0.8, 0.4, and 0 for the predicate with nothing askable
    assert p == pytest.approx([0.8 / 1.2, 0.4 / 1.2, 0.0])


def test_ties_at_the_minimum_are_broken_at_random():
    seen = {int(label_query_distribution(np.zeros((1, 4)), rng)[0][0]) for rng in rngs(100)}
    assert seen == {0, 1, 2, 3}


def test_perfectly_confident_classifiers_fall_back_to_uniform_over_askable():
    _, p = label_query_distribution(np.array([[1.0, 1.0], [1.0, INF], [INF, INF]]), np.random.default_rng(0))
    assert p == pytest.approx([0.5, 0.5, 0.0])


def test_label_queries_mask_asked_objects_and_flag_topic():
    predicates, train = ["red", "mug", "tall"], [10, 11, 12]
    confidences = np.array([[0.9, 0.2, 0.5], [0.6, 0.7, 0.8], [0.3, 0.3, 0.3]])
    asked = {("red", 11), ("tall", 10), ("tall", 11), ("tall", 12)}  # tall: nothing left to ask
    for rng in rngs(50):
        found = {q.predicate: q for q in label_queries(predicates, confidences, train, asked, ["red"], rng)}
        assert set(found) == {"red", "mug"}
        assert (found["red"].object_id, found["mug"].object_id) == (12, 10)
        assert found["red"].probability == pytest.approx(0.5 / 0.9)  # 1 - 0.5 vs 1 - 0.6
        assert found["red"].on_topic and not found["mug"].on_topic
    assert label_queries([], np.zeros((0, 3)), train, set(), [], np.random.default_rng(0)) == []


def test_example_queries_uniform_over_predicates_without_classifier_not_yet_asked():
    found = example_queries(["a", "b", "c", "d"], [True, False, False, False], {"c"}, ["d"])
    assert [(q.kind, q.predicate, q.on_topic) for q in found] == [("example", "b", False), ("example", "d", True)]
    assert [q.probability for q in found] == [0.5, 0.5]
    assert example_queries(["a"], [True], set(), []) == []


# -- select() -----------------------------------------------------------------

def make_state(**changes) -> DialogState:
    state = DialogState(session="s", agent="baseline", round=1, training=True, test_objects=[1, 2],
                        train_objects=[10, 11, 12], turn=3, description=["red", "tall"])
    for name, value in changes.items():
        setattr(state, name, value)
    return state


def grounding(state: DialogState) -> Grounding:
    return Grounding(state=state, intent="describe", scores=[0.5, -0.5], guess=1, model_versions={"baseline.classifiers": 2},
                     train_density=[0.1, 0.2, 0.3],
                     predicates=[PredicateInfo("red", 4, 3, 0.8, True, [0.9, 0.2, 0.5], train_margin=[0.9, 0.25, -0.6],
                                               train_unlabeled=[0.0, 0.5, 0.7], dialog_fraction=0.5, dialog_success=0.25),
                                 PredicateInfo("mug", 1, 0, 0.0, False, [0.0, 0.0, 0.0]),
                                 PredicateInfo("tall", 0, 0, 0.0, False, [0.0, 0.0, 0.0])])


def test_select_builds_candidates_from_grounding():
    asked = [Query("label", "red", True, object_id=11, label=True), Query("example", "mug", False, example=12)]
    candidates = select(grounding(make_state(asked=asked)))
    assert (candidates.guess, candidates.scores) == (1, [0.5, -0.5])
    assert candidates.model_versions == {"baseline.classifiers": 2}
    labels = {q.predicate: q for q in candidates.queries if q.kind == "label"}
    examples = [q.predicate for q in candidates.queries if q.kind == "example"]
    assert examples == ["tall"]  # red has a classifier, mug was asked as an example already
    assert labels["red"].object_id == 12  # least confident once (red, 11) is excluded
    # weights 1 - 0.5, 1 - 0, 1 - 0
    assert [labels[p].probability for p in ("red", "mug", "tall")] == pytest.approx([0.2, 0.4, 0.4])
    assert [labels[p].on_topic for p in ("red", "mug", "tall")] == [True, False, True]
    # probability, on topic, new, C, dialog fraction and success, label counts, has classifier;
    # of object 12: kappa(p, o), |margin|, density, unlabeled neighbours
    assert labels["red"].features == pytest.approx([0.2, 1.0, 0.0, 0.8, 0.5, 0.25, math.log1p(4), math.log1p(3), 1.0,
                                                    0.5, 0.6, 0.3, 0.7])
    assert examples and all(f == 0.0 for f in next(q for q in candidates.queries if q.kind == "example").features[-4:])


def test_select_never_offers_an_asked_label_query():
    asked = [Query("label", "red", True, object_id=12, label=True), Query("label", "mug", False, object_id=10)]
    for turn in range(40):
        for q in select(grounding(make_state(asked=asked, turn=turn))).queries:
            assert (q.predicate, q.object_id) not in {("red", 12), ("mug", 10)}


def test_the_thesis_protocol_never_offers_a_label_query_on_a_labelled_pair():
    """Chapter 4's thesis protocol: a (predicate, object) pair the agent has a label for, from an
    earlier dialog (train_labeled) or from this one's answers, is not asked about again."""
    labelled = grounding(make_state())
    labelled.predicates[0].train_labeled = [True, True, False]  # red: objects 10 and 11 labelled before
    labelled.predicates[1].train_labeled = [False, False, False]
    asked = [Query("example", "mug", False, example=12), Query("example", "tall", True, none_of_these=True)]
    never = {("red", 10), ("red", 11), ("mug", 12), ("tall", 10), ("tall", 11), ("tall", 12)}

    def offered(turn: int, unlabeled_only: bool) -> set[tuple[str, int]]:
        labelled.state = make_state(asked=asked, turn=turn, unlabeled_only=unlabeled_only)
        return {(q.predicate, q.object_id) for q in select(labelled).queries if q.kind == "label"}
    for turn in range(40):
        thesis = offered(turn, True)
        assert thesis and not thesis & never
    # today's protocol asks them: it excludes only this dialog's own label queries
    assert set().union(*(offered(turn, False) for turn in range(40))) & never


def test_topic_flags_follow_description():
    candidates = select(grounding(make_state(description=["mug"])))
    assert {q.predicate for q in candidates.queries if q.on_topic} == {"mug"}


def test_policy_samples_label_queries_by_eq_4_1():
    candidates = select(grounding(make_state()))
    agent = StaticAgent("any", on_topic_only=False, label_probability=1.0)
    n = 3000
    counts = Counter()
    for rng in rngs(n):
        chosen = choose_query(agent, candidates.queries, rng)
        assert chosen.kind == "label"
        counts[chosen.predicate] += 1
    expected = {"red": 1 - 0.2, "mug": 1.0, "tall": 1.0}  # 1 - kappa(p, o_min(p)), o_min(red) = object 11
    total = sum(expected.values())
    observed = [counts[p] for p in expected]
    assert chisquare(observed, [n * w / total for w in expected.values()]).pvalue > 0.001


# -- policy decide() ----------------------------------------------------------

def candidates_for(state: DialogState, queries=None) -> Candidates:
    queries = queries if queries is not None else [
        CandidateQuery("label", "red", True, object_id=10, probability=0.5),
        CandidateQuery("label", "blue", False, object_id=11, probability=0.5),
        CandidateQuery("example", "shini", False, probability=1.0)]
    return Candidates(state=state, guess=2, scores=[0.1, 0.9], queries=queries, model_versions={"m": 1})


def answered(n):
    return [Query("label", "red", True, object_id=10, label=True)] * n


def test_baseline_never_asks_off_topic_inquisitive_may():
    state = make_state()
    baseline = {decide(AGENTS["baseline"], candidates_for(state), rng).query.predicate for rng in rngs(200)}
    inquisitive = {decide(AGENTS["inquisitive"], candidates_for(state), rng).query.predicate for rng in rngs(200)}
    assert baseline == {"red"}
    assert inquisitive == {"red", "blue", "shini"}


def test_baseline_guesses_when_only_off_topic_queries_exist():
    off_topic = [CandidateQuery("label", "blue", False, object_id=11, probability=1.0)]
    act = decide(AGENTS["baseline"], candidates_for(make_state(), off_topic), np.random.default_rng(0))
    assert (act.act, act.guess, act.query) == ("guess", 2, None)


def test_asking_sets_pending_query():
    act = decide(AGENTS["baseline"], candidates_for(make_state()), np.random.default_rng(0))
    assert act.act == "label_query"
    assert act.query == Query("label", "red", True, object_id=10)
    assert act.state.pending == act.query and act.model_versions == {"m": 1}


@pytest.mark.parametrize("agent, training, budget", [
    ("baseline", True, 3), ("baseline", False, 3), ("inquisitive", True, 5), ("inquisitive", False, 3)])
def test_question_budget(agent, training, budget):
    for n in range(budget + 2):
        act = decide(AGENTS[agent], candidates_for(make_state(training=training, asked=answered(n))),
                     np.random.default_rng(n))
        assert act.act == ("guess" if n >= budget else act.query.kind + "_query"), n
    assert act.guess == 2


def test_pending_query_not_understood_is_asked_again():
    pending = Query("example", "tall", True)
    state = make_state(pending=pending)
    act = decide(AGENTS["baseline"], candidates_for(state), np.random.default_rng(0))
    assert (act.act, act.query, act.state) == ("example_query", pending, state)
    assert "tall" in act.text


def test_no_description_requests_one_then_gives_up():
    act = decide(AGENTS["inquisitive"], candidates_for(make_state(description=[], turn=0)), np.random.default_rng(0))
    assert act.act == "request" and act.query is None and act.guess is None
    # after MAX_REQUESTS turns without a usable description the agent stops asking for one
    later = decide(AGENTS["baseline"], candidates_for(make_state(description=[], turn=MAX_REQUESTS)),
                   np.random.default_rng(0))
    assert later.act != "request"


def test_agent_for_names():
    assert agent_for("inquisitive-condition-2") is AGENTS["inquisitive"]
    assert agent_for("baseline") is AGENTS["baseline"]
    with pytest.raises(ValueError):
        agent_for("curious-1")
