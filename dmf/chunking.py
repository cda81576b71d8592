"""Bounded-memory evaluation of a batched function over many points, in fixed-shape chunks.

Every chunk has the same shape (the last one is padded), so a jitted function compiles once whatever the
number of points. The chunk shape is the caller's: a matmul's last bit can depend on its batch shape, so
callers keep their own chunk sizes and padding to keep their numbers unchanged.
"""
from __future__ import annotations

from typing import Any, Callable, Iterable, Iterator, Optional

import jax
import jax.numpy as jnp
import numpy as np

PADS = ("edge", "zero")


def power_of_two_chunk(n: int, chunk: int, floor: int = 256) -> int:
    """`chunk` if n ≥ chunk, else the power of two ≥ max(floor, n): few distinct shapes for small queries,
    each no larger than it needs to be (floor a power of two)."""
    if n >= chunk:
        return chunk
    return max(floor, 1 << int(np.ceil(np.log2(max(n, 1)))))


def iter_chunked(fn: Callable, x, chunk: int, *, pad: str = "edge", dtype=np.float32,
                 progress: Optional[Callable[[Iterable[int]], Iterable[int]]] = None) -> Iterator[tuple[int, Any]]:
    """(start, outputs) for each chunk of `map_chunked`, in order, its padding rows already dropped: the same
    numbers, for callers that store or reduce them one chunk at a time so that memory stays bounded by the chunk
    and their own output arrays. For N = 0 nothing is yielded."""
    if pad not in PADS:
        raise ValueError(f"pad must be one of {PADS}, got {pad!r}")
    if chunk < 1:
        raise ValueError(f"chunk must be positive, got {chunk}")
    x = np.asarray(x) if dtype is None else np.asarray(x, dtype)
    n = x.shape[0]
    starts: Iterable[int] = range(0, n, chunk)
    if progress is not None:
        starts = progress(starts)
    for start in starts:
        part = x[start:start + chunk]
        missing = chunk - part.shape[0]
        if missing:
            if pad == "edge":
                fill = np.repeat(part[-1:], missing, axis=0)
            else:
                fill = np.zeros((missing,) + x.shape[1:], x.dtype)
            part = np.concatenate([part, fill])
        out = jax.device_get(fn(jnp.asarray(part)))
        yield start, jax.tree_util.tree_map(lambda a: np.asarray(a)[: chunk - missing], out)


def map_chunked(fn: Callable, x, chunk: int, *, pad: str = "edge", dtype=np.float32,
                progress: Optional[Callable[[Iterable[int]], Iterable[int]]] = None):
    """fn over x (N, ...) in chunks of exactly `chunk` rows, outputs concatenated along axis 0; numpy out.

    fn returns an array or a pytree of arrays, each with one row per input row. The last chunk is padded
    with copies of the last row (pad="edge") or with zeros (pad="zero") and its padding rows are dropped.
    x is cast to `dtype` first (None keeps its dtype). `progress`, if given, wraps the iterable of chunk
    starts (e.g. a tqdm). For N = 0, fn runs once on a chunk of zeros, to give the outputs' structure.
    `iter_chunked` gives the same chunks one at a time."""
    outs = [out for _, out in iter_chunked(fn, x, chunk, pad=pad, dtype=dtype, progress=progress)]
    if not outs:
        x = np.asarray(x) if dtype is None else np.asarray(x, dtype)
        out = jax.device_get(fn(jnp.zeros((chunk,) + x.shape[1:], x.dtype)))
        return jax.tree_util.tree_map(lambda a: np.asarray(a)[:0], out)
    return jax.tree_util.tree_map(lambda *a: np.concatenate(a), *outs)
