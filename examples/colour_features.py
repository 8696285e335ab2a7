"""An example feature extractor of your own: `--extractor examples.colour_features:mean_colours`.

A function from uint8 images (B, 128, 128, 3) to one row of features per image. opal standardises
the columns (and reduces more than 64 of them by PCA), caches the result per world and extractor
name, and gives it to every classifier. Change the function's name, or empty the cache
(--cache-dir), when you change what it computes. It must be importable wherever a service runs
(here: from the repository's root).
"""
import numpy as np


def mean_colours(images: np.ndarray) -> np.ndarray:
    """Each image's mean red, green and blue in a 4 x 4 grid of cells: 48 numbers."""
    batch = images.astype(np.float32).reshape(len(images), 4, 32, 4, 32, 3)
    return batch.mean(axis=(2, 4)).reshape(len(images), -1)
