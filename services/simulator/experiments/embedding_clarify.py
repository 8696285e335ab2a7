"""Chapter 8's evaluation (section 8.4): are the joint space's clarification candidates useful?

Words used in at least `min_regions` images are divided into policy splits and the images
assigned as in section 6.5.1 (services/worlds/attribute_splits.py); the embedding trains on
the pretrain split. Each of `contexts` dialog contexts has a target from the test split,
the words of the user's description (W+), and 20 candidate images: 19 random others, or the
target's 19 nearest neighbours in the joint space (faiss, VectorIndex). For each threshold of section
8.3.2 and each candidate word q, the simulated user's true answer moves the target's belief
from b1(i*) to b2(i*); a query is useful if b2(i*) > b1(i*). We report the fraction of
useful queries, how J(q) relates to b2(i*) - b1(i*) (Figure 8.2), and retrieval success
before and after the clarification of highest J. The same is measured with the thesis'
calibration (Eq. 8.6) and with an isotonic calibration of the distances fitted on held-out
pairs (the val split).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from sklearn.isotonic import IsotonicRegression

from services.skills.hierarchy.attribute_belief import description_attributes, log_belief
from services.skills.objects.embedding import EmbeddingSettings, JointEmbedding
from services.skills.objects.embedding_clarify import (THRESHOLDS, average_positive_distance, context_threshold,
                                                  scored_candidates)
from services.search.vector_index import VectorIndex
from services.worlds.attribute_splits import attribute_matrix, split_attributes

SETUPS = ("random", "neighbours")
CALIBRATIONS = ("thesis", "isotonic")


@dataclass(frozen=True)
class EmbeddingExperiment:
    min_regions: int = 5  # a word must name at least this many images to be in the vocabulary
    split_fractions: tuple[float, float, float] = (0.1, 0.1, 0.1)  # test, val, train words
    contexts: int = 1000
    candidates: int = 20
    embedding: EmbeddingSettings = field(default_factory=EmbeddingSettings)
    seed: int = 0


@dataclass
class Vocabulary:
    words: list[int]  # the world's attribute indices in the vocabulary
    texts: list[str]  # what the encoder embeds: each word's first written form
    labels: np.ndarray  # (images, vocabulary) 0/1


def vocabulary(world, min_regions: int) -> Vocabulary:
    labels = attribute_matrix(world)
    words = [int(w) for w in np.flatnonzero(labels.sum(axis=0) >= min_regions)]
    texts = [world.synonyms[world.attributes[w]][0] for w in words]
    return Vocabulary(words, texts, labels[:, words])


@dataclass
class Measured:
    """Per setup, threshold and calibration: every candidate's (J, b2(i*) - b1(i*)) and the
    contexts' success without and with the max-J clarification."""

    points: dict[tuple[str, str, str], list[tuple[float, float]]] = field(default_factory=dict)
    success: dict[tuple[str, str, str], list[tuple[bool, bool]]] = field(default_factory=dict)
    candidates: dict[tuple[str, str, str], list[int]] = field(default_factory=dict)


def measure_context(key: tuple[str, str, str], measured: Measured, probabilities: np.ndarray, distances: np.ndarray,
                    truth: np.ndarray, described: list[int], threshold: float) -> None:
    """One context: the target is row 0 of probabilities / distances (candidate images x words)."""
    log_b1 = log_belief(probabilities, described)
    b1 = np.exp(log_b1)
    words, gains = scored_candidates(b1, probabilities, distances, threshold, set(described))
    points = measured.points.setdefault(key, [])
    after = []
    for w, gain in zip(words, gains):
        yes = bool(truth[w])
        log_b2 = log_belief(probabilities, described, [w] if yes else [], [] if yes else [w])
        points.append((float(gain), float(np.exp(log_b2[0]) - b1[0])))
        after.append(log_b2)
    measured.candidates.setdefault(key, []).append(len(words))
    best = after[int(np.argmax(gains))] if len(words) else log_b1
    measured.success.setdefault(key, []).append((int(np.argmax(log_b1)) == 0, int(np.argmax(best)) == 0))


def nearest_others(index: VectorIndex, query: np.ndarray, target: int, count: int) -> np.ndarray:
    """The target's `count` nearest images in the joint space (the target itself left out)."""
    _, ids = index.search(query, count + 1, threads=1)
    return np.array([i for i in ids[0] if i != target][:count])


def isotonic_probabilities(embedding: JointEmbedding, X: np.ndarray, V: np.ndarray, labels: np.ndarray):
    """p(d) fitted by isotonic regression (decreasing in d) on held-out (image, word) pairs."""
    iso = IsotonicRegression(increasing=False, out_of_bounds="clip", y_min=1e-4, y_max=1 - 1e-4)
    iso.fit(embedding.distances(X, V).ravel(), labels.ravel())
    return lambda distances: iso.predict(distances.ravel()).reshape(distances.shape)


