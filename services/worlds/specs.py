"""What `--world` names: a built-in world, or one made from your own data as KIND:DIR; and what
`--extractor` names: a built-in feature extractor, or your own as MODULE:FUNCTION.

- `tabletop`, `emoji`: the built-in worlds (services/worlds/tabletop.py, emoji.py);
- `images:DIR`: a folder of images, with an optional annotations file (services/worlds/folder.py);
- `visual-genome:DIR`, `imaterialist:DIR`: local copies of the thesis' datasets with their
  precomputed features (services/worlds/datasets.py).

Only the form is checked here (a light module, imported by the settings); the folder is read when
the world is built, so a service host reports its own missing or bad data.
"""
from __future__ import annotations

import argparse

BUILT_IN = ("tabletop", "emoji")
FROM_DATA = ("images", "visual-genome", "imaterialist")
FEATURES_ONLY = ("visual-genome", "imaterialist")  # their loaders read precomputed features, not the images
FORMS = "tabletop, emoji, images:DIR, visual-genome:DIR or imaterialist:DIR"
BUILT_IN_EXTRACTORS = ("efficientnet", "handcrafted")


def parse_world(spec: str) -> tuple[str, str | None]:
    """(kind, folder or None); ValueError naming the accepted forms."""
    kind, colon, folder = spec.partition(":")
    if not colon and kind in BUILT_IN:
        return kind, None
    if colon and kind in FROM_DATA and folder:
        return kind, folder
    if colon and kind in FROM_DATA:
        raise ValueError(f"--world {spec}: give the folder after the colon, e.g. {kind}:~/photos")
    raise ValueError(f"--world {spec!r}: expected {FORMS}")


def world_spec(text: str) -> str:
    """argparse's type for --world: the spec as given, once its form is right."""
    try:
        parse_world(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def extractor_spec(text: str) -> str:
    """argparse's type for --extractor: a built-in one, or `package.module:function` (imported
    when features are computed, services/worlds/features.py)."""
    module, colon, function = text.partition(":")
    if text in BUILT_IN_EXTRACTORS or (colon and function.isidentifier()
                                       and all(part.isidentifier() for part in module.split("."))):
        return text
    raise argparse.ArgumentTypeError(f"--extractor {text!r}: expected {', '.join(BUILT_IN_EXTRACTORS)}, or your own "
                                     "as package.module:function")
