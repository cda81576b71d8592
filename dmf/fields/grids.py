"""Discrete SDF and BDF grids: sampling from a mesh, trilinear lookup in JAX, and the BDF correction.

A grid is a `Grid` of arrays (a NamedTuple, hence a pytree), so it is traced and jitted as data:

    Grid(sdf=(n, n, n) float32, lo=(3,), hi=(3,), bdf=(n, n, n) float32 or None, bdf_sdf=(n, n, n, 2) or None)

Values are samples at the n³ cell corners x_ijk = lo + (i, j, k)·h with h = (hi − lo)/(n − 1).

The conservative BDF correction (`correct_bdf`)
-----------------------------------------------
The true BDF b is discontinuous across face planes, so trilinear interpolation of exact corner samples
can exceed b inside a cell and let a step skip the surface. A trilinear interpolant is a convex
combination of its 8 corners, so it is ≤ m_C inside cell C whenever every corner value is ≤ m_C. We
therefore give each corner the minimum of m_C over its incident cells, with m_C a *provable* lower bound
of b over C:

    S_C = {faces T : some p ∈ C is on T's inner side},  i.e.  n_T·(c − q_T) ≤ (h/2)·‖n_T‖₁
    m_C = min_{T ∈ S_C} dist(c, T) − r_C            (c the cell centre, r_C = ‖h‖/2 the half diagonal)

Proof: for p ∈ C outside the solid, every face backfacing from p is in S_C, and dist(p, T) ≥ dist(c, T)
− ‖p − c‖ ≥ dist(c, T) − r_C. This is applied to cells provably outside the solid by at least
τ = 3·r_C (exact Φ(c) ≥ τ, Φ being 1-Lipschitz).

The other cells (the band near the surface and the interior) keep the discrete SDF values, because
inside the solid b = Φ and because the silhouette and normals must be those of the discrete SDF: any cell
whose SDF corners change sign contains the true surface, so its corners have |Φ| ≤ 2·r_C and every cell
incident to them has Φ(c) < 3·r_C, i.e. lies in the band. Such corners therefore keep exactly their SDF
value, and the zero set of the corrected BDF interpolant equals that of the discrete SDF interpolant.
Corners shared by a band cell and an outside cell take min(SDF, m_C) ≥ τ − r_C > 0, which keeps
their sign. `tests/test_grids.py` checks both halves on a posed mesh against the brute-force BDF.
"""
from __future__ import annotations

import functools
import time
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from dmf.errors import DmfInputError
from dmf.fields.field import Field
from dmf.geometry.backface_search import backface_search, grouped_tiles, morton_codes
from dmf.geometry.exact import point_triangle_sqdist

REMEASURE_CHUNK = 1 << 16  # winning faces re-measured in float64 per pass


class Grid(NamedTuple):
    """Corner samples of one grid; the params of `field_from_grid`.

    A field reads sdf, lo, hi and, for kind 'bdf', bdf_sdf (or bdf and sdf when not stacked). bdf_raw and
    bdf_raw_band are read by no field: they are the uncorrected variants that measure what the correction
    costs, and `with_bdf` makes a field's params of either."""

    sdf: jax.Array  # (n, n, n) float32 Φ
    lo: jax.Array  # (3,) float32, the corner x_000
    hi: jax.Array  # (3,) float32, the corner x_(n-1)(n-1)(n-1)
    bdf: Optional[jax.Array] = None  # (n, n, n) float32 b, corrected or raw
    bdf_sdf: Optional[jax.Array] = None  # (n, n, n, 2) float32 [b, Φ], see `with_stacked_bdf`
    bdf_raw: Optional[jax.Array] = None  # (n, n, n) float32 exact samples of b
    bdf_raw_band: Optional[jax.Array] = None  # bdf_raw outside the correction's band, the SDF in it


# ---- lookup -----------------------------------------------------------------------------------------

