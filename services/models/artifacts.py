"""Model artifacts as named numpy arrays: an atomic .npz file (no pickle) and a content hash.

Artifacts come from the bus too (another host's trainer, or anyone who can publish), so reading
one trusts nothing in it: the file's size is bounded (`MAX_ARTIFACT_BYTES`), each member is
decompressed as a stream against a budget of uncompressed bytes (`MAX_UNCOMPRESSED_BYTES`; a
zip's own size fields can lie), object dtypes (pickles) are refused, and floating arrays must
be finite. A model class then checks its own invariants (its `validate`) before it is built.
"""
from __future__ import annotations

import hashlib
import os
import zipfile
import zlib
from pathlib import Path

import numpy as np
from numpy.lib import format as npy

# The largest real models measured (3000 objects, 500 words, 300 attributes; docs/trainer.md,
# "Models from the bus"): an embedding bank of 2.0 MB, a hierarchy model of 1.7 MB. The bounds leave
# room for worlds about 50 times larger, and bound what a bomb can cost.
MAX_ARTIFACT_BYTES = 128 * 2**20  # an .npz file or an artifact reply, as stored
MAX_UNCOMPRESSED_BYTES = 256 * 2**20  # every member's arrays together, decompressed
MAX_MEMBERS = 4096  # arrays in one artifact
CHUNK = 2**20  # bytes decompressed at a time


class ArtifactError(ValueError):
    """An artifact that is not a model this code may use: refused, never half-used."""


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


def _read_exactly(member, size: int, what: str) -> bytearray:
    """`size` bytes of a decompressing stream, read a chunk at a time (never more than asked)."""
    buffer = bytearray(size)
    view, done = memoryview(buffer), 0
    while done < size:
        got = member.readinto(view[done:done + CHUNK])
        if not got:
            raise ArtifactError(f"{what}: truncated ({done} of {size} bytes)")
        done += got
    return buffer


def _read_member(member, name: str, budget: int) -> np.ndarray:
    """One .npy member: its header first, its data only if the header's size fits the budget."""
    try:
        major, minor = npy.read_magic(member)
        if (major, minor) == (1, 0):
            shape, fortran_order, dtype = npy.read_array_header_1_0(member)
        elif (major, minor) == (2, 0):
            shape, fortran_order, dtype = npy.read_array_header_2_0(member)
        else:
            raise ArtifactError(f"{name}: .npy format {major}.{minor} is not read")
    except ArtifactError:
        raise
    except (ValueError, SyntaxError, EOFError) as exc:
        raise ArtifactError(f"{name}: not an .npy array ({exc})") from None
    if dtype.hasobject:
        raise ArtifactError(f"{name}: object arrays (pickles) are refused")
    if dtype.itemsize == 0 or any(d < 0 for d in shape):
        raise ArtifactError(f"{name}: no array of dtype {dtype} and shape {shape}")
    size = int(np.prod(shape, dtype=object)) * dtype.itemsize
    if size > budget:
        raise ArtifactError(f"{name}: {size} bytes uncompressed exceed the {MAX_UNCOMPRESSED_BYTES}-byte bound")
    data = _read_exactly(member, size, name)
    if member.read(1):  # also reaches the end of the stream, where zipfile checks the CRC
        raise ArtifactError(f"{name}: more bytes than its header declares")
    array = np.frombuffer(data, dtype=dtype, count=size // dtype.itemsize)
    return array.reshape(shape[::-1]).T if fortran_order else array.reshape(shape)


def load_npz(path: Path) -> dict[str, np.ndarray]:
    """Every array of an .npz file, read without pickle and within the bounds above; an
    ArtifactError says why a file is refused."""
    path = Path(path)
    size = path.stat().st_size
    if size > MAX_ARTIFACT_BYTES:
        raise ArtifactError(f"{path.name}: {size} bytes exceed the {MAX_ARTIFACT_BYTES}-byte bound")
    try:
        with zipfile.ZipFile(path) as archive:
            infos = archive.infolist()
            if len(infos) > MAX_MEMBERS:
                raise ArtifactError(f"{path.name}: {len(infos)} members exceed the bound of {MAX_MEMBERS}")
            arrays, budget = {}, MAX_UNCOMPRESSED_BYTES
            for info in infos:
                if not info.filename.endswith(".npy"):
                    raise ArtifactError(f"{path.name}: member {info.filename[:80]!r} is not an array")
                name = info.filename.removesuffix(".npy")
                with archive.open(info) as member:
                    array = _read_member(member, name, budget)
                budget -= array.nbytes
                arrays[name] = array
    except (zipfile.BadZipFile, zipfile.LargeZipFile, zlib.error, NotImplementedError, RuntimeError, EOFError,
            OSError) as exc:
        raise ArtifactError(f"{path.name}: not a readable .npz ({type(exc).__name__}: {exc})") from None
    for name, array in arrays.items():
        if array.dtype.kind in "fc" and not np.isfinite(array).all():
            raise ArtifactError(f"{path.name}: {name} has values that are not finite")
    return arrays


def module_arrays(module, prefix: str) -> dict[str, np.ndarray]:
    """A torch module's state dict as arrays named "<prefix>.<parameter>" (to store beside others)."""
    return {f"{prefix}.{name}": value.detach().numpy() for name, value in module.state_dict().items()}


def module_state(arrays: dict[str, np.ndarray], prefix: str) -> dict:
    """The inverse of `module_arrays`: the state dict stored under `prefix`."""
    import torch  # only models with a torch part need it
    return {name.removeprefix(f"{prefix}."): torch.as_tensor(value) for name, value in arrays.items()
            if name.startswith(f"{prefix}.")}


# -- checks a model class's `validate` is made of (each raises ArtifactError) ----------------
FLOAT, INT, BOOL, TEXT = "f", "iu", "b", "U"  # dtype kinds


def check(condition, problem: str) -> None:
    if not condition:
        raise ArtifactError(problem)


def require(arrays: dict[str, np.ndarray], name: str, kinds: str, shape: tuple) -> np.ndarray:
    """arrays[name], which must exist, have a dtype of one of `kinds` and the shape `shape`
    (a length per axis, None for any length)."""
    check(name in arrays, f"no {name!r} array")
    array = arrays[name]
    check(array.dtype.kind in kinds, f"{name}: dtype {array.dtype} is not of kind {kinds!r}")
    check(array.ndim == len(shape) and all(want is None or got == want for got, want in zip(array.shape, shape)),
          f"{name}: shape {array.shape}, expected {tuple('any' if s is None else s for s in shape)}")
    return array


def require_optional(arrays: dict[str, np.ndarray], name: str, kinds: str, shape: tuple) -> np.ndarray | None:
    """As `require`, for an array older files lack."""
    return require(arrays, name, kinds, shape) if name in arrays else None


def require_module(arrays: dict[str, np.ndarray], prefix: str, module) -> None:
    """The arrays under `prefix` are exactly the state of `module` (a torch module built for them)."""
    expected = {f"{prefix}.{name}": tuple(value.shape) for name, value in module.state_dict().items()}
    given = {name for name in arrays if name.startswith(f"{prefix}.")}
    check(given == set(expected), f"{prefix}: parameters {sorted(given)[:8]} are not {sorted(expected)[:8]}")
    for name, shape in expected.items():
        require(arrays, name, FLOAT, shape)
