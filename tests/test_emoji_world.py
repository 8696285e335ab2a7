import re

import numpy as np
import pytest

from services.worlds.predicates import extract_predicates, stem
from services.runtime.settings import Settings
from services.simulator.users import SimulatedUser
from services.worlds import EmojiWorld, TabletopWorld, load_features
from services.worlds import features as features_module
from services.worlds.context import WORLDS, feature_contexts, world_and_features

N = 150
_DETERMINERS = {"the", "a", "an", "that", "this"}


@pytest.fixture(scope="module")
def world():
    return EmojiWorld(n_objects=N, seed=0)


def _descriptions(world, seed=0, per_object=3):
    rng = np.random.default_rng(seed)
    return [(i, world.describe(i, rng)) for i in range(world.n_objects) for _ in range(per_object)]


def _tokens(text):
    return re.findall(r"[a-z]+", text.lower())


def _is_typo(token, word):
    """One deletion or one adjacent transposition (what describe() does)."""
    if len(token) == len(word) - 1:
        return any(word[:i] + word[i + 1:] == token for i in range(len(word)))
    if len(token) == len(word) and sorted(token) == sorted(word):
        return any(word[:i] + word[i + 1] + word[i] + word[i + 2:] == token for i in range(len(word) - 1))
    return False


def _find(world, char):
    return next(o.id for o in world.objects if o.emoji == char)


# ---------------------------------------------------------------------------- api + determinism
def test_api(world):
    assert world.name == "emoji" and world.n_objects == N and world.seed == 0
    assert "emoji" in WORLDS and WORLDS["emoji"] is EmojiWorld
    assert len(world.objects) == N and [o.id for o in world.objects] == list(range(N))
    assert list(world.families) == ["words"] and world.families["words"] == world.attributes
    assert set(world.synonyms) == set(world.attributes)
    assert len(set(world.attributes)) == len(world.attributes)
    for predicate, words in world.synonyms.items():
        assert words and all(stem(w) == predicate for w in words), predicate
    assert world.haptic(0).shape == (0,) and world.haptic(0).dtype == np.float32
    assert EmojiWorld.HAPTIC_DIM == 0
    with pytest.raises(IndexError):
        world.has(N, world.attributes[0])
    with pytest.raises(ValueError):
        world.has(0, "definitelynotaword")
    with pytest.raises(ValueError):
        EmojiWorld(n_objects=0)


def test_catalogue_size():
    big = EmojiWorld(n_objects=10, seed=0)
    assert 1000 < big.n_emoji < 1500  # single-code-point emoji with a visible glyph


def test_same_seed_gives_identical_world(world):
    twin = EmojiWorld(n_objects=N, seed=0)
    assert twin.objects == world.objects
    assert twin.attributes == world.attributes and twin.synonyms == world.synonyms
    for i in (0, 1, N - 1):
        np.testing.assert_array_equal(twin.render(i), world.render(i))
    assert _descriptions(twin) == _descriptions(world)
    for a, b in zip(twin.folds(5), world.folds(5)):
        np.testing.assert_array_equal(a, b)


def test_different_seed_gives_different_world(world):
    other = EmojiWorld(n_objects=N, seed=1)
    same = sum(a.emoji == b.emoji for a, b in zip(world.objects, other.objects))
    assert same < N // 10
    assert not np.array_equal(other.render(0), world.render(0))
    assert not np.array_equal(other.folds(2)[0], world.folds(2)[0])


def test_objects_do_not_depend_on_world_size(world):
    small = EmojiWorld(n_objects=20, seed=0)
    assert small.objects == world.objects[:20]
    np.testing.assert_array_equal(small.render(19), world.render(19))
    first = world.render(5)
    world.render(6)
    np.testing.assert_array_equal(world.render(5), first)


# ---------------------------------------------------------------------------- images
def test_images_are_non_blank_and_views_vary():
    base = EmojiWorld(n_objects=10, seed=0)
    u = base.n_emoji
    big = EmojiWorld(n_objects=2 * u + 5, seed=0)  # constructing is cheap; images are lazy
    for i in range(5):
        views = [big.objects[i + k * u] for k in range(3)]
        assert len({v.emoji for v in views}) == 1 and [v.view for v in views] == [0, 1, 2]
        images = [big.render(v.id) for v in views]
        for image in images:
            assert image.shape == (128, 128, 3) and image.dtype == np.uint8
            assert image.std() > 10
        assert not np.array_equal(images[0], images[1])
        assert np.abs(images[0].astype(int) - images[1].astype(int)).mean() > 5


def test_every_object_renders_a_distinct_rgb_image(world):
    """(Its speed is not asserted here: these machines are shared; a timed test only flakes.)"""
    images = [world.render(i) for i in range(N)]
    assert all(image.shape == (128, 128, 3) and image.dtype == np.uint8 for image in images)
    assert len({image.tobytes() for image in images}) == N