def trilinear(values: jax.Array, lo: jax.Array, hi: jax.Array, x: jax.Array) -> jax.Array:
    """Trilinear interpolation of corner samples `values` (n, n, n[, C]) at x (..., 3), clamped to the box.

    With a trailing channel axis the result is (..., C): one index computation and one gather of C
    contiguous floats per corner serve every channel."""
    # Explicit broadcasting: this runs on a single point (3,) under vmap and on batches (..., 3).
    n = jnp.broadcast_to(jnp.array(values.shape[:3], dtype=jnp.float32), x.shape)
    lo, hi = jnp.broadcast_to(lo, x.shape), jnp.broadcast_to(hi, x.shape)
    u = (x - lo) / (hi - lo) * (n - 1.0)
    u = jnp.clip(u, 0.0, n - 1.0)
    i0 = jnp.clip(jnp.floor(u), 0.0, n - 2.0)
    f = u - i0
    i = i0.astype(jnp.int32)
    ix, iy, iz = i[..., 0], i[..., 1], i[..., 2]
    fx, fy, fz = f[..., 0], f[..., 1], f[..., 2]
    if values.ndim == 4:
        fx, fy, fz = fx[..., None], fy[..., None], fz[..., None]

    def corner(dx, dy, dz):
        return values[ix + dx, iy + dy, iz + dz]

    c00 = corner(0, 0, 0) * (1 - fx) + corner(1, 0, 0) * fx
    c10 = corner(0, 1, 0) * (1 - fx) + corner(1, 1, 0) * fx
    c01 = corner(0, 0, 1) * (1 - fx) + corner(1, 0, 1) * fx
    c11 = corner(0, 1, 1) * (1 - fx) + corner(1, 1, 1) * fx
    c0 = c00 * (1 - fy) + c10 * fy
    c1 = c01 * (1 - fy) + c11 * fy
    return c0 * (1 - fz) + c1 * fz


def _outside_box_bound(values, lo, hi, x):
    """Inside the box: trilinear. Outside: sqrt(d² + v(c)²), c the closest box point, d = ‖x − c‖.

    For a solid inside the (convex) box, (x − c)·(q − c) ≤ 0 for every solid point q, hence
    ‖x − q‖² ≥ d² + ‖c − q‖² and the bound never oversteps (given a conservative v(c) ≥ 0)."""
    c = jnp.clip(x, jnp.broadcast_to(lo, x.shape), jnp.broadcast_to(hi, x.shape))
    v = trilinear(values, lo, hi, c)
    return _lift_outside(x, c, v, v)


def _lift_outside(x, c, v, inside_value):
    """inside_value where x is in the box (x = c), else the bound sqrt(‖x − c‖² + v²) of `_outside_box_bound`."""
    d2 = jnp.sum((x - c) ** 2, axis=-1)
    outside = d2 > 0
    r = jnp.sqrt(jnp.where(outside, d2 + v * v, 1.0))
    return jnp.where(outside, r, inside_value)


def grid_sdf(params: Grid, x: jax.Array) -> jax.Array:
    return _outside_box_bound(params.sdf, params.lo, params.hi, x)


def stacked_bdf_sdf(grid: Grid) -> jax.Array:
    """The (n, n, n, 2) array [b, Φ] that `grid_bdf` reads (stored by `with_stacked_bdf`)."""
    return grid.bdf_sdf if grid.bdf_sdf is not None else jnp.stack([grid.bdf, grid.sdf], axis=-1)


def with_stacked_bdf(grid: Grid) -> Grid:
    """The grid plus its stacked [b, Φ] corners, so that the BDF lookup is one gather per corner."""
    return grid._replace(bdf_sdf=stacked_bdf_sdf(grid))


def with_bdf(grid: Grid, bdf: jax.Array) -> Grid:
    """The params of a BDF field with `bdf` (e.g. grid.bdf_raw) as its b: only the arrays the field reads."""
    return with_stacked_bdf(Grid(sdf=grid.sdf, lo=grid.lo, hi=grid.hi, bdf=bdf))


