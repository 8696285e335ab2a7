"""`--world images:DIR` (a folder of your own images) and the data worlds behind `--world KIND:DIR`:
building them from fixture folders, the errors that name the file and line, and a dialog typed
into `opal chat` over the services on a folder world."""
from __future__ import annotations

import json
import os
import re
import select
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from services.runtime.launch import stop_supervisor
from services.runtime.settings import Settings
from services.worlds.context import make_world, world_and_features
from services.worlds.datasets import DatasetError
from services.worlds.folder import ImageFolderWorld
from services.worlds.specs import parse_world
from tests.conftest import opal_up
from tests.test_datasets import write_vg

ROOT = Path(__file__).resolve().parents[1]

COLOURS = {"red": (220, 30, 30), "blue": (30, 60, 220), "green": (40, 180, 60), "yellow": (230, 210, 40)}
SHAPES = ("mug", "ball", "box")


def photo(colour: tuple[int, int, int], shape: str, size=(150, 200)) -> Image.Image:
    pixels = np.full((*size, 3), 240, np.uint8)
    yy, xx = np.mgrid[0:size[0], 0:size[1]]
    mask = {"ball": (yy - 75) ** 2 + (xx - 100) ** 2 < 45 ** 2,
            "box": (abs(yy - 75) < 40) & (abs(xx - 100) < 40),
            "mug": ((abs(yy - 75) < 50) & (abs(xx - 95) < 30)) | ((abs(yy - 75) < 15) & (abs(xx - 135) < 12))}[shape]
    pixels[mask] = colour
    return Image.fromarray(pixels)


def photo_folder(directory, annotated=("red_mug.png",)):
    """Twelve photos named like `red_mug.png`; the `annotated` ones described in annotations.jsonl."""
    directory.mkdir(parents=True, exist_ok=True)
    for name, colour in COLOURS.items():
        for shape in SHAPES:
            photo(colour, shape).save(directory / f"{name}_{shape}.png")
    lines = [json.dumps({"image": file, "words": [*file.removesuffix(".png").split("_"), "heavy"],
                         "description": ["the heavy " + file.removesuffix(".png").replace("_", " ")]})
             for file in annotated]
    (directory / "annotations.jsonl").write_text("\n".join(lines) + "\n")
    return directory


def test_a_folder_of_photos_is_a_world_named_by_its_annotations_or_file_names(tmp_path):
    world = ImageFolderWorld(photo_folder(tmp_path / "photos"))
    assert world.n_objects == 12 and [o.file for o in world.objects][:2] == ["blue_ball.png", "blue_box.png"]
    mug = next(o for o in world.objects if o.file == "red_mug.png")
    ball = next(o for o in world.objects if o.file == "green_ball.png")
    assert world.predicates(mug.id) == ["red", "mug", "heavi"] and world.predicates(ball.id) == ["green", "ball"]
    assert world.has(mug.id, "heavi") and not world.has(ball.id, "heavi") and world.has(ball.id, "ball")
    assert world.synonyms["heavi"] == ["heavy"] and "heavi" in world.attributes
    rng = np.random.default_rng(0)
    assert world.describe(mug.id, rng) == "the heavy red mug"  # its own description
    assert world.describe(ball.id, rng).startswith("the ") and set(world.describe(ball.id, rng).split()) <= {
        "the", "green", "ball"}
    image = world.render(mug.id)
    assert image.shape == (128, 128, 3) and image.dtype == np.uint8 and tuple(image[64, 64]) == (220, 30, 30)
    assert world.haptic(0).shape == (0,)
    with pytest.raises(ValueError, match="unknown attribute"):
        world.has(0, "purple")


def test_the_world_name_follows_the_pixels_not_the_annotations(tmp_path):
    folder = photo_folder(tmp_path / "photos")
    first = ImageFolderWorld(folder).name
    (folder / "annotations.jsonl").write_text("")  # words change; features would not
    assert ImageFolderWorld(folder).name == first
    photo((0, 0, 0), "box").save(folder / "red_box.png")
    assert ImageFolderWorld(folder).name != first and ImageFolderWorld(folder, n_objects=5).n_objects == 5


@pytest.mark.parametrize("line, error", [
    ("not json", "line 2: not JSON"),
    ('{"words": ["red"]}', 'line 2: needs "image"'),
    ('{"image": "purple_cat.png"}', "line 2: no image 'purple_cat.png'"),
    ('{"image": "red_mug.png"}', "line 2: 'red_mug.png' is annotated twice"),
    ('{"image": "blue_box.png", "words": "blue box"}', 'line 2: "words" must be a list of strings'),
    ('{"image": "blue_box.png", "colour": "blue"}', "line 2: unknown field 'colour'"),
    ('{"image": "blue_box.png", "description": 3}', 'line 2: "description" must be a string'),
])
def test_a_bad_annotation_line_is_refused_with_its_file_and_line(tmp_path, line, error):
    folder = photo_folder(tmp_path / "photos")
    with open(folder / "annotations.jsonl", "a") as annotations:
        annotations.write(line + "\n")
    with pytest.raises(DatasetError) as refused:
        ImageFolderWorld(folder)
    assert str(folder / "annotations.jsonl") in str(refused.value) and error in str(refused.value)


