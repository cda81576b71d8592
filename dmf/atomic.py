"""Atomic file output: write to a temporary file in the same folder, fsync, then rename; and the checks that
an output path can be written, made before the work that produces it.

A crash or SIGKILL at any moment leaves either the old file or the new one, never a torn one.
"""
from __future__ import annotations

import contextlib
import json
import os
import pathlib
import tempfile
from typing import Any, Iterable, Iterator, Mapping

import numpy as np

from dmf import inputs
from dmf.errors import DmfInputError


def _process_umask() -> int:
    """The umask, read without a window in which it is changed where the kernel reports it (Linux ≥ 4.7),
    else by setting it and putting it back at once."""
    with contextlib.suppress(OSError, ValueError):
        for line in pathlib.Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    # os.umask can only read the mask by replacing it, and the mask is process-global: a file another thread
    # created in between would get the temporary mask. Done once, at import (before dmf starts any threads
    # that write), and with 0o077, so that such a file would only be more private, never world-writable.
    old = os.umask(0o077)
    os.umask(old)
    return old


# mkstemp creates its temporary file 0600, and the rename keeps that mode, so every atomic output would be
# private to its owner. atomic_path gives the file the mode a plain open() would, 0666 & ~umask. The umask is
# read once, here, rather than per file: reading it may mean setting it (see _process_umask).
NEW_FILE_MODE = 0o666 & ~_process_umask()


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[pathlib.Path]:
    """Yield a temporary path beside `path`; on success it replaces `path`, on error it is removed.

    `suffix` keeps the extension for writers that infer the format from it (OpenImageIO, matplotlib).
    A write that fails for the file system's reasons (a full disk, a quota, an I/O error: OSError from the
    writer, fsync or the rename) is a one-line DmfInputError naming `path`; `path` keeps its old content.
    """
    path = pathlib.Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        suffix = path.suffix if suffix is None else suffix
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".tmp" + suffix, dir=path.parent)
        os.close(fd)
    except OSError as e:
        raise DmfInputError(f"cannot write {path}: {e.strerror or e}") from None
    tmp_path = pathlib.Path(tmp)
    try:
        yield tmp_path
        with open(tmp_path, "rb+") as f:
            # On the open descriptor, before the rename: the file never appears under `path` with mkstemp's 0600.
            os.fchmod(f.fileno(), NEW_FILE_MODE)
            os.fsync(f.fileno())
        os.replace(tmp_path, path)
    except OSError as e:
        with contextlib.suppress(OSError):
            tmp_path.unlink()
        raise DmfInputError(f"cannot write {path}: {e.strerror or e}") from None
    except BaseException:
        with contextlib.suppress(OSError):
            tmp_path.unlink()
        raise


@contextlib.contextmanager
def atomic_outputs(paths: Iterable[str | os.PathLike]) -> Iterator[list[pathlib.Path]]:
    """Temporary paths for several outputs of one command, written as one: only when the block completes do
    they replace their paths, so a failing last write (a full disk, a bad writer) leaves every old file as it
    was and no new one. Writers may be atomic themselves (they then write into the temporary path atomically).
    An error naming a temporary path is re-raised naming its output."""
    paths = [pathlib.Path(p) for p in paths]
    with contextlib.ExitStack() as stack:
        temps = [stack.enter_context(atomic_path(p)) for p in paths]
        try:
            yield temps
        except DmfInputError as e:
            message = str(e)
            for tmp, path in zip(temps, paths):
                message = message.replace(str(tmp), str(path))
            raise DmfInputError(message) from None


def check_output_file(path: str | os.PathLike, argument: str,
                      suffixes: Iterable[str] | None = None) -> pathlib.Path:
    """Check, before any work, that the file output `argument` = `path` can be written (atomically, so what
    matters is its folder): not an existing directory, a suffix among `suffixes` (any case) if given, and a
    parent that exists and is a writable directory. Raises a one-line DmfInputError naming `argument`."""
    path = pathlib.Path(path)
    if path.is_dir():
        raise DmfInputError(f"{argument} must be a file, got the directory {path}")
    if suffixes is not None:
        suffixes = tuple(s.lower() for s in suffixes)
        if path.suffix.lower() not in suffixes:
            raise DmfInputError(f"{argument} must end in {' or '.join(suffixes)}, got {path}")
    _check_writable_folder(path.parent, argument, path)
    return path


def check_output_dir(path: str | os.PathLike, argument: str) -> pathlib.Path:
    """Check, before any work, that the output directory `argument` = `path` can be written: an existing
    directory that is writable, or a new one whose parent exists and is writable. Raises a one-line
    DmfInputError naming `argument`."""
    path = pathlib.Path(path)
    if path.exists():
        if not path.is_dir():
            raise DmfInputError(f"{argument} must be a directory, got the file {path}")
        _check_writable_folder(path, argument, path)
    else:
        _check_writable_folder(path.parent, argument, path)
    return path


def _check_writable_folder(folder: pathlib.Path, argument: str, path: pathlib.Path) -> None:
    if not folder.exists():
        raise DmfInputError(f"{argument} {path}: the folder {folder} does not exist")
    if not folder.is_dir():
        raise DmfInputError(f"{argument} {path}: {folder} is not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise DmfInputError(f"{argument} {path}: the folder {folder} is not writable")
    # os.access answers from the permission bits, which root passes, and it does not see every reason a write
    # fails (an ACL or security-module rule, an exhausted inode table): creating a real file is the reliable test.
    try:
        fd, probe = tempfile.mkstemp(prefix=".dmf-write-check.", dir=folder)
    except OSError as e:
        raise DmfInputError(f"{argument} {path}: cannot write in the folder {folder} ({e.strerror})") from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(probe)


def save_npz(path: str | os.PathLike, arrays: Mapping[str, Any]) -> None:
    with atomic_path(path, suffix=".npz") as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **{k: np.asarray(v) for k, v in arrays.items()})


def load_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Every array of an .npz, CRC- and size-checked, without pickles; DmfInputError naming the file otherwise."""
    return inputs.load_npz(path)


def save_json(path: str | os.PathLike, obj: Any) -> None:
    """Strict JSON that any reader accepts: NaN and ±inf are written as null (`dmf.inputs.json_safe`)."""
    text = json.dumps(inputs.json_safe(obj), indent=2, sort_keys=False, allow_nan=False) + "\n"
    with atomic_path(path, suffix=".json") as tmp:
        tmp.write_text(text)


def save_text(path: str | os.PathLike, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
