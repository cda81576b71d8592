"""A field's level set as a triangle mesh: marching cubes (scikit-image) over an N³ grid, slab by slab.

    vertices, faces = extract_surface(values_at, lo, hi, res=512)        # values_at: (M, 3) -> (M,), numpy

Memory is bounded by a slab of the grid (``slab`` + 1 layers of N² values) and by the mesh itself, never by
N³: each slab of cells is evaluated, triangulated on its own and dropped. Neighbouring slabs share their
boundary layer of values, so marching cubes puts the same vertices on the shared plane in both (each one is
interpolated along an edge of that plane from its two values alone); they are merged by exact equality, so
the slabs' pieces join into one mesh, as watertight as one whole-grid pass would make it.
"""
from __future__ import annotations

from typing import Callable, Iterable, Optional

import numpy as np

from dmf.errors import DmfInputError

DEFAULT_SLAB = 32  # cells per slab: 33 layers of 512² float32 values are 35 MB


class LevelNotCrossed(DmfInputError):
    """The field is on one side of the level everywhere on the grid. `side` ("below" or "above") and `res`
    let a caller that took the level in other units say it in those."""

    def __init__(self, side: str, level: float, res: int):
        super().__init__(f"the field is {side} the level {level:g} everywhere on the {res}^3 grid: no surface")
        self.side, self.level, self.res = side, level, res


def grid_axes(lo, hi, res: int) -> list[np.ndarray]:
    """The res samples of each axis, corners included (float64)."""
    return [np.linspace(float(a), float(b), res) for a, b in zip(lo, hi)]


def extract_surface(values_at: Callable[[np.ndarray], np.ndarray], lo, hi, res: int, level: float = 0.0,
                    slab: int = DEFAULT_SLAB,
                    progress: Optional[Callable[[Iterable[int]], Iterable[int]]] = None) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) float64 in the field's coordinates, faces (F, 3) int64) of {values_at = level} over
    the res³ grid spanning the box [lo, hi]. Faces are wound so that their normals point towards larger
    values (outwards, for a signed distance). `progress` wraps the iterable of slab starts (a tqdm).
    Raises LevelNotCrossed (a DmfInputError) when the level is not crossed anywhere on the grid."""
    if res < 2 or slab < 1:
        raise DmfInputError(f"the grid needs res >= 2 and slab >= 1, got {res} and {slab}")
    from skimage import measure

    xs, ys, zs = grid_axes(lo, hi, res)
    spacing = (xs[1] - xs[0], ys[1] - ys[0], zs[1] - zs[0])
    yz = np.stack(np.meshgrid(ys, zs, indexing="ij"), axis=-1).reshape(-1, 2)
    starts: Iterable[int] = range(0, res - 1, slab)
    if progress is not None:
        starts = progress(starts)
    pieces_v, pieces_f, count = [], [], 0
    seen_below = seen_above = False
    for s in starts:
        e = min(s + slab, res - 1)  # layers s..e: this slab's cells, and the layer it shares with the next
        values = np.empty((e - s + 1, res, res), np.float32)
        for j, i in enumerate(range(s, e + 1)):  # a layer at a time: N² points, however large the slab
            values[j] = np.asarray(values_at(np.column_stack([np.full(len(yz), xs[i]), yz])), np.float32).reshape(res, res)
        if not np.all(np.isfinite(values)):
            raise DmfInputError("the field is not finite on the grid (NaN or inf values)")
        below, above = bool((values < level).any()), bool((values > level).any())
        seen_below |= below
        seen_above |= above
        if not (below and above):
            continue
        # In grid indices: a vertex on the plane shared with the next slab has the integer x index e in both
        # (s + (e - s), exact), which coordinates computed two ways would not always have.
        verts, faces, _, _ = measure.marching_cubes(values, level, allow_degenerate=False)
        verts = verts.astype(np.float64)
        verts[:, 0] += s
        pieces_v.append(verts)
        pieces_f.append(faces.astype(np.int64) + count)
        count += len(verts)
    if not pieces_v:
        side = "below" if seen_below else "above"
        raise LevelNotCrossed(side, level, res)
    vertices = np.concatenate(pieces_v)
    faces = np.concatenate(pieces_f)
    # The shared planes' vertices come twice, bit for bit: merge exactly, then drop faces that collapsed.
    unique, inverse = np.unique(vertices, axis=0, return_inverse=True)
    faces = inverse.reshape(-1)[faces]
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    origin = np.array([xs[0], ys[0], zs[0]])
    return origin + unique * np.asarray(spacing), faces[keep]
