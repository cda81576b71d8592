"""Arrays the user hands to the CLI (.npy points and rays), validated at the edge.

Every problem with such a file is the user's to fix, so each one is a `DmfInputError` (one line, exit 2)
rather than a traceback from deep inside a tracer.
"""
from __future__ import annotations

import pathlib

import numpy as np

from dmf.errors import DmfInputError

# A direction this far from unit length is a mistake in the user's file, not float32 rounding.
UNIT_TOLERANCE = 1e-3


def load_array(path, columns: int, what: str) -> np.ndarray:
    """A non-empty, finite, numeric (N, columns) .npy as float64 (no pickles); DmfInputError otherwise."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise DmfInputError(f"{what} file not found: {path}")
    try:
        arr = np.load(path, allow_pickle=False)
    except Exception as e:
        raise DmfInputError(f"cannot read {what} {path}: {str(e).splitlines()[0][:200]}") from None
    if not isinstance(arr, np.ndarray) or arr.ndim != 2 or arr.shape[1] != columns or len(arr) == 0:
        raise DmfInputError(f"{what} {path} must be a non-empty (N, {columns}) array, got shape {getattr(arr, 'shape', '?')}")
    if not np.issubdtype(arr.dtype, np.number):
        raise DmfInputError(f"{what} {path} must be numeric, got dtype {arr.dtype}")
    arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise DmfInputError(f"{what} {path} contain NaN or inf")
    return arr


def load_points(path, dim: int = 3) -> np.ndarray:
    return load_array(path, dim, "points")


def load_rays(path) -> tuple[np.ndarray, np.ndarray]:
    """Origins (N, 3) and unit directions (N, 3) from an (N, 6) .npy; directions are renormalised after the check."""
    rays = load_array(path, 6, "rays")
    origins, directions = rays[:, :3], rays[:, 3:]
    length = np.linalg.norm(directions, axis=1)
    bad = np.abs(length - 1.0) > UNIT_TOLERANCE
    if bad.any():
        i = int(np.argmax(bad))
        raise DmfInputError(f"rays {path}: direction {i} has length {length[i]:.6g}; directions must be unit vectors")
    return origins, directions / length[:, None]