def grid_bdf(params: Grid, x: jax.Array) -> jax.Array:
    # Outside the box b ≥ Φ, so the SDF bound is safe there and the BDF grid is only read inside. Both
    # are needed at the same clamped point c, so one trilinear lookup of the stacked [b, Φ] serves both
    # (two separate lookups made every BDF step cost about two SDF steps).
    lo, hi = jnp.broadcast_to(params.lo, x.shape), jnp.broadcast_to(params.hi, x.shape)
    c = jnp.clip(x, lo, hi)
    both = trilinear(stacked_bdf_sdf(params), params.lo, params.hi, c)
    return _lift_outside(x, c, both[..., 1], both[..., 0])


@functools.lru_cache(maxsize=None)
def field_from_grid(kind: str = "sdf") -> Field:
    """A discrete field; params are a `Grid`, so a grid is traced and jitted as data.
    kind='sdf' provides only Φ; kind='bdf' adds b from the (corrected or raw) BDF grid stored in params.
    Cached, so that equal calls give the same static field."""
    if kind not in ("sdf", "bdf"):
        raise DmfInputError(f"grid kind must be 'sdf' or 'bdf', got {kind!r}")
    return Field(name=f"grid:{kind}", sdf=grid_sdf, bdf=grid_bdf if kind == "bdf" else None)


# ---- sampling from a mesh ----------------------------------------------------------------------------

