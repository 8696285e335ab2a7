"""REINFORCE (services/skills/objects/reinforce.py) and episodes rebuilt from logs (replay/episodes.py)."""
from __future__ import annotations

import numpy as np
import pytest

from schemas.messages import CandidateQuery, Candidates, DialogState, Outcome, Query, SystemAct
from services.skills.objects.episodes import episodes_from_messages
from services.skills.objects.reinforce import DIM, FEATURE_NAMES, Episode, ReinforcePolicy, Step, action_features
from services.skills.objects.features import GUESS_FEATURES, QUERY_FEATURES


def test_score_is_the_gradient_of_log_pi():
    rng = np.random.default_rng(0)
    policy = ReinforcePolicy(dim=5)
    policy.theta = rng.normal(size=5)
    features = rng.normal(size=(4, 5))
    for chosen in range(4):
        numeric = np.zeros(5)
        for i in range(5):
            step = np.zeros(5)
            step[i] = 1e-6
            up, down = policy.theta + step, policy.theta - step
            log_pi = lambda theta: np.log(np.exp(features @ theta)[chosen] / np.exp(features @ theta).sum())
            numeric[i] = (log_pi(up) - log_pi(down)) / 2e-6
        assert policy.score(features, chosen) == pytest.approx(numeric, abs=1e-6)


def test_returns_discount_future_rewards():
    policy = ReinforcePolicy(dim=1, gamma=0.5, reward_scale=1.0)
    episode = Episode([Step(np.zeros((1, 1)), 0, r) for r in (-1.0, -1.0, 8.0)])
    assert policy.returns(episode).tolist() == [-1.0 - 0.5 + 2.0, -1.0 + 4.0, 8.0]


def test_learns_the_better_action_of_a_contextual_bandit():
    """Two actions; the one whose first feature is 1 pays +1, the other -1."""
    rng = np.random.default_rng(1)
    policy = ReinforcePolicy(dim=2, learning_rate=0.05, reward_scale=1.0)
    for _ in range(200):
        episodes = []
        for _ in range(10):
            good = int(rng.integers(2))
            features = np.array([[1.0, rng.normal()], [0.0, rng.normal()]])[[good, 1 - good]]
            chosen = policy.act(features, rng)
            episodes.append(Episode([Step(features, chosen, 1.0 if features[chosen, 0] == 1.0 else -1.0)]))
        policy.update(episodes)
    test = np.array([[0.0, 0.3], [1.0, -0.2]])
    assert policy.probabilities(test)[1] > 0.9


def test_save_load_and_hash(tmp_path):
    policy = ReinforcePolicy()
    policy.theta = np.arange(DIM, dtype=float)
    policy.save(tmp_path / "p.npz")
    loaded = ReinforcePolicy.load(tmp_path / "p.npz")
    assert np.array_equal(loaded.theta, policy.theta) and loaded.content_hash() == policy.content_hash()
    np.savez(tmp_path / "other.npz", theta=np.zeros(3), features=np.array(["a", "b", "c"]), hyper=np.ones(3))
    with pytest.raises(ValueError, match="policy features"):
        ReinforcePolicy.load(tmp_path / "other.npz")


def dialog_messages(success: bool):
    state = DialogState(session="s1", agent="baseline", round=1, training=True, test_objects=[1, 2],
                        train_objects=[10, 11], description=["red"])
    queries = [CandidateQuery("label", "red", True, 10, 0.6, [0.6, 1] + [0] * (len(QUERY_FEATURES) - 2)),
               CandidateQuery("example", "red", True, None, 1.0, [1.0, 1] + [0] * (len(QUERY_FEATURES) - 2))]
    messages = []
    asked = Query("label", "red", True, object_id=10)
    for turn, act in enumerate([SystemAct(state=state, act="label_query", text="?", query=asked),
                                SystemAct(state=state, act="guess", text="!", guess=1)]):
        at = DialogState(**{**state.__dict__, "turn": turn})
        offered = Candidates(state=at, guess=1, scores=[0.5, 0.0], queries=queries, guess_features=[0.1] * len(GUESS_FEATURES))
        messages += [offered, offered, SystemAct(**{**act.__dict__, "state": at})]  # a turn recorded twice
    re_asked = DialogState(**{**state.__dict__, "turn": 5, "pending": asked})
    messages.append(Candidates(state=re_asked, guess=1, scores=[0.0, 0.0], queries=queries))
    messages.append(SystemAct(state=re_asked, act="label_query", text="again?", query=asked))
    answered = DialogState(**{**state.__dict__, "asked": [Query("label", "red", True, object_id=10, label=True)]})
    messages.append(Outcome(state=answered, target=1 if success else 2, guess=1, success=success))
    return messages


def test_episodes_from_logged_dialogs():
    (episode,) = episodes_from_messages(dialog_messages(success=True))
    assert [(s.chosen, s.reward) for s in episode.steps] == [(1, -1.0), (0, 200.0)]  # the re-ask is no decision
    features = episode.steps[0].action_features
    assert features.shape == (3, len(FEATURE_NAMES))
    assert features[0, 0] == 1.0 and features[1, 0] == 0.0  # row 0 is the guess
    assert features[1, FEATURE_NAMES.index("label_query")] == 1.0
    assert features[2, FEATURE_NAMES.index("example_query")] == 1.0
    assert features[1, FEATURE_NAMES.index("probability")] == pytest.approx(0.6)
    (failed,) = episodes_from_messages(dialog_messages(success=False))
    assert failed.steps[-1].reward == -100.0
    assert episodes_from_messages(dialog_messages(True)[:-1]) == []  # no outcome: not an episode
    missing_the_query = [m for m in dialog_messages(True) if not (isinstance(m, SystemAct) and m.act == "label_query"
                                                                  and m.state.turn == 0)]
    assert episodes_from_messages(missing_the_query) == []  # a decision lost: the episode has a hole


def test_a_policy_learned_from_logged_episodes_guesses_when_guessing_pays():
    """Logged dialogs where guessing at once succeeded and asking first then failed."""
    features = action_features(dialog_messages(True)[0])
    guessed = Episode([Step(features, 0, 200.0)])
    asked = Episode([Step(features, 1, -1.0), Step(features, 0, -100.0)])
    policy = ReinforcePolicy(learning_rate=0.05)
    assert policy.probabilities(features)[0] == pytest.approx(1 / 3)
    for _ in range(100):
        policy.update([guessed, asked] * 10)
    assert policy.probabilities(features)[0] > 0.8
