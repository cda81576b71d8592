"""Arrays the user hands to the CLI (.npy points and rays) and the .npz files dmf reads back, validated at the edge.

Every problem with such a file is the user's to fix, so each one is a `DmfInputError` (one line, exit 2)
rather than a traceback from deep inside a tracer.
"""
from __future__ import annotations

import hashlib
import io
import json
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
# The .npz members that dmf's own archives (params.npz, checkpoint.npz) reserve for their integrity record.
CHECKSUM_MEMBER = "__checksum__"
CONFIG_CHECKSUM_MEMBER = "__config_checksum__"
# Integers beyond this are not all exact in float32, which the fields are computed in.
FLOAT32_EXACT_INTEGER = 2**24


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
        values = arr.astype(np.float64)
    if not np.all(np.isfinite(values)):
        raise DmfInputError(f"{name} contain NaN or inf")
    _warn_precision(arr, name)
    return values


def _warn_precision(arr: np.ndarray, name: str) -> None:
    """Integer and half-precision inputs are read as they are, and said to be where they lose precision: the
    fields are computed in float32."""
    if arr.dtype == np.float16:
        warnings.warn(f"{name} are float16 (about 3 significant digits): the results are only as precise as "
                      "these rounded values")
    elif np.issubdtype(arr.dtype, np.integer) and arr.size and \
            max(abs(int(arr.min())), abs(int(arr.max()))) > FLOAT32_EXACT_INTEGER:
        warnings.warn(f"{name} are integers beyond 2^24 = {FLOAT32_EXACT_INTEGER}, which float32 (the fields' "
                      "precision) does not hold exactly: they are rounded")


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


def arrays_sha256(arrays) -> str:
    """sha256 of named arrays: each name, dtype, shape and its bytes (C order), in name order. The zip CRC
    only guards a member's bytes on the way through the archive; this names exactly the arrays that were
    saved, so a member swapped, dropped or rewritten by another program is seen too."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(json.dumps([name, a.dtype.str, list(a.shape)]).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def json_safe(obj):
    """`obj` as strict JSON values: numpy scalars and arrays as numbers and lists, tuples as lists, and NaN
    and ±inf as null (JSON has no such numbers, and Python's NaN token makes the file invalid JSON for every
    other reader). Anything else that JSON cannot hold is a TypeError."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        return json_safe(obj.item())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if obj is None or isinstance(obj, (str, bool, int)):
        return obj
    if hasattr(obj, "__array__"):
        return json_safe(np.asarray(obj))
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def json_sha256(obj) -> str:
    """sha256 of a JSON value in one canonical form (sorted keys, strict values as `json_safe` makes them),
    equal for a dict and the JSON that `dmf.atomic.save_json` wrote of it, read back."""
    text = json.dumps(json_safe(obj), sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def with_checksum(arrays, config=None) -> dict[str, np.ndarray]:
    """The arrays with their integrity record: the arrays' sha256 and, with `config`, the sha256 of the
    config they belong to (see `verified_arrays`)."""
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    if CHECKSUM_MEMBER in arrays or CONFIG_CHECKSUM_MEMBER in arrays:
        raise ValueError(f"{CHECKSUM_MEMBER} and {CONFIG_CHECKSUM_MEMBER} are reserved names")
    out = dict(arrays)
    out[CHECKSUM_MEMBER] = np.asarray(arrays_sha256(arrays))
    if config is not None:
        out[CONFIG_CHECKSUM_MEMBER] = np.asarray(json_sha256(config))
    return out


def verified_arrays(arrays: dict, path) -> tuple[dict, str | None, bool]:
    """(the arrays without their integrity record, the sha256 of the config they were saved with or None,
    whether they had a record at all). DmfInputError naming `path` if the arrays' checksum does not match."""
    arrays = dict(arrays)
    stored = arrays.pop(CHECKSUM_MEMBER, None)
    stored_config = arrays.pop(CONFIG_CHECKSUM_MEMBER, None)
    if stored is None:
        return arrays, None, False
    if stored.shape != () or stored.dtype.kind != "U" or arrays_sha256(arrays) != str(stored):
        raise DmfInputError(f"{path}: its arrays do not match their checksum (the file was changed or damaged "
                            "after it was written)")
    if stored_config is not None and (stored_config.shape != () or stored_config.dtype.kind != "U"):
        raise DmfInputError(f"{path}: its config checksum is not a string")
    return arrays, (None if stored_config is None else str(stored_config)), True


def check_config_checksum(stored: str | None, config, path, config_name: str) -> None:
    """DmfInputError unless `config` is the one whose sha256 `stored` records (None: nothing recorded)."""
    if stored is not None and json_sha256(config) != stored:
        raise DmfInputError(f"{path} was not saved with this {config_name} (one of the two was changed or "
                            "replaced after they were written)")
