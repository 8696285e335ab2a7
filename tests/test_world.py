import re
from pathlib import Path

import numpy as np
import pytest
from sklearn.linear_model import LogisticRegression
from sklearn.metrics import balanced_accuracy_score

from services.worlds import EXTRACTORS, TabletopWorld, WorldObject, load_features
from services.worlds import features as features_module

N = 200


@pytest.fixture(scope="module")
def world():
    return TabletopWorld(n_objects=N, seed=7)


def _descriptions(world, seed=0, per_object=3):
    rng = np.random.default_rng(seed)
    return [(i, world.describe(i, rng)) for i in range(world.n_objects) for _ in range(per_object)]


def _tokens(text):
    return re.findall(r"[a-z]+", text.lower())


# ---------------------------------------------------------------------------- determinism
def test_same_seed_gives_identical_world(world):
    twin = TabletopWorld(n_objects=N, seed=7)
    assert twin.objects == world.objects
    for i in (0, 1, N - 1):
        np.testing.assert_array_equal(twin.render(i), world.render(i))
        np.testing.assert_array_equal(twin.haptic(i), world.haptic(i))
    assert _descriptions(twin) == _descriptions(world)
    for a, b in zip(twin.folds(5), world.folds(5)):
        np.testing.assert_array_equal(a, b)


def test_different_seed_gives_different_world(world):
    other = TabletopWorld(n_objects=N, seed=8)
    same = sum(a.attributes == b.attributes for a, b in zip(world.objects, other.objects))
    assert same < N // 10
    assert not np.array_equal(other.render(0), world.render(0))
    assert not np.array_equal(other.haptic(0), world.haptic(0))
    assert not np.array_equal(other.folds(2)[0], world.folds(2)[0])


def test_objects_do_not_depend_on_world_size(world):
    small = TabletopWorld(n_objects=20, seed=7)
    assert small.objects == world.objects[:20]
    np.testing.assert_array_equal(small.render(19), world.render(19))


def test_render_is_independent_of_call_order(world):
    first = world.render(5)
    world.render(6)
    np.testing.assert_array_equal(world.render(5), first)


# ---------------------------------------------------------------------------- vocabulary
def test_attribute_families(world):
    families = world.families
    assert list(families) == ["category", "colour", "size", "pattern", "weight", "hardness", "sound", "contents"]
    assert len(families["category"]) >= 14
    assert {"mug", "bottle", "book", "box", "ball", "can", "bowl", "cup", "plate", "vase", "jar", "shoe",
            "block", "cone"} <= set(families["category"])
    assert len(families["colour"]) >= 12
    assert {"red", "orange", "blue", "purple"} <= set(families["colour"])
    assert families["size"] == ["small", "medium", "big"]
    assert families["pattern"] == ["plain", "striped", "dotted", "checkered", "zigzag"]
    assert set(families["weight"]) == {"heavy", "light"}
    assert set(families["hardness"]) == {"soft", "hard"}
    assert set(families["sound"]) == {"rattles", "silent"}
    assert set(families["contents"]) == {"full", "empty"}
    assert world.attributes == [a for values in families.values() for a in values]
    assert len(world.attributes) >= 40
    assert len(set(world.attributes)) == len(world.attributes)


def test_synonyms(world):
    assert set(world.synonyms) == set(world.attributes)
    for attribute, words in world.synonyms.items():
        assert words[0] == attribute
    assert {"scarlet", "crimson"} <= set(world.synonyms["red"])
    assert "large" in world.synonyms["big"]
    assert {"little", "tiny"} <= set(world.synonyms["small"])
    assert "sphere" in world.synonyms["ball"]
    assert "hefty" in world.synonyms["heavy"]
    every_word = [w for words in world.synonyms.values() for w in words]
    assert len(set(every_word)) == len(every_word)


def test_attributes_for_word(world):
    identity = str
    assert world.attributes_for_word("crimson", identity) == {"red"}
    assert world.attributes_for_word("Large", identity) == {"big"}
    assert world.attributes_for_word("table", identity) == set()
    crude_stem = lambda w: w[:5]  # noqa: E731 - any str -> str callable is accepted
    assert world.attributes_for_word("rattling", crude_stem) == {"rattles"}


def test_synonyms_are_unambiguous_after_snowball_stemming(world):
    snowball = pytest.importorskip("snowballstemmer").stemmer("english")
    for attribute, words in world.synonyms.items():
        for word in words:
            assert world.attributes_for_word(word, snowball.stemWord) == {attribute}, word


