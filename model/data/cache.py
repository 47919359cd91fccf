"""Binary caches beside the data: npz files that carry the key of what they were built from.

A cache is used only when its key matches; a source that changed (size, mtime or
the bytes at its head and tail) gets a new key, so the cache is rebuilt. Writes go
to a temporary file renamed into place, so a crash never leaves half a cache; a
folder that cannot be written (a read-only dataset) simply goes without one.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from pepnet.files import atomic_write

VERSION = "1"  # bump when the format of what is cached changes
_PROBE = 1 << 16  # bytes hashed at each end of a file
SUFFIX = ".npz.cache"  # every cache file's name ends so (.gitignore ignores them)


def fingerprint(path: Path, *extra: object) -> str:
    """A key for the file's current content: size, mtime and a hash of its first and last 64 KiB."""
    st = path.stat()
    h = hashlib.blake2b(digest_size=16)
    h.update(f"{VERSION}|{st.st_size}|{st.st_mtime_ns}|{'|'.join(map(str, extra))}".encode())
    with path.open("rb") as f:
        h.update(f.read(_PROBE))
        f.seek(max(0, st.st_size - _PROBE))
        h.update(f.read(_PROBE))
    return h.hexdigest()


def digest(array: npt.NDArray) -> str:
    """A key for an array's dtype, shape and bytes (window bounds, say)."""
    h = hashlib.blake2b(digest_size=16)
    h.update(f"{array.dtype}|{array.shape}".encode())
    h.update(np.ascontiguousarray(array).tobytes())
    return h.hexdigest()


def combine(*keys: object) -> str:
    return hashlib.blake2b("|".join(map(str, keys)).encode(), digest_size=16).hexdigest()


def load(path: Path, key: str) -> dict[str, npt.NDArray] | None:
    """The arrays cached at path if it was built for key, else None."""
    try:
        with np.load(path, allow_pickle=False) as f:
            if str(f["_key"]) != key:
                return None
            return {name: f[name] for name in f.files if name != "_key"}
    except (OSError, KeyError, ValueError):
        return None


def save(path: Path, key: str, arrays: dict[str, npt.NDArray]) -> bool:
    """Write arrays with their key atomically; False (and no file) if the folder is not writable."""
    try:
        with atomic_write(path) as f:
            contents: dict[str, Any] = {"_key": np.array(key), **arrays}
            np.savez(f, **contents)
        return True
    except OSError:
        return False
