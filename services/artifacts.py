"""Model artifacts as named numpy arrays: an atomic .npz file (no pickle) and a content hash."""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np


def content_hash(arrays: dict[str, np.ndarray]) -> str:
    """sha256 over the arrays' names and bytes: equal content, equal hash (file timestamps aside)."""
    digest = hashlib.sha256()
    for name, array in sorted(arrays.items()):
        digest.update(name.encode())
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


def save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Atomic: a reader never sees a half-written file."""
    tmp = Path(f"{path}.tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)
