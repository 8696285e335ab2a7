"""Chapter 8: the text encoder, the joint embedding (section 8.3.1), the clarification candidates
of section 8.3.2 and the `embedding-clarify` experiment."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from services.skills.objects.embedding import EmbeddingSettings, JointEmbedding
from services.skills.objects.embedding_clarify import (average_positive_distance, candidate_words, context_threshold,
                                                  scored_candidates)
from services.search.information_gain import information_gain


def clustered_world(seed: int = 0, images: int = 300, words: int = 12, dim: int = 16):
    """Each word has a direction in image space and in word space; an image has the words of its cluster."""
    rng = np.random.default_rng(seed)
    clusters = rng.integers(words, size=images)
    centres = rng.normal(size=(words, dim)) * 3
    X = centres[clusters] + rng.normal(size=(images, dim))
    V = rng.normal(size=(words, 24))
    labels = np.zeros((images, words), dtype=int)
    labels[np.arange(images), clusters] = 1
    return X.astype(np.float32), (V / np.linalg.norm(V, axis=1, keepdims=True)).astype(np.float32), labels


def test_the_joint_embedding_learns_to_put_images_near_their_words_and_calibrates():
    X, V, labels = clustered_world()
    model = JointEmbedding(X.shape[1], V.shape[1], EmbeddingSettings(dim=8, epochs=150, learning_rate=1e-2))
    losses = model.fit(X[:200], V, labels[:200])
    assert losses[-1] < 0.95 * losses[0]  # alpha * log loss dominates, and A < 1 bounds how low it can go
    distances = model.distances(X[200:], V)
    assert distances.shape == (100, 12)
    assert np.mean(np.argmin(distances, axis=1) == np.argmax(labels[200:], axis=1)) > 0.8  # held-out images
    p = model.predict_proba(X[200:], V)
    a, b = model.calibration(V)
    assert ((0 < a) & (a < 1)).all() and (b >= 0).all()  # A = sigma(.), B = ReLU(.)
    assert p == pytest.approx(1 / (1 + np.exp(a * distances - b)))  # p = sigma(-A d + B)
    assert p[labels[200:] == 1].mean() > p[labels[200:] == 0].mean()


def test_word_negatives_are_an_option_and_the_model_round_trips(tmp_path):
    X, V, labels = clustered_world(1)
    model = JointEmbedding(X.shape[1], V.shape[1], EmbeddingSettings(dim=8, epochs=5, word_negatives=True))
    model.fit(X, V, labels)
    model.save(tmp_path / "embedding.pt")
    loaded = JointEmbedding.load(tmp_path / "embedding.pt")
    assert np.array_equal(loaded.predict_proba(X, V), model.predict_proba(X, V))
    before = model.distances(X, V)[labels == 1].mean()
    model.partial_fit(X, V, labels)
    assert model.distances(X, V)[labels == 1].mean() != before


def test_clarification_candidates_and_their_gains():
    distances = np.array([[0.1, 0.9, 0.5, 0.3],
                          [0.8, 0.2, 0.6, 0.9]])
    assert context_threshold(distances, [0, 1]) == pytest.approx(0.2)  # max over W_d of the closest candidate
    assert candidate_words(distances, 0.35).tolist() == [0, 1, 3]
    assert candidate_words(distances, 0.35, excluded={0}).tolist() == [1, 3]
    assert average_positive_distance(distances, np.array([[1, 0, 0, 0], [0, 1, 0, 0]])) == pytest.approx(0.15)
    belief = np.array([0.6, 0.4])
    p = np.array([[0.9, 0.2, 0.5, 0.7], [0.1, 0.8, 0.5, 0.6]])
    words, gains = scored_candidates(belief, p, distances, 0.55, excluded={0})
    assert words.tolist() == [1, 2, 3] and gains == pytest.approx(information_gain(belief, p[:, [1, 2, 3]]))
    assert gains[1] == pytest.approx(0.0)  # p = 0.5 everywhere: the answer tells nothing


def test_the_text_encoder_embeds_phrases_and_caches_them(tmp_path, capfd):
    from services.worlds.text_encoder import TextEncoder
    encoder = TextEncoder(tmp_path)
    vectors = encoder.encode(["red mug", "scarlet cup", "blue car"])
    assert "Loading weights" not in capfd.readouterr().err  # no progress bar in `opal parse`'s output
    assert vectors.shape == (3, 384) and np.linalg.norm(vectors, axis=1) == pytest.approx(1.0, abs=1e-5)
    assert vectors[0] @ vectors[1] > vectors[0] @ vectors[2]  # paraphrases are closer
    again = TextEncoder(tmp_path)  # from the cache: the model is not loaded
    assert np.array_equal(again.encode(["scarlet cup"]), vectors[1:2]) and again._model is None


def test_the_embedding_clarify_command_writes_the_setups_and_the_plots(tmp_path):
    from services.cli import main
    out = tmp_path / "results.json"
    assert main(["experiment", "embedding-clarify", "--quick", "--contexts", "20", "--n-objects", "900",
                 "--world", "tabletop", "--extractor", "handcrafted", "--cache-dir", str(tmp_path / "cache"),
                 "--plots", str(tmp_path), "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    keys = {"candidates", "threshold", "useful_fraction", "success_without", "success_with"}
    assert len(result["setups"]) == 8 and all(keys <= set(row) for row in result["setups"])
    assert {(r["candidates"], r["threshold"]) for r in result["setups"]} == \
        {(c, t) for c in ("random", "neighbours") for t in ("max-in-context", "average")}
    assert all(0 <= r["useful_fraction"] <= 1 and r["queries"] > 0 for r in result["setups"])
    assert len(result["plots"]) == 2 and all(open(p, "rb").read(4) == b"\x89PNG" for p in result["plots"])
    shot = result["zero_shot"]  # tabletop's words have synonyms the training never saw
    assert shot["contexts"] > 0 and all(0 <= shot[f"{b}_{w}"] <= 1 for b in ("embedding", "classifiers")
                                        for w in ("trained", "synonyms"))


class FakeEncoder:
    """Word vectors by lookup, so bank tests need not load MiniLM; unknown words get a fixed vector."""

    def __init__(self, vectors: dict[str, np.ndarray]):
        self.vectors = vectors

    def encode(self, texts):
        return np.stack([self.vectors.get(t, self.vectors["zero-shot"]) for t in texts])


def test_the_embedding_bank_grounds_chapter_4_words_and_round_trips(tmp_path):
    from services.skills.objects.embedding_bank import EmbeddingBank
    X, V, labels = clustered_world(2)
    names = [f"w{j}" for j in range(labels.shape[1])]
    encoder = FakeEncoder({**dict(zip(names, V)), "zero-shot": V[3]})  # an unheard word, like w3
    labelled = {names[j]: {int(o): bool(labels[o, j]) for o in range(0, 300, 3)} for j in range(12)}
    labelled["rare"] = {0: True}  # too few labels for a confidence of its own
    bank = EmbeddingBank.train(labelled, X, encoder,
                               settings=EmbeddingSettings(dim=8, epochs=100, learning_rate=1e-2))
    assert all(bank.models[n].has_classifier and bank.kappa(n) > 0.3 for n in names)
    assert not bank.models["rare"].has_classifier and bank.kappa("rare") == bank.prior > 0
    margins = bank.decision_function("w5", X)
    assert ((-1 <= margins) & (margins <= 1)).all()
    assert margins[labels[:, 5] == 1].mean() > margins[labels[:, 5] == 0].mean()
    unheard = bank.decision_function("never-heard", X)  # grounded through its vector: here w3's
    assert bank.kappa("never-heard") == bank.prior and np.corrcoef(unheard, labels[:, 3])[0, 1] > 0.3
    bank.save(tmp_path / "model.npz")
    loaded = EmbeddingBank.load(tmp_path / "model.npz", encoder)
    assert loaded.content_hash() == bank.content_hash()
    assert np.array_equal(loaded.decision_function("w5", X), margins)
    assert np.array_equal(loaded.scores(["w5", "w7"], X), bank.scores(["w5", "w7"], X))
    assert EmbeddingBank.load(tmp_path / "model.npz").kappa("never-heard") == 0.0  # no encoder: not grounded
    # the version's faiss indexes, stored with it: images nearest to a word, words near given images
    assert loaded.image_index.kind == "flat" and len(loaded.image_index) == len(X)
    near = loaded.nearest_objects(["w5"], 20)
    assert np.array_equal(near, bank.nearest_objects(["w5"], 20)) and labels[near, 5].mean() > 0.5
    vocabulary = sorted(bank.models)  # the words of this version (vectors also caches zero-shot ones)
    distances = bank.embedding.distances(X[:3], np.stack([bank.vectors[w] for w in vocabulary]))
    threshold = float(np.sort(distances, axis=1)[:, 1].max()) + 1e-6  # each image's two nearest words qualify
    assert set(loaded.close_words([0, 1, 2], threshold)) == {vocabulary[j] for j in np.flatnonzero(
        (distances < threshold).any(axis=0))}


def test_the_embedding_backend_is_trained_by_the_trainer_and_grounds_unheard_words(tmp_path):
    """--grounding-backend embedding on the trainer: it fits one joint space on the agent's labels; a
    grounding service (here configured for classifiers) loads whichever kind the trainer announces,
    and grounds a word no label ever named (through MiniLM) as well as the labelled one."""
    from schemas.codec import decode, encode
    from schemas.messages import Grounding, TrainBarrier, Understanding
    from services.skills.objects.embedding_bank import EmbeddingBank
    from services.grounding.service import GroundingService
    from services.runtime.bus import InMemoryBus
    from services.trainer.service import TrainerService
    from tests.conftest import wait_until
    from tests.test_trainer_schedules import answered_dialog, settings

    bus = InMemoryBus()
    config = {"train_schedule": "barrier", "grounding_backend": "embedding"}
    trainer = TrainerService(bus, settings(tmp_path, "run", **config))
    grounding = GroundingService(bus, settings(tmp_path, "run", train_schedule="barrier"))
    groundings = []
    bus.subscribe("opal/t/dialog/*/grounding", lambda key, payload: groundings.append(decode(payload)))
    try:
        trainer.start()
        grounding.start()
        dialog = answered_dialog("s1")
        bus.publish(dialog.key("t"), encode(dialog))
        bus.publish(TrainBarrier(agent="baseline", batch="b1", sessions=["s1"]).key("t"),
                    encode(TrainBarrier(agent="baseline", batch="b1", sessions=["s1"])))
        wait_until(lambda: grounding.models.get("baseline.classifiers") == 1, 60, message="grounding on v1")
        bank = grounding.stages["objects"].banks["baseline"]
        assert isinstance(bank, EmbeddingBank) and bank.models["red"].has_classifier
        state = dataclasses.replace(dialog.state, session="s2", turn=0, asked=[], description=["red", "crimson"],
                                    test_objects=list(range(20)))
        understanding = Understanding(state=state, intent="describe", predicates=["red", "crimson"])
        bus.publish(understanding.key("t"), encode(understanding))
        wait_until(lambda: groundings, 30, message="a Grounding")
        (grounded,) = groundings
        assert isinstance(grounded, Grounding) and len(grounded.scores) == 20
        infos = {info.predicate: info for info in grounded.predicates}
        assert infos["crimson"].kappa == bank.prior > 0 and not infos["crimson"].has_classifier  # zero-shot
        assert len(set(grounded.scores)) > 1  # the space ranks the objects
    finally:
        grounding.stop()
        trainer.stop()
        bus.close()
