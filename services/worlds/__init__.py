"""Simulated worlds that dialog agents can talk about and perceive."""

from services.worlds.emoji import EmojiObject, EmojiWorld
from services.worlds.features import EXTRACTORS, load_features
from services.worlds.tabletop import TabletopWorld, WorldObject

__all__ = ["EXTRACTORS", "EmojiObject", "EmojiWorld", "TabletopWorld", "WorldObject", "load_features"]