def run_experiment(world, features: np.ndarray, encoder, config: EmbeddingExperiment, progress=None) -> dict:
    vocab = vocabulary(world, config.min_regions)
    rng = np.random.default_rng(config.seed)
    _, pools = split_attributes(vocab.labels, dict(zip(("test", "val", "train"), config.split_fractions)), rng)
    V = encoder.encode(vocab.texts)
    train = pools["pretrain"]["classifier-train"]
    embedding = JointEmbedding(features.shape[1], V.shape[1], config.embedding)
    losses = embedding.fit(features[train], V, vocab.labels[train])
    held_out = pools["val"]["classifier-test"]
    calibrated = isotonic_probabilities(embedding, features[held_out], V, vocab.labels[held_out])
    average = average_positive_distance(embedding.distances(features[train], V), vocab.labels[train])
    test = pools["test"]["classifier-test"]
    index = VectorIndex(embedding.image_embeddings(features[test]), ids=test)
    vocab_of = {w: i for i, w in enumerate(vocab.words)}
    others_count = min(config.candidates, len(test)) - 1  # a small world's test split may hold fewer images
    measured = Measured()
    kept = 0
    while kept < config.contexts:
        target_at = int(rng.integers(len(test)))
        target = int(test[target_at])
        described = [vocab_of[world.attributes.index(a)] for a in
                     description_attributes(world.describe(target, rng), world.synonyms)
                     if world.attributes.index(a) in vocab_of]
        if not described:
            continue  # a description with no word of the vocabulary grounds nothing
        kept += 1
        others = {"random": rng.choice(np.delete(test, target_at), others_count, replace=False),
                  "neighbours": nearest_others(index, embedding.image_embeddings(features[[target]]), target,
                                               others_count)}
        for setup in SETUPS:
            images = np.concatenate([[target], others[setup]])
            distances = embedding.distances(features[images], V)
            thesis = embedding.predict_proba(features[images], V)
            for calibration, probabilities in (("thesis", thesis), ("isotonic", calibrated(distances))):
                for threshold in THRESHOLDS:
                    cut = average if threshold == "average" else context_threshold(distances, described)
                    measure_context((setup, threshold, calibration), measured, probabilities, distances,
                                    vocab.labels[target], described, cut)
        if progress is not None:
            progress()
    return {"measured": measured, "losses": losses, "vocabulary": len(vocab.words), "average_threshold": average,
            "zero_shot": zero_shot(world, features, encoder, embedding, vocab, V, pools, config, rng)}


def zero_shot(world, features: np.ndarray, encoder, embedding: JointEmbedding, vocab: Vocabulary, V: np.ndarray,
              pools: dict, config: EmbeddingExperiment, rng: np.random.Generator) -> dict | None:
    """Beyond the thesis: describing the target with synonyms never seen in training. The
    embedding grounds them through the text encoder; chapter 4's per-predicate classifiers,
    trained on the same labels under the words' first forms, cannot. Retrieval success among
    `candidates` random held-out images (the pretrain split's classifier-test pool), two
    described words per target; None when no word has a second form."""
    from services.skills.objects.classifiers import ClassifierBank, fit_labels
    other_forms = [world.synonyms[world.attributes[w]][1:] for w in vocab.words]
    if not any(other_forms):
        return None
    train, test = pools["pretrain"]["classifier-train"], pools["pretrain"]["classifier-test"]
    bank = ClassifierBank({text: fit_labels(text, {int(i): bool(vocab.labels[i, w]) for i in train}, features,
                                            seed=config.seed) for w, text in enumerate(vocab.texts)}, features.shape[1])
    wins = {(backend, words): [] for backend in ("embedding", "classifiers") for words in ("trained", "synonyms")}
    for _ in range(config.contexts):
        images = rng.choice(test, min(config.candidates, len(test)), replace=False)  # the target is images[0]
        choices = [w for w in np.flatnonzero(vocab.labels[images[0]]) if other_forms[w]]
        if len(choices) < 2:
            continue
        described = rng.choice(choices, 2, replace=False)
        synonyms = [str(rng.choice(other_forms[w])) for w in described]
        for words, texts, vectors in (("trained", [vocab.texts[w] for w in described], V[described]),
                                      ("synonyms", synonyms, encoder.encode(synonyms))):
            belief = log_belief(embedding.predict_proba(features[images], vectors), list(range(len(texts))))
            scores = bank.scores(texts, features[images])
            best = np.flatnonzero(scores == scores.max())
            wins["embedding", words].append(int(np.argmax(belief)) == 0)
            wins["classifiers", words].append(int(rng.choice(best)) == 0)  # ties at random, as chapter 4 guesses
    return {f"{backend}_{words}": float(np.mean(found)) for (backend, words), found in wins.items()} | \
        {"contexts": len(wins["embedding", "trained"]), "candidates": int(min(config.candidates, len(test)))}