def test_an_unreadable_image_and_an_empty_or_missing_folder_are_refused_by_name(tmp_path):
    folder = photo_folder(tmp_path / "photos")
    (folder / "torn.jpg").write_bytes(b"\xff\xd8 not a jpeg")
    world = ImageFolderWorld(folder)
    torn = next(o.id for o in world.objects if o.file == "torn.jpg")
    with pytest.raises(DatasetError, match="torn.jpg: not an image"):
        world.render(torn)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no images"):
        ImageFolderWorld(tmp_path / "empty")
    with pytest.raises(DatasetError, match="no such folder"):
        make_world(f"images:{tmp_path / 'nowhere'}", 100, 0)


def test_world_specs_name_a_built_in_world_or_a_kind_and_folder(tmp_path):
    assert parse_world("tabletop") == ("tabletop", None)
    assert parse_world("images:/data/my photos") == ("images", "/data/my photos")
    for bad, says in (("photos", "expected tabletop, emoji, images:DIR"), ("images:", "give the folder"),
                      ("tabletop:x", "expected")):
        with pytest.raises(ValueError, match=says):
            parse_world(bad)
    assert Settings.from_argv(["--world", "images:/data"]).world == "images:/data"
    done = subprocess.run([sys.executable, "-m", "services.cli", "up", "--world", "photos"], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 2 and "expected tabletop, emoji, images:DIR" in done.stderr


def test_every_world_kind_gives_features_through_the_one_entry_point(tmp_path):
    folder = photo_folder(tmp_path / "photos")
    world, features = world_and_features(Settings(world=f"images:{folder}", extractor="handcrafted",
                                                  cache_dir=tmp_path / "cache"))
    assert isinstance(world, ImageFolderWorld) and features.shape[0] == 12 and np.isfinite(features).all()
    assert list((tmp_path / "cache").glob(f"{world.name}-*handcrafted*.npy"))  # cached by content hash
    (tmp_path / "vg").mkdir()
    write_vg(tmp_path / "vg")
    world, features = world_and_features(Settings(world=f"visual-genome:{tmp_path / 'vg'}", cache_dir=tmp_path))
    assert world.name == "visual-genome" and features.shape == (world.n_objects, world.features.shape[1])


PROMPT_ENDS = ("> ", "] ")  # "you> ", "you [yes / no / can't tell]> ", "Which object was it? [9, 1] "


def converse(command: list[str], answer, env: dict | None = None, limit: float = 120.0,
             turns: int = 100) -> tuple[str, str]:
    """`opal chat` with a person at the terminal: read up to each prompt and type `answer(said so far,
    prompt)`; (stdout, stderr) once it exits, which it must do with 0 within `turns` replies."""
    chat = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
                            cwd=ROOT)
    said, pending, replies = "", b"", 0
    while True:
        ready, _, _ = select.select([chat.stdout], [], [], limit)
        chunk = os.read(chat.stdout.fileno(), 4096) if ready else b""
        if not chunk:
            break
        pending += chunk
        text = pending.decode(errors="replace")
        if not text.endswith(PROMPT_ENDS):
            continue
        said, pending, replies = said + text, b"", replies + 1
        if replies > turns:  # far longer than any dialog: a loop, with its transcript
            chat.kill()
            raise AssertionError(f"the chat went on and on:\n{said[-4000:]}")
        chat.stdin.write(f"{answer(said, text.rsplit(chr(10), 1)[-1])}\n".encode())
        chat.stdin.flush()
    code = chat.wait(timeout=60)
    errors = chat.stderr.read().decode()
    assert code == 0, said + errors[-2000:]
    return said + pending.decode(errors="replace"), errors


def unhelpful(description: str):
    """A person who describes once, answers every question as unhelpfully as allowed ("none of
    these", "no"), says which it was, and quits when opal asks for the next description."""
    described = []

    def answer(said: str, prompt: str) -> str:
        if prompt.startswith("you> "):
            described.append(True)
            return description if len(described) == 1 else "quit"
        if "Which object was it?" in prompt:
            return prompt.rsplit("[", 1)[1].split(",")[0].strip(" ]")
        return "none of these" if "number" in prompt else "no"
    return answer