# ---------------------------------------------------------------------------- names -> predicates
def test_predicates_come_from_the_emoji_names():
    big = EmojiWorld(n_objects=1500, seed=0)
    apple = big.objects[_find(big, "\N{RED APPLE}")]
    assert "red apple" in apple.names
    assert {"red", "appl"} <= set(apple.attributes["words"])
    assert big.has(apple.id, "red") and big.has(apple.id, "appl")
    assert not big.has(apple.id, "green")  # absent from its names: negative
    cat = big.objects[_find(big, "\N{CAT FACE}")]
    assert {"cat", "face"} <= set(cat.attributes["words"])
    assert "appl" not in cat.attributes["words"]
    for obj in big.objects[:300]:
        expected = extract_predicates(" ".join(obj.names))
        assert list(obj.attributes["words"]) == expected and expected
        assert all(big.has(obj.id, p) for p in expected)
        assert sum(big.has(obj.id, p) for p in big.attributes) == len(expected)


def test_descriptions_only_use_the_emoji_words(world):
    descriptions = _descriptions(world)
    exact = total = 0
    for i, text in descriptions:
        own = {t for name in world.objects[i].names for t in name.split()}
        for token in _tokens(text):
            total += 1
            if token in own or token in _DETERMINERS:
                exact += 1
            else:
                assert any(_is_typo(token, w) for w in own | _DETERMINERS), (text, world.objects[i].names)
    assert exact / total > 0.9
    assert exact < total  # some typos
    texts = [t for _, t in descriptions]
    assert any(t.startswith("the ") for t in texts) and any(t.startswith(("a ", "an ")) for t in texts)
    names = {n for o in world.objects for n in o.names[1:]}
    assert any(t in names for t in texts)  # aliases are used too
    assert world.describe(3, np.random.default_rng(42)) == world.describe(3, np.random.default_rng(42))


def test_simulated_user_answers_from_the_names(world):
    user = SimulatedUser(world)
    for i in range(0, N, 7):
        own = world.objects[i].attributes["words"]
        assert user.answer_label(own[0], i) == "yes"
        foreign = next(p for o in world.objects for p in o.attributes["words"] if p not in own)
        assert user.answer_label(foreign, i) == "no"
    apple_words = SimulatedUser(world).attributes_of_stem
    assert all(len(a) == 1 for a in apple_words.values())


# ---------------------------------------------------------------------------- features + contexts
def test_world_and_features_has_no_haptic_context(tmp_path):
    settings = Settings(world="emoji", n_objects=N, extractor="handcrafted", cache_dir=tmp_path)
    world, x = world_and_features(settings)
    assert isinstance(world, EmojiWorld) and world.n_objects == N
    assert x.shape[0] == N and x.dtype == np.float32 and np.isfinite(x).all()
    contexts = feature_contexts(settings)
    assert contexts == {"visual": (0, x.shape[1])}
    raw = np.load(tmp_path / "emoji-s0-n150-handcrafted-v1.npy")
    assert raw.shape == x.shape  # no haptic columns at all
    assert [p.name for p in tmp_path.iterdir()] == ["emoji-s0-n150-handcrafted-v1.npy"]


def test_emoji_and_tabletop_caches_differ(tmp_path):
    load_features(EmojiWorld(n_objects=12, seed=0), "handcrafted", cache_dir=tmp_path, progress=False)
    load_features(TabletopWorld(n_objects=12, seed=0), "handcrafted", cache_dir=tmp_path, progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "emoji-s0-n12-handcrafted-v1.npy", "tabletop-s0-n12-handcrafted-v1.npy"]


def test_tabletop_features_unchanged(tmp_path):
    world = TabletopWorld(n_objects=40, seed=7)
    x = load_features(world, "handcrafted", cache_dir=tmp_path, progress=False)
    # The formula before the emoji world existed: haptic block of HAPTIC_DIM = 16 columns.
    visual = features_module._handcrafted(world, False)
    haptic = np.stack([world.haptic(i) for i in range(world.n_objects)])
    std = features_module._standardise
    reference = np.concatenate([std(visual) * np.sqrt(16 / visual.shape[1]), std(haptic)], axis=1).astype(np.float32)
    np.testing.assert_array_equal(x, reference)
    assert x.shape == (40, visual.shape[1] + 16)
    settings = Settings(world="tabletop", n_objects=40, seed=7, extractor="handcrafted", cache_dir=tmp_path)
    _, features = world_and_features(settings)
    contexts = feature_contexts(settings)
    assert contexts == {"visual": (0, visual.shape[1]), "haptic": (visual.shape[1], visual.shape[1] + 16)}
    assert features.shape == x.shape
    assert [p.name for p in tmp_path.iterdir()] == ["tabletop-s7-n40-handcrafted-v1.npy"]


def test_emoji_features_learn_a_frequent_predicate(tmp_path):
    from sklearn.linear_model import LogisticRegression
    from sklearn.metrics import balanced_accuracy_score

    world = EmojiWorld(n_objects=400, seed=0)
    x = load_features(world, "handcrafted", cache_dir=tmp_path, progress=False)
    train, test = world.folds(2)
    y = np.array([world.has(i, "face") for i in range(world.n_objects)])
    model = LogisticRegression(max_iter=2000, class_weight="balanced").fit(x[train], y[train])
    assert balanced_accuracy_score(y[test], model.predict(x[test])) > 0.6


def test_efficientnet_features(tmp_path, capsys):
    world = EmojiWorld(n_objects=16, seed=3)
    x = load_features(world, "efficientnet", cache_dir=tmp_path, progress=False)
    assert x.shape == (16, 1280) and x.dtype == np.float32 and np.isfinite(x).all()
    assert capsys.readouterr().out == ""
    assert (tmp_path / "emoji-s3-n16-efficientnet-v1.npy").exists()
