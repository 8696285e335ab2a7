"""Loaders for local copies of Visual Genome and iMaterialist, on fixtures in their file formats."""
from __future__ import annotations

import json

import numpy as np
import pytest

from services.simulator.users import SimulatedUser
from services.worlds.datasets import DatasetError, IMaterialistWorld, VisualGenomeWorld, load_features


def write_vg(directory, with_features=True):
    attributes = [
        {"image_id": 1, "attributes": [
            {"object_id": 10, "names": ["cloud"], "attributes": ["white", "fluffy"], "x": 1, "y": 2, "w": 3, "h": 4},
            {"object_id": 11, "names": ["red car"], "attributes": ["parked"], "x": 1, "y": 2, "w": 3, "h": 4}]},
        {"image_id": 2, "attributes": [
            {"object_id": 12, "names": ["sky"], "x": 0, "y": 0, "w": 9, "h": 9},
            {"object_id": 13, "names": ["the"], "attributes": [], "x": 0, "y": 0, "w": 1, "h": 1}]}]
    (directory / "attributes.json").write_text(json.dumps(attributes))
    (directory / "region_descriptions.json").write_text(json.dumps(
        [{"id": 1, "regions": [{"region_id": 5, "image_id": 1, "phrase": "a white cloud", "x": 0, "y": 0,
                                "width": 5, "height": 5}]}]))
    if with_features:
        np.savez(directory / "features.npz", ids=np.array(["10", "11", "12", "13"]),
                 features=np.arange(16, dtype=np.float32).reshape(4, 4))


def test_visual_genome_objects_predicates_and_features(tmp_path):
    write_vg(tmp_path)
    world = VisualGenomeWorld(tmp_path)
    assert world.n_objects == 3 and world.regions == 1  # "the" has no predicate: skipped
    cloud = next(o for o in world.objects if o.source_id == "10")
    assert set(world.predicates_of(cloud.id)) == {"white", "fluffi", "cloud"}
    assert world.has(cloud.id, "cloud") and not world.has(cloud.id, "car")  # absent means negative
    assert world.features[cloud.id].tolist() == [0.0, 1.0, 2.0, 3.0]
    user = SimulatedUser(world)
    assert user.answer_label("fluffi", cloud.id) == "yes" and user.answer_label("red", cloud.id) == "no"
    description = world.describe(cloud.id, np.random.default_rng(0))
    assert set(description.split()) <= {"white", "fluffy", "cloud"}
    folds = world.folds(2)
    assert sorted(np.concatenate(folds).tolist()) == list(range(world.n_objects))


def test_features_npy_with_ids_and_clear_errors(tmp_path):
    np.save(tmp_path / "features.npy", np.ones((2, 3), dtype=np.float32))
    (tmp_path / "ids.txt").write_text("a\nb\n")
    assert sorted(load_features(tmp_path)) == ["a", "b"]
    (tmp_path / "ids.txt").write_text("a\n")
    with pytest.raises(DatasetError, match="1 ids but 2 feature rows"):
        load_features(tmp_path)
    empty = tmp_path / "none"
    empty.mkdir()
    write_vg(empty, with_features=False)
    with pytest.raises(DatasetError, match="no features"):
        VisualGenomeWorld(empty)


def test_imaterialist_labels_by_name(tmp_path):
    (tmp_path / "train.json").write_text(json.dumps({
        "images": [{"imageId": "1", "url": "http://x/1.jpg"}, {"imageId": "2", "url": "http://x/2.jpg"}],
        "annotations": [{"imageId": "1", "labelId": ["95", "66"]}, {"imageId": "2", "labelId": ["66"]}]}))
    np.savez(tmp_path / "features.npz", ids=np.array(["1", "2"]), features=np.eye(2, dtype=np.float32))
    with pytest.raises(DatasetError, match="label_names.json"):
        IMaterialistWorld(tmp_path)
    (tmp_path / "label_names.json").write_text(json.dumps({"95": "floral dress", "66": "blue"}))
    world = IMaterialistWorld(tmp_path)
    first = next(o for o in world.objects if o.source_id == "1")
    assert set(world.predicates_of(first.id)) == {"floral", "dress", "blue"}
    assert world.attributes == ["blue", "dress", "floral"]
    assert not world.has(1 - first.id, "dress") and world.has(1 - first.id, "blue")


def test_opal_worlds_lists_sizes(tmp_path, capsys):
    from services.cli import main
    write_vg(tmp_path)
    assert main(["worlds", "--visual-genome", str(tmp_path), "--json"]) == 0
    worlds = {w["world"]: w for w in json.loads(capsys.readouterr().out)["worlds"]}
    assert worlds["visual-genome"]["objects"] == 3 and worlds["tabletop"]["predicates"] >= 40
    assert worlds["emoji"]["objects"] == 2000 and worlds["imaterialist"]["objects"] is None