# ---------------------------------------------------------------------------- annotations
def test_every_object_is_annotated_in_every_family(world):
    assert len(world.objects) == N
    for i, obj in enumerate(world.objects):
        assert isinstance(obj, WorldObject) and obj.id == i
        assert set(obj.attributes) == set(world.families)
        for family, value in obj.attributes.items():
            assert value in world.families[family]
            assert world.has(i, value)
            assert sum(world.has(i, a) for a in world.families[family]) == 1
    seen = {value for obj in world.objects for value in obj.attributes.values()}
    assert seen == set(world.attributes)


def test_has_rejects_unknown_attribute_and_id(world):
    with pytest.raises(ValueError):
        world.has(0, "sparkly")
    with pytest.raises(IndexError):
        world.has(N, "red")


def test_weight_correlates_with_size_and_contents():
    objects = TabletopWorld(n_objects=3000, seed=0).objects

    def heavy_rate(family, value):
        group = [o for o in objects if o.attributes[family] == value]
        return np.mean([o.attributes["weight"] == "heavy" for o in group])

    assert heavy_rate("size", "big") > heavy_rate("size", "small") + 0.2
    assert heavy_rate("contents", "full") > heavy_rate("contents", "empty") + 0.1
    assert 0.05 < heavy_rate("size", "small") and heavy_rate("size", "big") < 0.95


# ---------------------------------------------------------------------------- language
def test_descriptions_only_mention_attributes_the_object_has(world):
    descriptions = _descriptions(world)
    wrong, mentions, with_category, non_visual = 0, [], 0, 0
    for i, text in descriptions:
        own = set(world.objects[i].attributes.values())
        mentioned = set()
        for token in _tokens(text):
            attributes = world.attributes_for_word(token, str)
            wrong += bool(attributes - own)
            mentioned |= attributes & own
        mentions.append(len(mentioned))
        with_category += world.objects[i].attributes["category"] in mentioned
        non_visual += any(world.objects[i].attributes[f] in mentioned
                          for f in ("weight", "hardness", "sound", "contents"))
    n = len(descriptions)
    assert wrong <= 0.01 * n  # a typo may rarely turn into another word ("tiny" -> "tin")
    assert max(mentions) <= 4
    assert np.mean([m >= 1 for m in mentions]) > 0.9  # the rest lost their only attribute word to a typo
    assert 0.5 * n < with_category < 0.9 * n
    assert non_visual > 0.3 * n
    assert len({text for _, text in descriptions}) > 0.7 * n


def test_descriptions_contain_typos_and_varied_templates(world):
    texts = [text for _, text in _descriptions(world)]
    vocabulary = {w for words in world.synonyms.values() for w in words}
    # Words that are neither attribute words nor frequent template/filler words are typos.
    counts = {}
    for text in texts:
        for token in _tokens(text):
            counts[token] = counts.get(token, 0) + 1
    rare = sum(c for t, c in counts.items() if t not in vocabulary and c <= 3)
    assert rare > 0
    assert any(t.startswith("something") for t in texts)
    assert any(" that is " in t for t in texts)
    assert any(t.startswith("it's") for t in texts)


def test_describe_is_deterministic_given_rng(world):
    a = [world.describe(3, np.random.default_rng(42)) for _ in range(2)]
    assert a[0] == a[1]


# ---------------------------------------------------------------------------- perception
def test_render_shape_and_variety(world):
    images = [world.render(i) for i in range(8)]
    for image in images:
        assert image.shape == (128, 128, 3) and image.dtype == np.uint8
        assert image.std() > 10
    assert not np.array_equal(images[0], images[1])


def test_non_visual_attributes_do_not_change_the_image(world):
    i = 11
    attrs = dict(world.objects[i].attributes)
    flipped = dict(attrs, weight="light" if attrs["weight"] == "heavy" else "heavy",
                   contents="full" if attrs["contents"] == "empty" else "empty")
    altered = TabletopWorld(n_objects=N, seed=7)
    altered.objects[i] = WorldObject(i, flipped)
    np.testing.assert_array_equal(altered.render(i), world.render(i))
    assert not np.array_equal(altered.haptic(i), world.haptic(i))


