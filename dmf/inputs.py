"""Arrays the user hands to the CLI (.npy points and rays) and the .npz files dmf reads back, validated at the edge.

Every problem with such a file is the user's to fix, so each one is a `DmfInputError` (one line, exit 2)
rather than a traceback from deep inside a tracer.
"""
from __future__ import annotations

import io
import math
import os
import pathlib
import warnings
import zipfile

import numpy as np

from dmf.errors import DmfInputError

# A direction this far from unit length is a mistake in the user's file, not float32 rounding.
UNIT_TOLERANCE = 1e-3
NPY_VERSIONS = ((1, 0), (2, 0), (3, 0))


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return (text.splitlines()[0] if text else type(e).__name__)[:200]


def read_npy_header(fp, size: int, name: str) -> tuple[tuple[int, ...], bool, np.dtype]:
    """(shape, fortran_order, dtype) from the .npy header at fp, which holds `size` bytes in all.

    The data must be exactly as long as the header says: numpy allocates the array the header claims before
    it reads a byte, so one corrupt digit in a shape would otherwise ask for terabytes."""
    try:
        version = np.lib.format.read_magic(fp)
        if version not in NPY_VERSIONS:
            raise ValueError(f"unknown .npy format version {version[0]}.{version[1]}")
        # Versions 2.0 and 3.0 share the header layout (3.0 only allows utf-8 field names).
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        with warnings.catch_warnings():
            # A corrupt header makes numpy's parser warn (ast.literal_eval on a bad escape, "created on Python 2"
            # on a stray 'L'); what it returns is checked below, so its warnings would only be noise.
            warnings.simplefilter("ignore")
            shape, fortran_order, dtype = read_header(fp)
    except Exception as e:  # numpy's header parser raises ValueError, TypeError, SyntaxError, ... on corrupt bytes
        raise DmfInputError(f"cannot read {name}: not a valid .npy array ({_first_line(e)})") from None
    if dtype.hasobject:
        raise DmfInputError(f"cannot read {name}: it holds Python objects (dtype {dtype}); only plain arrays are read")
    if any(n < 0 for n in shape):
        raise DmfInputError(f"cannot read {name}: its header has the negative shape {shape}")
    if dtype.itemsize == 0:
        raise DmfInputError(f"cannot read {name}: it has the empty dtype {dtype}")
    expected = math.prod(shape) * dtype.itemsize
    if size - fp.tell() != expected:
        raise DmfInputError(f"cannot read {name}: truncated or corrupt, its header says shape {shape} of {dtype} "
                            f"({expected} bytes) but {size - fp.tell()} bytes of data follow")
    return shape, fortran_order, dtype


def load_array(path, columns: int, what: str) -> np.ndarray:
    """A non-empty, finite, real (N, columns) .npy as float64 (no pickles); DmfInputError otherwise."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise DmfInputError(f"{what} file not found: {path}")
    name = f"{what} {path}"
    try:
        with open(path, "rb") as f:
            shape, _, dtype = read_npy_header(f, os.fstat(f.fileno()).st_size, name)
            # Shape and dtype are known from the header: refuse before reading the data.
            if len(shape) != 2 or shape[1] != columns or shape[0] == 0:
                raise DmfInputError(f"{name} must be a non-empty (N, {columns}) array, got shape {shape}")
            if not np.issubdtype(dtype, np.number):
                raise DmfInputError(f"{name} must be numeric, got dtype {dtype}")
            if np.issubdtype(dtype, np.complexfloating):
                raise DmfInputError(f"{name} must be real, got the complex dtype {dtype}")
            f.seek(0)
            arr = np.lib.format.read_array(f, allow_pickle=False)
    except DmfInputError:
        raise
    except (OSError, ValueError, MemoryError) as e:
        raise DmfInputError(f"cannot read {name}: {_first_line(e)}") from None
    # A signalling-NaN bit pattern raises numpy's "invalid value" on the cast; the check below reports it.
    with np.errstate(invalid="ignore"):
        arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise DmfInputError(f"{name} contain NaN or inf")
    return arr


def load_points(path, dim: int = 3) -> np.ndarray:
    return load_array(path, dim, "points")


def load_rays(path) -> tuple[np.ndarray, np.ndarray]:
    """Origins (N, 3) and unit directions (N, 3) from an (N, 6) .npy; directions are renormalised after the check."""
    rays = load_array(path, 6, "rays")
    origins, directions = rays[:, :3], rays[:, 3:]
    with np.errstate(over="ignore"):  # a length that overflows is inf, which the unit check below reports
        length = np.linalg.norm(directions, axis=1)
    bad = np.abs(length - 1.0) > UNIT_TOLERANCE
    if bad.any():
        i = int(np.argmax(bad))
        raise DmfInputError(f"rays {path}: direction {i} has length {length[i]:.6g}; directions must be unit vectors")
    return origins, directions / length[:, None]


def load_npz(path) -> dict[str, np.ndarray]:
    """Every array of an .npz (as np.savez writes it), CRC-checked, without pickles; DmfInputError naming the
    file and what is wrong otherwise."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise DmfInputError(f"file not found: {path}")
    arrays: dict[str, np.ndarray] = {}
    try:
        with zipfile.ZipFile(path) as zf:
            for info in zf.infolist():
                if not info.filename.endswith(".npy"):
                    raise DmfInputError(f"{path} is not an array archive: it holds {info.filename!r}")
                key = info.filename[:-len(".npy")]
                if key in arrays:
                    raise DmfInputError(f"{path} holds the array {key!r} twice")
                # zf.read checks the member's CRC, which reading only as far as the header asks for would not.
                data = zf.read(info)
                buf = io.BytesIO(data)
                read_npy_header(buf, len(data), f"{path} (array {key!r})")
                buf.seek(0)
                arrays[key] = np.lib.format.read_array(buf, allow_pickle=False)
    except DmfInputError:
        raise
    except Exception as e:  # zipfile and zlib raise BadZipFile, zlib.error, EOFError, NotImplementedError, ... on corrupt bytes
        raise DmfInputError(f"cannot read {path}: {_first_line(e)}") from None
    return arrays