def summary_rows(measured: Measured) -> list[dict]:
    rows = []
    for (setup, threshold, calibration), points in measured.points.items():
        success = np.array(measured.success[setup, threshold, calibration], dtype=float)
        gains, changes = (np.array(v) for v in zip(*points)) if points else (np.zeros(0), np.zeros(0))
        rows.append({"candidates": setup, "threshold": threshold, "calibration": calibration,
                     "useful_fraction": float(np.mean(changes > 0)) if len(changes) else 0.0,
                     "harmful_fraction": float(np.mean(changes < 0)) if len(changes) else 0.0,
                     "success_without": float(success[:, 0].mean()), "success_with": float(success[:, 1].mean()),
                     "candidates_per_context": float(np.mean(measured.candidates[setup, threshold, calibration])),
                     "gain_change_correlation": float(np.corrcoef(gains, changes)[0, 1]) if len(points) > 2 else 0.0,
                     "queries": len(points)})
    return rows


def plot(measured: Measured, calibration: str, path) -> None:
    """Figure 8.2: J(q) against b2(i*) - b1(i*), useful queries blue, harmful red."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    figure, axes = plt.subplots(len(SETUPS), len(THRESHOLDS), figsize=(9, 7), squeeze=False)
    for r, setup in enumerate(SETUPS):
        for c, threshold in enumerate(THRESHOLDS):
            ax = axes[r][c]
            points = np.array(measured.points.get((setup, threshold, calibration), [])).reshape(-1, 2)
            useful = points[:, 1] > 0
            ax.scatter(points[useful, 0], points[useful, 1], s=4, c="tab:blue", label="useful")
            ax.scatter(points[~useful, 0], points[~useful, 1], s=4, c="tab:red", label="harmful or none")
            ax.axhline(0, color="grey", linewidth=0.5)
            ax.set(title=f"{setup} candidates, {threshold} threshold", xlabel="J(q)", ylabel="b2(i*) - b1(i*)")
            ax.title.set_fontsize(9)
    axes[0][0].legend(fontsize=7)
    figure.suptitle(f"Clarification queries from the joint space, {calibration} calibration (Figure 8.2)", fontsize=10)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def run_cli(args) -> int:
    import json
    import sys
    from pathlib import Path

    from rich.console import Console
    from rich.table import Table

    from services.worlds.text_encoder import TextEncoder
    from services.progress import progress_bar
    from services.runtime.settings import Settings
    from services.worlds.context import world_and_features

    settings = Settings.from_args(args)
    world, features = world_and_features(settings, progress=True)
    fractions = args.split_fractions or ((0.03,) * 3 if settings.world == "tabletop" else (0.1,) * 3)
    config = EmbeddingExperiment(contexts=args.contexts or (100 if args.quick else 1000), seed=args.seed,
                                 min_regions=args.min_regions, split_fractions=tuple(fractions),
                                 embedding=EmbeddingSettings(epochs=10 if args.quick else 30, seed=args.seed))
    with progress_bar(total=config.contexts, desc="contexts", unit="context", file=sys.stderr) as bar:
        result = run_experiment(world, features, TextEncoder(settings.cache_dir), config, lambda: bar.update(1))
    rows = summary_rows(result["measured"])
    table = Table(title=f"Clarifications from the joint space ({settings.world}, {result['vocabulary']} words, "
                        f"{config.contexts} contexts; Figure 8.2 data)")
    for column in ("candidates", "threshold", "calibration", "words / context", "useful", "harmful", "corr(J, Δb)",
                   "success without", "success with"):
        table.add_column(column, justify="left" if column in ("candidates", "threshold", "calibration") else "right")
    for row in rows:
        table.add_row(row["candidates"], row["threshold"], row["calibration"], f"{row['candidates_per_context']:.1f}",
                      f"{row['useful_fraction']:.3f}", f"{row['harmful_fraction']:.3f}",
                      f"{row['gain_change_correlation']:.3f}", f"{row['success_without']:.3f}",
                      f"{row['success_with']:.3f}")
    Console(width=130).print(table)
    shot = result["zero_shot"]
    if shot is not None:
        print(f"zero-shot synonyms ({shot['contexts']} contexts, {shot['candidates']} candidates, two described "
              f"words): embedding {shot['embedding_trained']:.3f} with the trained words, "
              f"{shot['embedding_synonyms']:.3f} with unseen synonyms; chapter 4 classifiers "
              f"{shot['classifiers_trained']:.3f} / {shot['classifiers_synonyms']:.3f}")
    plots = []
    if args.plots:
        Path(args.plots).mkdir(parents=True, exist_ok=True)
        for calibration in CALIBRATIONS:
            path = Path(args.plots) / f"embedding_clarify_{calibration}.png"
            plot(result["measured"], calibration, path)
            plots.append(str(path))
            print(f"wrote {path}", file=sys.stderr)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"experiment": "embedding-clarify", "world": settings.world,
                                               "setups": rows, "plots": plots, "vocabulary": result["vocabulary"],
                                               "average_threshold": result["average_threshold"],
                                               "zero_shot": result["zero_shot"],
                                               "final_loss": result["losses"][-1]}, indent=2))
    return 0