def cubic_bounds(mesh, pad: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """A cube around the mesh with `pad` of its largest extent on every side (cubic cells)."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    lo, hi = v.min(0), v.max(0)
    centre, half = (lo + hi) / 2, (hi - lo).max() / 2 * (1 + 2 * pad)
    return centre - half, centre + half


def grid_points(n: int, lo, hi) -> np.ndarray:
    axes = [np.linspace(lo[k], hi[k], n) for k in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


def sample_mesh_grids(exact, n: int, bounds=None, pad: float = 0.1, raw_bdf: bool = True) -> tuple[Grid, dict]:
    """SDF (and raw BDF, as grid.bdf) samples at the n³ corners from a `dmf.geometry.exact.ExactMesh`; returns
    (grid, timings)."""
    grid, timings, _ = _sample_mesh_grids(exact, n, bounds, pad, raw_bdf)
    return grid, timings


def _sample_mesh_grids(exact, n, bounds, pad, raw_bdf):
    """`sample_mesh_grids` plus the float64 corner SDF (n, n, n), which `correct_bdf` can reuse."""
    if n < 4:
        raise DmfInputError(f"grid resolution must be at least 4, got {n}")
    lo, hi = cubic_bounds(exact.mesh, pad) if bounds is None else (np.asarray(bounds[0]), np.asarray(bounds[1]))
    pts = grid_points(n, lo, hi).reshape(-1, 3)
    t0 = time.perf_counter()
    sdf = exact.signed_distance(pts)[0]
    timings = {"sdf_s": time.perf_counter() - t0}
    grid = Grid(sdf=jnp.asarray(sdf.reshape(n, n, n), jnp.float32),
                lo=jnp.asarray(lo, jnp.float32), hi=jnp.asarray(hi, jnp.float32))
    if raw_bdf:
        t0 = time.perf_counter()
        bdf = exact.backface_distance(pts)
        timings["raw_bdf_s"] = time.perf_counter() - t0
        grid = grid._replace(bdf=jnp.asarray(bdf.reshape(n, n, n), jnp.float32))
    return grid, timings, sdf.reshape(n, n, n)


# ---- the conservative correction ---------------------------------------------------------------------

def relaxed_cell_bdf(exact, centres: np.ndarray, half_size: np.ndarray, progress: bool = False,
                     tile_starts: Optional[np.ndarray] = None) -> np.ndarray:
    """min_{T ∈ S_C} dist(c, T) for axis-aligned cells with centres (P, 3) and half edge lengths (3,).

    S_C = faces with n̂·(c − a) ≤ (h/2)·‖n̂‖₁ (some point of the cell is on the inner side). The face search
    (`dmf.geometry.backface_search`, the same answer as the brute force `dmf.geometry.exact.backface_min`) runs
    in float32 in the unit frame of `dmf.geometry.exact.ExactMesh`, with a slack margin of 1e-5 of the size so
    rounding can only add faces; the winning face is then re-measured in float64. `tile_starts`: the centres come
    in a spatially coherent order and these cut them into the search's tiles (`dmf.geometry.backface_search.
    grouped_tiles`); by default the search sorts them itself."""
    table = exact.backface_table()
    n = np.asarray(table[:, 9:12], np.float64)  # unnormalised normals in the unit frame
    hs = np.asarray(half_size, np.float64) * exact.frame_scale
    slack = (np.abs(n) @ hs + 1e-5 * np.linalg.norm(n, axis=1)).astype(np.float32)
    P = np.asarray(centres, np.float64)
    _, best = backface_search(exact.backface_blocks(), exact.to_unit_frame(P), slack, tile_starts=tile_starts,
                              progress=progress, desc="bdf correction")
    out = np.full(len(P), np.inf)
    found = np.nonzero(best >= 0)[0]
    for start in range(0, len(found), REMEASURE_CHUNK):  # bounded memory: 16M winners are 1 GB of triangles
        idx = found[start:start + REMEASURE_CHUNK]
        out[idx] = np.sqrt(point_triangle_sqdist(P[idx], exact.V[exact.F[best[idx]]]))
    return out


def _scatter_to_corners(per_offset, reduce, fill):
    """Corner array n³ from per-cell arrays (n−1)³, one per corner offset (dx, dy, dz) ∈ {0,1}³ (a dict), each
    combined into the corners it touches with `reduce` (np.minimum or np.maximum)."""
    m = next(iter(per_offset.values())).shape[0] + 1
    out = np.full((m, m, m), fill)
    for (dx, dy, dz), cell_values in per_offset.items():
        view = out[dx:dx + m - 1, dy:dy + m - 1, dz:dz + m - 1]
        reduce(view, cell_values, out=view)
    return out


def _gather_corners(values):
    """The 8 corner values of every cell of a corner array (a + 1, b + 1, c + 1): {(dx, dy, dz): (a, b, c)}."""
    a, b, c = (s - 1 for s in values.shape[:3])
    return {(dx, dy, dz): values[dx:dx + a, dy:dy + b, dz:dz + c]
            for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)}


OFFSETS = [(dx, dy, dz) for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)]


class CellLattice(NamedTuple):
    """The cells of one correction: they, their centres and sub-cells live in `lo..hi`, the grid's float32 box
    read back in float64, the box the trilinear lookup uses (n corners a side). `k`: sub-cells per cell edge."""

    n: int
    lo: np.ndarray
    hi: np.ndarray
    k: int
    position_error: float  # how far a sampled corner (float64 box) may be from the same corner of the float32 box

    @property
    def m(self) -> int:  # cells a side
        return self.n - 1

    @property
    def h(self) -> np.ndarray:
        return (self.hi - self.lo) / (self.n - 1)

    @property
    def r_cell(self) -> float:
        return 0.5 * float(np.linalg.norm(self.h))

    @property
    def tau(self) -> float:
        return 3.0 * self.r_cell * (1 + 1e-3)

    def centre_axes(self) -> list:
        h = self.h
        return [np.linspace(self.lo[i] + h[i] / 2, self.hi[i] - h[i] / 2, self.m) for i in range(3)]

    def centres(self, a: int, b: int) -> np.ndarray:
        """The centres ((b − a)·m², 3) of the cells whose first index is in [a, b)."""
        axes = self.centre_axes()
        return np.stack(np.meshgrid(axes[0][a:b], axes[1], axes[2], indexing="ij"), axis=-1).reshape(-1, 3)


def _lattice(grid: Grid, k: int) -> CellLattice:
    """The lattice of grid, whose corners are taken to be within float32 rounding of the grid's box (as
    `_sample_mesh_grids` samples them)."""
    lo32, hi32 = np.asarray(grid.lo, np.float32), np.asarray(grid.hi, np.float32)
    lo, hi = lo32.astype(np.float64), hi32.astype(np.float64)
    # Round to nearest: within half a float32 ulp; a whole ulp, and the linspace interpolation's rounding.
    error = float(np.max(np.spacing(np.abs(np.concatenate([lo32, hi32]))).astype(np.float64))) * 1.01
    error += 1e-15 * float(np.max(np.abs(np.concatenate([lo, hi]))))  # linspace's own float64 rounding
    return CellLattice(n=int(grid.sdf.shape[0]), lo=lo, hi=hi, k=int(k), position_error=error)


def _outside_cells(exact, centres: np.ndarray, corner_sdf: np.ndarray, r_cell: float, tau: float,
                   position_error: float = 0.0) -> np.ndarray:
    """Φ(c) ≥ τ for every cell centre c, decided as the exact Φ(c) would be but mostly without it. corner_sdf
    (a + 1, b + 1, c + 1) are the cells' corners, centres (a·b·c, 3) in the same order.

    Φ(c) ≥ τ > 0 iff c is not inside (winding number) and dist(c) ≥ τ. The unsigned distance is 1-Lipschitz
    and every corner is r_cell from the centre (plus `position_error`, the float64 sample box against the
    float32 box of the centres), so max_x |Φ(x)| − r_cell ≤ dist(c) ≤ min_x |Φ(x)| + r_cell over the cell's
    corners x: only cells whose bracket straddles τ need the distance query (a thin shell around the level set),
    while the winding number, which has no such bound on an open mesh, is queried for all cells that may be
    outside."""
    d = np.abs(np.asarray(corner_sdf, np.float64))
    corners = _gather_corners(d)
    hi = np.minimum.reduce(list(corners.values())).reshape(-1)
    lo = np.maximum.reduce(list(corners.values())).reshape(-1)
    # float64 rounding of libigl's distances, and the corners' offset between the two boxes.
    slack = r_cell * (1 + 1e-9) + 1e-12 * exact.size + 2.0 * position_error
    far = lo - slack >= tau
    maybe = ~far & (hi + slack >= tau)
    idx = np.nonzero(maybe)[0]
    far[idx] = exact.unsigned_distance(centres[idx])[0] >= tau
    idx = np.nonzero(far)[0]
    out = np.zeros(len(centres), bool)
    out[idx] = ~exact.inside(centres[idx])
    return out


def _sub_cell_bounds(exact, lattice: CellLattice, cells: np.ndarray, progress: bool = False) -> np.ndarray:
    """m_S = min_{T ∈ S_S} dist(c_S, T) − r_S for the k³ sub-cells S of each cell (flat indices (P,) into the m³
    cells): (P, k, k, k), searched in tiles cut from the outside cells of aligned groups of g³ cells
    (`lattice_group`)."""
    k, m, h = lattice.k, lattice.m, lattice.h
    sub_h = h / k
    r_sub = 0.5 * float(np.linalg.norm(sub_h))
    grid_k = np.stack(np.meshgrid(*[np.arange(k)] * 3, indexing="ij"), -1).reshape(-1, 3)
    offsets = (grid_k + 0.5) * sub_h - h / 2
    m_sub = np.full((len(cells), k, k, k), np.inf)
    if len(cells) == 0:
        return m_sub
    # The search's tiles are aligned groups of g³ cells (g³k³ ≥ 64 sub-cells, 2x2x2 cells for k = 2): cells in
    # Morton order of their index, each cell's sub-cells in turn, make each group one compact run.
    ijk = np.stack(np.unravel_index(cells, (m, m, m)), axis=1)
    by_cell = np.argsort(morton_codes(ijk), kind="stable")
    g = lattice_group(k)
    group = np.repeat(morton_codes(ijk[by_cell] // g), k ** 3)
    axes = lattice.centre_axes()
    centres = np.stack([axes[i][ijk[by_cell, i]] for i in range(3)], axis=1)
    sub = (centres[:, None, :] + offsets[None]).reshape(-1, 3)
    relaxed = relaxed_cell_bdf(exact, sub, sub_h / 2, progress=progress, tile_starts=grouped_tiles(group))
    # 1e-5 of the size covers float32 face selection among near-ties (the winner is re-measured in float64).
    m_sub[by_cell] = (relaxed - r_sub - 1e-5 * exact.size).reshape(len(cells), k, k, k)
    return m_sub


def lattice_group(k: int) -> int:
    """Edge g of the aligned groups of g³ cells that make one search tile (g³k³ ≥ 64 sub-cells)."""
    return 1 << max(0, int(np.ceil(np.log2(4 / k))))


# ---- the correction ----------------------------------------------------------------------------------

def correct_bdf(exact, grid: Grid, subdivisions: int = 2, progress: bool = False,
                corner_sdf: Optional[np.ndarray] = None) -> tuple[Grid, dict]:
    """Replace grid.bdf by the conservative corrected BDF (and, given grid.bdf_raw, set grid.bdf_raw_band);
    returns (grid, info). A stacked bdf_sdf of the input is dropped with the BDF it stacked.

    Each outside cell C is split into k³ sub-cells S (k = `subdivisions`), each with a proven lower bound
    m_S = min_{T ∈ S_S} dist(c_S, T) − r_S of b over S (module docstring). The trilinear interpolant is
    multilinear, so on each sub-box it is at most its value at one of the sub-box's corners: the interpolant
    stays ≤ b on C iff at each of the (k+1)³ sub-lattice points q of C, interp(q) ≤ μ_q = min of m_S over the
    sub-cells S ∋ q. The corners start at the constraint of the lattice points they coincide with (the
    sub-cells touching them), then each cell whose interpolant still exceeds some μ_q by δ lowers its 8
    corners by δ (a convex combination drops by exactly δ); lowering never breaks another cell's
    constraints, so one pass satisfies all of them. k = 1 is the plain rule: every corner ≤ min over its
    cells of the whole-cell bound.

    `corner_sdf`: the exact float64 SDF at the grid's corners (as `mesh_grids` has it), to classify the cells
    from brackets instead of querying every centre; the classification is the same (`_outside_cells`)."""
    t0 = time.perf_counter()
    k = int(subdivisions)
    if k < 1:
        raise DmfInputError(f"subdivisions must be >= 1, got {subdivisions}")
    lattice = _lattice(grid, k)
    m = lattice.m
    centres = lattice.centres(0, m)
    if corner_sdf is None:
        outside = exact.signed_distance(centres)[0] >= lattice.tau
    else:
        outside = _outside_cells(exact, centres, corner_sdf, lattice.r_cell, lattice.tau, lattice.position_error)
    t1 = time.perf_counter()
    out_idx = np.nonzero(outside)[0]
    m_sub = _sub_cell_bounds(exact, lattice, out_idx, progress=progress)
    t2 = time.perf_counter()
    out, info = _finish_correction(grid, lattice, out_idx, m_sub)
    info.update({"correction_s": time.perf_counter() - t0, "relaxed_bdf_s": t2 - t1, "cell_sdf_s": t1 - t0})
    return out, info


def _finish_correction(grid: Grid, lattice: CellLattice, out_idx: np.ndarray, m_sub: np.ndarray):
    """The corrected grid from the outside cells (flat indices, ascending) and their sub-cell bounds m_S (the
    lowering pass of `correct_bdf`), and the info without timings."""
    k, m = lattice.k, lattice.m
    sdf = np.asarray(grid.sdf, np.float64)
    # μ_q at the (k+1)³ sub-lattice points: min over the (up to 8) sub-cells containing q.
    padded = np.full((len(out_idx), k + 2, k + 2, k + 2), np.inf)
    padded[:, 1:-1, 1:-1, 1:-1] = m_sub
    mu = np.full((len(out_idx), k + 1, k + 1, k + 1), np.inf)
    for dx, dy, dz in OFFSETS:
        np.minimum(mu, padded[:, dx:dx + k + 1, dy:dy + k + 1, dz:dz + k + 1], out=mu)

    def cell_field(values_outside, fill):
        full = np.full(m ** 3, fill)
        full[out_idx] = values_outside
        return full.reshape(m, m, m)

    # Start: each corner at the constraint of the lattice point it is, over its incident outside cells.
    start = _scatter_to_corners({o: cell_field(mu[:, o[0] * k, o[1] * k, o[2] * k], np.inf) for o in OFFSETS},
                                np.minimum, np.inf)
    band_cell = cell_field(np.ones(len(out_idx)), 0.0)  # 1 on outside cells, 0 on band/interior cells
    touches_band = _scatter_to_corners({o: band_cell for o in OFFSETS}, np.minimum, 1.0) == 0.0
    values = np.where(touches_band, np.minimum(sdf, start), start)
    # One lowering pass: δ_C = max_q (interp(q) − μ_q) over C's lattice, and each corner drops by its cells' max δ.
    corners = {o: v.reshape(-1)[out_idx] for o, v in _gather_corners(values).items()}
    delta = np.zeros(len(out_idx))
    frac = np.arange(k + 1) / k
    for a in range(k + 1):
        for b in range(k + 1):
            for c in range(k + 1):
                w = {o: (frac[a] if o[0] else 1 - frac[a]) * (frac[b] if o[1] else 1 - frac[b])
                     * (frac[c] if o[2] else 1 - frac[c]) for o in OFFSETS}
                interp = sum(w[o] * corners[o] for o in OFFSETS if w[o] > 0)
                np.maximum(delta, interp - mu[:, a, b, c], out=delta)
    lowering = _scatter_to_corners({o: cell_field(delta, 0.0) for o in OFFSETS}, np.maximum, 0.0)
    corrected = values - lowering
    # Keep the sign of outside corners: where lowering reached 0, fall back to the whole-cell rule for the
    # cells around those corners (corner ≤ min over its cells of m_C = min_S m_S > 0), which is safe by the
    # convex-combination argument and only lowers the other corners of those cells.
    m_cell = cell_field(m_sub.reshape(len(out_idx), k ** 3).min(axis=1), np.inf)  # k³ columns: also for no rows
    whole_cell = _scatter_to_corners({o: m_cell for o in OFFSETS}, np.minimum, np.inf)
    flagged = (sdf > 0) & (corrected <= 0)
    n_flagged = int(flagged.sum())
    if n_flagged:
        flag_cell = np.zeros((m, m, m), bool)
        for dx, dy, dz in OFFSETS:
            flag_cell |= flagged[dx:dx + m, dy:dy + m, dz:dz + m]
        flag_cell &= np.isfinite(m_cell)
        cap = _scatter_to_corners({o: np.where(flag_cell, m_cell, np.inf) for o in OFFSETS}, np.minimum, np.inf)
        corrected = np.where(flagged, whole_cell, np.minimum(corrected, cap))
    out = grid._replace(bdf=jnp.asarray(corrected, jnp.float32), bdf_sdf=None)
    if grid.bdf_raw is not None:
        # For measuring what the correction costs: exact samples outside the band, the SDF in it (same surface,
        # but not conservative).
        raw_band = np.where(touches_band, sdf, np.asarray(grid.bdf_raw, np.float64))
        out = out._replace(bdf_raw_band=jnp.asarray(raw_band, jnp.float32))
    info = {"outside_cells": len(out_idx), "band_cells": m ** 3 - len(out_idx), "band_tau": lattice.tau,
            "cell_radius": lattice.r_cell, "subdivisions": k, "lowered_cells": int((delta > 0).sum()),
            "sign_fixups": n_flagged}
    return out, info


def mesh_grids(exact, n: int, pad: float = 0.1, correct: bool = True, raw_bdf: bool = False,
               subdivisions: int = 2, progress: bool = False) -> tuple[Grid, dict]:
    """The SDF grid plus the corrected BDF grid (and optionally the raw one, as bdf_raw, and bdf_raw_band).
    One process: a variant that ran the corner SDF and the cell classes in a worker process beside the search
    did not pay on two cores and was removed in issue 23 (docs/levers.md)."""
    t0 = time.perf_counter()
    grid, info, sdf64 = _sample_mesh_grids(exact, n, None, pad, raw_bdf)
    if raw_bdf:
        grid = grid._replace(bdf_raw=grid.bdf)
    if correct:
        grid, cinfo = correct_bdf(exact, grid, subdivisions=subdivisions, progress=progress, corner_sdf=sdf64)
        info.update(cinfo)
    if grid.bdf is not None:
        grid = with_stacked_bdf(grid)
    info["total_s"] = time.perf_counter() - t0
    return grid, info
