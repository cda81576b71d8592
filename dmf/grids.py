"""Discrete SDF and BDF grids: sampling from a mesh, trilinear lookup in JAX, and the BDF correction.

A grid is a dict of arrays (``GridParams``), so it is traced and jitted as data:

    {"sdf": (n, n, n) float32, "bdf": (n, n, n) float32 (optional), "lo": (3,), "hi": (3,)}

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

import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dmf.errors import DmfInputError

GridParams = dict[str, Any]


# ---- lookup -----------------------------------------------------------------------------------------

def trilinear(values: jax.Array, lo: jax.Array, hi: jax.Array, x: jax.Array) -> jax.Array:
    """Trilinear interpolation of corner samples `values` (n, n, n) at x (..., 3), clamped to the box."""
    n = jnp.array(values.shape, dtype=jnp.float32)
    u = (x - lo) / (hi - lo) * (n - 1.0)
    u = jnp.clip(u, 0.0, n - 1.0)
    i0 = jnp.clip(jnp.floor(u), 0.0, n - 2.0)
    f = u - i0
    i = i0.astype(jnp.int32)
    ix, iy, iz = i[..., 0], i[..., 1], i[..., 2]
    fx, fy, fz = f[..., 0], f[..., 1], f[..., 2]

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
    c = jnp.clip(x, lo, hi)
    v = trilinear(values, lo, hi, c)
    d2 = jnp.sum((x - c) ** 2, axis=-1)
    outside = d2 > 0
    r = jnp.sqrt(jnp.where(outside, d2 + v * v, 1.0))
    return jnp.where(outside, r, v)


def grid_sdf(params: GridParams, x: jax.Array) -> jax.Array:
    return _outside_box_bound(params["sdf"], params["lo"], params["hi"], x)


def grid_bdf(params: GridParams, x: jax.Array) -> jax.Array:
    # Outside the box b ≥ Φ, so the SDF bound is safe there and the BDF grid is only read inside.
    lo, hi = params["lo"], params["hi"]
    inside = jnp.all((x >= lo) & (x <= hi), axis=-1)
    b = trilinear(params["bdf"], lo, hi, jnp.clip(x, lo, hi))
    return jnp.where(inside, b, grid_sdf(params, x))


_GRID_FIELDS: dict = {}


def grid_field(kind: str, bounds=None):
    """The `Field` of a grid (cached, so equal calls give the same static field)."""
    from dmf.fields import Field

    key = (kind, bounds)
    if key not in _GRID_FIELDS:
        _GRID_FIELDS[key] = Field(name=f"grid:{kind}", sdf=grid_sdf, bdf=grid_bdf if kind == "bdf" else None,
                                  bounds=bounds)
    return _GRID_FIELDS[key]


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


def sample_mesh_grids(exact, n: int, bounds=None, pad: float = 0.1, raw_bdf: bool = True) -> tuple[GridParams, dict]:
    """SDF (and raw BDF) samples at the n³ corners from a `dmf.exact.ExactMesh`; returns (grid, timings)."""
    if n < 4:
        raise DmfInputError(f"grid resolution must be at least 4, got {n}")
    lo, hi = cubic_bounds(exact.mesh, pad) if bounds is None else (np.asarray(bounds[0]), np.asarray(bounds[1]))
    pts = grid_points(n, lo, hi).reshape(-1, 3)
    t0 = time.perf_counter()
    sdf = exact.signed_distance(pts)[0]
    timings = {"sdf_s": time.perf_counter() - t0}
    grid = {"sdf": jnp.asarray(sdf.reshape(n, n, n), jnp.float32),
            "lo": jnp.asarray(lo, jnp.float32), "hi": jnp.asarray(hi, jnp.float32)}
    if raw_bdf:
        t0 = time.perf_counter()
        bdf = exact.backface_distance(pts)
        timings["raw_bdf_s"] = time.perf_counter() - t0
        grid["bdf"] = jnp.asarray(bdf.reshape(n, n, n), jnp.float32)
    return grid, timings


# ---- the conservative correction ---------------------------------------------------------------------

def _point_triangle_distance(p, a, b, c):
    """Distance from points p (P, 1, 3) to triangles a, b, c (1, F, 3): Ericson's closest-point regions."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = jnp.sum(ab * ap, -1), jnp.sum(ac * ap, -1)
    bp = p - b
    d3, d4 = jnp.sum(ab * bp, -1), jnp.sum(ac * bp, -1)
    cp = p - c
    d5, d6 = jnp.sum(ab * cp, -1), jnp.sum(ac * cp, -1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    tiny = 1e-30

    def safe_div(x, y):
        return x / jnp.where(jnp.abs(y) > tiny, y, 1.0)

    denom = safe_div(1.0, va + vb + vc)
    v_face, w_face = vb * denom, vc * denom
    closest = a + ab * v_face[..., None] + ac * w_face[..., None]
    # Edge BC.
    w_bc = safe_div(d4 - d3, (d4 - d3) + (d5 - d6))
    on_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
    closest = jnp.where(on_bc[..., None], b + (c - b) * w_bc[..., None], closest)
    # Edge AC.
    w_ac = safe_div(d2, d2 - d6)
    on_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    closest = jnp.where(on_ac[..., None], a + ac * w_ac[..., None], closest)
    # Edge AB.
    v_ab = safe_div(d1, d1 - d3)
    on_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    closest = jnp.where(on_ab[..., None], a + ab * v_ab[..., None], closest)
    # Vertices.
    closest = jnp.where(((d6 >= 0) & (d5 <= d6))[..., None], c, closest)
    closest = jnp.where(((d3 >= 0) & (d4 <= d3))[..., None], b, closest)
    closest = jnp.where(((d1 <= 0) & (d2 <= 0))[..., None], a, closest)
    return jnp.sqrt(jnp.sum((p - closest) ** 2, -1))


@jax.jit
def _relaxed_bdf_chunk(centres, a, b, c, normals, offsets, slack):
    """min over faces with n·c − n·q ≤ slack of dist(c, T), for a chunk of centres (P, 3)."""
    dist = _point_triangle_distance(centres[:, None, :], a[None], b[None], c[None])
    side = centres @ normals.T - offsets[None, :]
    return jnp.min(jnp.where(side <= slack[None, :], dist, jnp.inf), axis=1)


def relaxed_cell_bdf(mesh, centres: np.ndarray, half_size: np.ndarray, progress: bool = False) -> np.ndarray:
    """min_{T ∈ S_C} dist(c, T) for axis-aligned cells with centres (P, 3) and half edge lengths (3,).

    Brute force over faces in JAX (the hot path), chunked so P × F stays bounded."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    nrm = np.cross(b - a, c - a)
    length = np.linalg.norm(nrm, axis=1, keepdims=True)
    # A degenerate face gets a zero normal, which puts it in every S_C: conservative.
    nrm = np.where(length > 0, nrm / np.where(length > 0, length, 1.0), 0.0)
    offsets = np.sum(nrm * a, axis=1)
    scale = float(np.abs(v).max()) + 1.0
    slack = np.abs(nrm) @ np.asarray(half_size, np.float64) + 1e-5 * scale  # float32 margin
    # Float32 holds positions to ~1e-7·scale; shifting to the cell box centre keeps the products small.
    centre0 = v.mean(0)
    args = [jnp.asarray(x - centre0, jnp.float32) for x in (a, b, c)]
    normals = jnp.asarray(nrm, jnp.float32)
    off = jnp.asarray(offsets - nrm @ centre0, jnp.float32)
    sl = jnp.asarray(slack, jnp.float32)
    chunk = int(max(16, min(4096, 2 ** 21 // max(len(f), 1))))
    out = np.empty(len(centres), np.float64)
    pts = np.asarray(centres, np.float64) - centre0
    starts = range(0, len(pts), chunk)
    if progress:
        from tqdm import tqdm

        starts = tqdm(starts, desc="bdf correction", unit="chunk", leave=False)
    for s in starts:
        block = pts[s:s + chunk]
        pad = chunk - len(block)
        blk = np.concatenate([block, np.zeros((pad, 3))]) if pad else block
        out[s:s + len(block)] = np.asarray(_relaxed_bdf_chunk(jnp.asarray(blk, jnp.float32), *args, normals, off, sl))[:len(block)]
    return out


def _scatter_min_to_corners(cell_values: np.ndarray) -> np.ndarray:
    """For each corner, the min over its incident cells ((n−1)³ → n³); +inf where no cell contributes."""
    m = cell_values.shape[0] + 1
    out = np.full((m, m, m), np.inf)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                view = out[dx:dx + m - 1, dy:dy + m - 1, dz:dz + m - 1]
                np.minimum(view, cell_values, out=view)
    return out


def correct_bdf(exact, grid: GridParams, progress: bool = False) -> tuple[GridParams, dict]:
    """Replace grid["bdf"] by the conservative corrected BDF (module docstring); returns (grid, info)."""
    t0 = time.perf_counter()
    sdf = np.asarray(grid["sdf"], np.float64)
    n = sdf.shape[0]
    lo, hi = np.asarray(grid["lo"], np.float64), np.asarray(grid["hi"], np.float64)
    h = (hi - lo) / (n - 1)
    r_cell = 0.5 * float(np.linalg.norm(h))
    centres = grid_points(n - 1, lo + h / 2, hi - h / 2).reshape(-1, 3)
    phi_c = exact.signed_distance(centres)[0]
    tau = 3.0 * r_cell * (1 + 1e-3)
    outside = phi_c >= tau
    m_cell = np.full(len(centres), np.inf)
    t1 = time.perf_counter()
    if outside.any():
        relaxed = relaxed_cell_bdf(exact.mesh, centres[outside], h / 2, progress=progress)
        # b ≥ Φ ≥ Φ(c) − r_C as well; the max keeps the tighter of the two bounds.
        m_cell[outside] = np.maximum(relaxed, phi_c[outside]) - r_cell
    t2 = time.perf_counter()
    m_cell = m_cell.reshape(n - 1, n - 1, n - 1)
    band_cell = np.where(outside.reshape(m_cell.shape), np.inf, 0.0)
    touches_band = _scatter_min_to_corners(band_cell) == 0.0
    bound = _scatter_min_to_corners(m_cell)
    corrected = np.where(touches_band, np.minimum(sdf, bound), bound)
    out = dict(grid)
    out["bdf"] = jnp.asarray(corrected, jnp.float32)
    info = {"correction_s": time.perf_counter() - t0, "relaxed_bdf_s": t2 - t1, "cell_sdf_s": t1 - t0,
            "outside_cells": int(outside.sum()), "band_cells": int((~outside).sum()), "band_tau": tau,
            "cell_radius": r_cell}
    return out, info


def mesh_grids(exact, n: int, pad: float = 0.1, correct: bool = True, raw_bdf: bool = False,
               progress: bool = False) -> tuple[GridParams, dict]:
    """The SDF grid plus the corrected BDF grid (and optionally the raw one as 'bdf_raw')."""
    t0 = time.perf_counter()
    grid, info = sample_mesh_grids(exact, n, pad=pad, raw_bdf=raw_bdf)
    if raw_bdf:
        grid["bdf_raw"] = grid["bdf"]
    if correct:
        grid, cinfo = correct_bdf(exact, grid, progress=progress)
        info.update(cinfo)
    info["total_s"] = time.perf_counter() - t0
    return grid, info


def with_bdf(grid: GridParams, key: str) -> GridParams:
    """The grid with grid[key] (e.g. 'bdf_raw') as its 'bdf' (only the arrays the field reads)."""
    return {"sdf": grid["sdf"], "bdf": grid[key], "lo": grid["lo"], "hi": grid["hi"]}