def test_your_own_extractor_is_imported_checked_and_cached(tmp_path, monkeypatch):
    folder = photo_folder(tmp_path / "photos")
    settings = Settings(world=f"images:{folder}", extractor="examples.colour_features:mean_colours",
                        cache_dir=tmp_path / "cache")
    world, features = world_and_features(settings)
    assert features.shape == (12, 48) and np.isfinite(features).all()
    assert list((tmp_path / "cache").glob(f"{world.name}-*-examples.colour_features-mean_colours-*.npy"))
    from services.worlds.features import load_features
    with pytest.raises(ValueError, match="cannot import it"):
        load_features(world, "examples.colour_features:no_such", tmp_path / "cache2", progress=False)
    monkeypatch.setattr("examples.colour_features.mean_colours", lambda images: np.zeros((1, 3)))
    with pytest.raises(ValueError, match="one row of finite numbers per image"):
        load_features(world, "examples.colour_features:mean_colours", tmp_path / "cache3", progress=False)
    assert Settings.from_argv(["--extractor", "mypackage.features:extract"]).extractor == "mypackage.features:extract"
    with pytest.raises(SystemExit):
        Settings.from_argv(["--extractor", "resnet"])


def visual_genome_folder(directory, n_objects: int = 48):
    """A Visual Genome copy in its file format: objects with names and attributes, and features
    that carry their colour and kind (as a CNN's would), so classifiers can learn them."""
    directory.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    colours, kinds = list(COLOURS), ["car", "cloud", "tree"]
    objects, rows = [], []
    for i in range(n_objects):
        colour, kind = colours[i % len(colours)], kinds[i % len(kinds)]
        objects.append({"object_id": 100 + i, "names": [kind], "attributes": [colour], "x": 0, "y": 0, "w": 1, "h": 1})
        rows.append(np.concatenate([np.eye(len(colours))[i % len(colours)], np.eye(len(kinds))[i % len(kinds)],
                                    rng.normal(0, 0.1, 4)]))
    (directory / "attributes.json").write_text(json.dumps([{"image_id": 1, "attributes": objects}]))
    np.savez(directory / "features.npz", ids=np.array([str(o["object_id"]) for o in objects]),
             features=np.array(rows, dtype=np.float32))
    return directory


def imaterialist_folder(directory, n_images: int = 48):
    """An iMaterialist copy in the competition's format: images with label ids, the labels' names,
    and features that carry them."""
    directory.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(1)
    names = {"1": "red", "2": "blue", "3": "green", "4": "dress", "5": "shoe", "6": "jacket"}
    annotations, rows = [], []
    for i in range(n_images):
        colour, garment = 1 + i % 3, 4 + i % 3
        annotations.append({"imageId": str(500 + i), "labelId": [str(colour), str(garment)]})
        rows.append(np.concatenate([np.eye(3)[colour - 1], np.eye(3)[garment - 4], rng.normal(0, 0.1, 4)]))
    (directory / "train.json").write_text(json.dumps({"images": [{"imageId": a["imageId"], "url": "http://x"}
                                                                 for a in annotations], "annotations": annotations}))
    (directory / "label_names.json").write_text(json.dumps(names))
    np.savez(directory / "features.npz", ids=np.array([a["imageId"] for a in annotations]),
             features=np.array(rows, dtype=np.float32))
    return directory


DATA_FOLDERS = {"images": photo_folder, "visual-genome": visual_genome_folder, "imaterialist": imaterialist_folder}
DESCRIPTIONS = {"images": "the heavy red mug", "visual-genome": "the red car", "imaterialist": "a blue dress"}


@pytest.mark.parametrize("kind", DATA_FOLDERS)
def test_a_person_chats_about_a_data_world_over_the_services(tmp_path, kind):
    """`opal up --world KIND:DIR`, then a dialog typed into `opal chat --domain objects`: the objects
    are listed (a folder's photos by file), the system asks and guesses, the trainer stores labels."""
    folder = DATA_FOLDERS[kind](tmp_path / kind)
    patch = pytest.MonkeyPatch()
    patch.setenv("OPAL_HOME", str(tmp_path / "home"))
    settings = opal_up(tmp_path, kind.replace("-", ""), n_objects=100, world=f"{kind}:{folder}")
    try:
        said, errors = converse([sys.executable, "-m", "services.cli", "chat", "--ns", settings.ns, "--domain",
                                 "objects", "--timeout", "60"], unhelpful(DESCRIPTIONS[kind]))
        assert "bye (1 dialog finished)" in errors
        assert bool(re.search(r"object \d+ \([a-z]+_[a-z]+\.png\): [a-z]", said)) == (kind == "images")
        assert "Is it object" in said or "Would you use the word" in said or "Which of these" in said
        from services.skills.objects.label_store import LabelStore
        store = LabelStore(settings.run_dir / "labels.sqlite")
        try:
            assert store.agents()  # the dialog's answers were stored by the trainer
        finally:
            store.close()
        if kind != "images":  # a dataset copy has features, not images: nothing to show a person on the web
            web = subprocess.run([sys.executable, "-m", "services.cli", "web", "--ns", settings.ns, "--setup",
                                  "objects"], capture_output=True, text=True, timeout=60)
            assert web.returncode == 2 and "no images to show people" in web.stderr and "images:DIR" in web.stderr
    finally:
        stop_supervisor(settings.ns)
        patch.undo()