def test_haptic_separates_heavy_from_light(world):
    haptics = np.stack([world.haptic(i) for i in range(N)])
    assert haptics.shape == (N, 16) and haptics.dtype == np.float32
    heavy = np.array([world.has(i, "heavy") for i in range(N)])
    assert haptics[heavy, 0].mean() > haptics[~heavy, 0].mean() + 1.0
    # Noisy, not an oracle: the classes overlap on the weight channel.
    threshold = (haptics[heavy, 0].mean() + haptics[~heavy, 0].mean()) / 2
    accuracy = np.mean((haptics[:, 0] > threshold) == heavy)
    assert 0.7 < accuracy < 0.99


def test_folds_are_disjoint_and_cover_all_ids(world):
    folds = world.folds(5)
    assert len(folds) == 5
    joined = np.concatenate(folds)
    assert sorted(joined.tolist()) == list(range(N))
    assert all(abs(len(f) - N / 5) <= 1 for f in folds)
    assert not np.array_equal(folds[0], np.arange(len(folds[0])))  # shuffled, not contiguous
    with pytest.raises(ValueError):
        world.folds(0)


# ---------------------------------------------------------------------------- features
def test_feature_cache_is_written_and_reused(world, tmp_path, monkeypatch):
    calls = []
    real = features_module._VISUAL_EXTRACTORS["handcrafted"]

    def counting(w, progress):
        calls.append(w.n_objects)
        return real(w, progress)

    monkeypatch.setitem(features_module._VISUAL_EXTRACTORS, "handcrafted", counting)
    small = TabletopWorld(n_objects=40, seed=7)
    first = load_features(small, "handcrafted", cache_dir=tmp_path / "cache", progress=False)
    assert first.dtype == np.float32 and first.shape[0] == 40 and first.shape[1] > 16
    assert np.isfinite(first).all()
    assert [p.name for p in (tmp_path / "cache").iterdir()] == ["tabletop-s7-n40-handcrafted-v1.npy"]
    second = load_features(small, "handcrafted", cache_dir=tmp_path / "cache", progress=False)
    assert calls == [40]
    np.testing.assert_array_equal(first, second)
    # A different world gets its own cache entry.
    load_features(TabletopWorld(n_objects=40, seed=8), "handcrafted", cache_dir=tmp_path / "cache",
                  progress=False)
    assert calls == [40, 40]


def test_failed_write_leaves_no_cache(tmp_path, monkeypatch):
    def broken_save(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(features_module.np, "save", broken_save)
    with pytest.raises(OSError):
        load_features(TabletopWorld(n_objects=8, seed=1), "handcrafted", cache_dir=tmp_path, progress=False)
    assert list(Path(tmp_path).iterdir()) == []


def test_unknown_extractor_raises(world, tmp_path):
    with pytest.raises(ValueError) as error:
        load_features(world, "sift", cache_dir=tmp_path)
    for name in EXTRACTORS:
        assert name in str(error.value)


def test_handcrafted_features_are_linearly_separable(tmp_path):
    world = TabletopWorld(n_objects=600, seed=0)
    x = load_features(world, "handcrafted", cache_dir=tmp_path, progress=False)
    train, test = world.folds(2)
    for attribute in ("red", "heavy", "big", "striped", "ball"):
        y = np.array([world.has(i, attribute) for i in range(world.n_objects)])
        model = LogisticRegression(max_iter=2000, class_weight="balanced").fit(x[train], y[train])
        score = balanced_accuracy_score(y[test], model.predict(x[test]))
        assert score > 0.7, (attribute, score)


def test_efficientnet_features(tmp_path, capsys):
    world = TabletopWorld(n_objects=16, seed=3)
    x = load_features(world, "efficientnet", cache_dir=tmp_path, progress=False)
    assert x.shape == (16, 1280 + 16) and x.dtype == np.float32
    assert np.isfinite(x).all()
    assert capsys.readouterr().out == ""
    assert (tmp_path / "tabletop-s3-n16-efficientnet-v1.npy").exists()


def test_the_efficientnet_pca_is_cached_beside_the_features_and_loads_the_same(tmp_path, monkeypatch):
    from services.runtime.settings import Settings
    from services.worlds import context
    settings = Settings(n_objects=16, seed=3, cache_dir=tmp_path)
    monkeypatch.setattr(context, "_LOADED", {})
    _, computed = context.world_and_features(settings)
    reduced = tmp_path / "tabletop-s3-n16-efficientnet-v1.pca16.npy"
    assert reduced.exists()
    monkeypatch.setattr(context, "_LOADED", {})  # another process: the PCA is read, not recomputed
    monkeypatch.setattr(context, "PCA", None)
    _, loaded = context.world_and_features(settings)
    assert np.array_equal(computed, loaded)
