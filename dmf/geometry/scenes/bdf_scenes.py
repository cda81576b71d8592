"""The BDF paper's scenes: a lattice of spheres (exact), a gear pair and a noise terrain (conservative b).

The gears and the mountain are built from exact primitive triples by the CSG rules of `dmf.geometry.scenes.bounds`;
their constants (gear geometry, noise octaves and the bounds on the noise derivatives) live here.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from dmf.errors import DmfInputError
from dmf.geometry.scenes.bounds import (
    INF,
    Bound,
    as_points,
    bdf_from,
    box_bound,
    complement_bound,
    disc_bound,
    extrude_bound,
    hypot,
    intersect_bound,
    norm,
    relu,
    tangent_bdf,
    union_bound,
)
from dmf.geometry.scenes.primitives import Scene, check_positive


def spheres_lattice(radius: float = 0.35, cells: int = 2, name: str = "spheres") -> Scene:
    """The (2·cells)³ spheres of `radius` centred at (i+½, j+½, k+½), i, j, k ∈ {−cells, …, cells−1}.

    Inside [−cells, cells]³ this is the lattice ‖mod(p, 1) − ½‖ − R. Outside it is the distance to the nearest
    real sphere: squared distance is separable, so the nearest centre is the per-axis nearest, i.e. the cell
    index clamped to −cells..cells−1. The spheres are disjoint (R < ½), so every field is exact:
    - b: min over spheres of the tangent length, which is monotone in the centre distance → the nearest sphere.
    - M⁻ = R (the centres). M⁺: the exterior medial axis of equal disjoint balls is the Voronoi diagram of the
      centres, here the box cell [c − ½, c + ½] (open on the sides with no neighbour); the spoke c + t·u leaves
      it at t = min over bounded sides of ½ / |u_i|, so M⁺ = t − R, ∞ when it leaves on an open side.
    """
    R = float(radius)
    n = int(cells)
    check_positive(radius=R, cells=float(n))
    if not R < 0.5:
        raise DmfInputError(f"spheres_lattice needs radius < 0.5 so the spheres are disjoint, got {R}")
    lo_c, hi_c = -n + 0.5, n - 0.5

    def nearest(x):
        x = as_points(x)
        c = jnp.clip(jnp.floor(x), float(-n), float(n - 1)) + 0.5
        w = x - c
        return c, w, norm(w)

    def sdf(x):
        return nearest(x)[2] - R

    def bdf(x):
        d = nearest(x)[2]
        return tangent_bdf(d, R)

    def medial(x):
        c, w, d = nearest(x)
        u = w / d[..., None]
        bounded = jnp.where(u > 0, c < hi_c, c > lo_c) & (u != 0)
        t_axis = jnp.where(bounded, 0.5 / jnp.where(bounded, jnp.abs(u), 1.0), INF)
        outer = jnp.min(t_axis, axis=-1) - R
        return jnp.where(d < R, jnp.full_like(d, R), outer)

    e = n - 0.5 + R
    return Scene(name, sdf, bdf, True, medial, ((-e, -e, -e), (e, e, e)))


# Gear pair: spur gears of module 0.16 with 12 and 8 teeth, meshing along x (pitch radii 0.96 and 0.64).
_GEAR_MODULE = 0.16
_GEAR_HALF_THICKNESS = 0.2
# (centre x, teeth, pitch radius, axle radius, phase): phase puts a gap of the big gear and a tooth of the
# small one on the line of centres, so the teeth interleave with clearance.
_GEARS = (
    (-0.64, 12, 0.96, 0.25, math.pi / 12),
    (0.96, 8, 0.64, 0.15, 0.0),
)


def _union_disjoint_many(parts: Bound) -> Bound:
    """Union over the last axis of parts that do not overlap each other (the teeth): the union rule with
    d(p, ∪_{j≠k} X_j ᶜ) ≥ max_{j≠k} relu(−phi_j), the largest over the others taken by a top-two trick."""
    phi = jnp.min(parts.phi, axis=-1)
    if parts.ub is None:
        return Bound(phi, None, None)
    out = relu(-parts.phi)
    first = jnp.argmax(out, axis=-1)
    top1 = jnp.max(out, axis=-1, keepdims=True)
    is_first = jax.lax.broadcasted_iota(jnp.int32, out.shape, out.ndim - 1) == first[..., None].astype(jnp.int32)
    top2 = jnp.max(jnp.where(is_first, 0.0, out), axis=-1, keepdims=True)
    others = jnp.where(is_first, top2, top1)
    ub = jnp.min(jnp.maximum(parts.ub, others), axis=-1)
    uf = jnp.min(jnp.maximum(parts.uf, others), axis=-1)
    return Bound(phi, jnp.maximum(ub, jnp.abs(phi)), jnp.maximum(uf, jnp.abs(phi)))


def _gear_profile(
    p2: jax.Array, cx: float, teeth: int, pitch_r: float, axle_r: float, phase: float, full: bool
) -> Bound:
    m = _GEAR_MODULE
    root_r, tip_r = pitch_r - 1.25 * m, pitch_r + m
    q = jnp.stack([p2[..., 0] - cx, p2[..., 1]], axis=-1)
    # Each tooth is a box in its own rotated frame, starting a little inside the root disc so that they overlap.
    # All teeth are evaluated (a min over them), not folded by polar repetition: the folded angle gives the
    # distance to the own sector's tooth only, an upper bound where a neighbour is closer, unsafe for tracing.
    radial_lo = root_r - 0.3 * m
    half = jnp.asarray(((tip_r - radial_lo) / 2, 0.5 * m), dtype=jnp.float32)
    mid = (tip_r + radial_lo) / 2
    theta = phase + 2 * np.pi * np.arange(teeth) / teeth
    cs, sn = jnp.asarray(np.cos(theta), jnp.float32), jnp.asarray(np.sin(theta), jnp.float32)
    qx, qy = q[..., 0:1], q[..., 1:2]
    cs, sn = (jnp.broadcast_to(c, qx.shape[:-1] + (teeth,)) for c in (cs, sn))
    u = qx * cs + qy * sn - mid
    v = qy * cs - qx * sn
    teeth_bound = _union_disjoint_many(box_bound(jnp.stack([u, v], axis=-1), half, full))
    profile = union_bound(disc_bound(q, (0.0, 0.0), root_r, full), teeth_bound)
    return intersect_bound(profile, complement_bound(disc_bound(q, (0.0, 0.0), axle_r, full)))


def _gears_bound(x: jax.Array, full: bool = True) -> Bound:
    x = as_points(x)
    p2, z = x[..., :2], x[..., 2]
    h = _GEAR_HALF_THICKNESS
    acc = None
    for gear in _GEARS:
        g = extrude_bound(_gear_profile(p2, *gear, full=full), z, -h, h)
        acc = g if acc is None else union_bound(acc, g)
    return acc


def gears(name: str = "gears") -> Scene:
    """Two meshing spur gears (12 and 8 box-shaped teeth by rotation, axle holes), extruded to |z| ≤ 0.2.

    sdf: built by min/max CSG of exact 2D disc and box distances, then the exact extrusion formula. Min/max of
    distances is exact outside a union and inside an intersection and a lower bound in magnitude elsewhere, so
    Φ is a 1-Lipschitz lower bound |Φ| ≤ dist with the true sign (exact over most of space), safe for tracing.
    b: conservative, by the CSG rules of `dmf.geometry.scenes.bounds` over exact primitive triples; the extrusion rule is
    exact, so the loss is only at the unions (tooth/disc overlaps) and the axle subtraction.
    """

    def sdf(x):
        return _gears_bound(x, full=False).phi

    def bdf(x):
        t = _gears_bound(x)
        return bdf_from(t.phi, t.ub)

    lo_x = min(cx - (pr + _GEAR_MODULE) for cx, _, pr, _, _ in _GEARS)
    hi_x = max(cx + (pr + _GEAR_MODULE) for cx, _, pr, _, _ in _GEARS)
    hi_y = max(pr + _GEAR_MODULE for _, _, pr, _, _ in _GEARS)
    h = _GEAR_HALF_THICKNESS
    return Scene(name, sdf, bdf, False, None, ((lo_x, -hi_y, -h), (hi_x, hi_y, h)), sdf_exact=False)


# Mountain: H(x, y) = 0.3 · Σ_i 0.5^i · n(f0 · 2^i · (x, y) + offset_i), n a quintic value noise in [−1, 1].
_MOUNTAIN_SCALE = 0.3
_MOUNTAIN_BASE_FREQ = 0.5
_MOUNTAIN_OCTAVES = 4
_MOUNTAIN_SEED = 1234
_MOUNTAIN_HALF_WIDTH = 2.0
_MOUNTAIN_FLOOR = -0.8
_MOUNTAIN_OFFSETS = ((0.0, 0.0), (17.3, 5.1), (-9.7, 31.9), (41.2, -23.6), (-3.3, -57.8), (12.9, 77.4))

# Bounds for quintic value noise with lattice values in [−1, 1], fade f(t) = 6t⁵ − 15t⁴ + 10t³:
# max f' = 15/8, max |f''| = 10/√3 (at t = (3 − √3)/6). Each gradient component is f'·(a convex mix of lattice
# differences, each ≤ 2), so ‖∇n‖ ≤ √2·2·15/8. Hessian: |n_xx|, |n_yy| ≤ 2·10/√3 and |n_xy| ≤ 4·(15/8)²; the
# spectral norm is at most the largest absolute row sum.
_NOISE_GRAD_BOUND = math.sqrt(2.0) * 2.0 * 15.0 / 8.0
_NOISE_HESS_BOUND = 2.0 * 10.0 / math.sqrt(3.0) + 4.0 * (15.0 / 8.0) ** 2


def _octaves() -> tuple[tuple[float, float, tuple[float, float]], ...]:
    return tuple(
        (_MOUNTAIN_SCALE * 0.5**i, _MOUNTAIN_BASE_FREQ * 2.0**i, _MOUNTAIN_OFFSETS[i]) for i in range(_MOUNTAIN_OCTAVES)
    )


def octave_bounds() -> tuple[tuple[float, float, float], ...]:
    """(A_i, G_i, K_i): bounds on |H_i|, ‖∇H_i‖ and ‖Hess H_i‖ per octave."""
    return tuple((a, a * f * _NOISE_GRAD_BOUND, a * f * f * _NOISE_HESS_BOUND) for a, f, _ in _octaves())


def _lattice_value(ix: jax.Array, iy: jax.Array, seed: int) -> jax.Array:
    """Hash of integer lattice coordinates to [−1, 1): a fixed-seed, pure-jnp integer hash."""
    hx = jax.lax.bitcast_convert_type(ix, jnp.uint32)
    hy = jax.lax.bitcast_convert_type(iy, jnp.uint32)
    h = hx * jnp.uint32(0x8DA6B343) + hy * jnp.uint32(0xD8163841) + jnp.uint32(seed)
    h = (h ^ (h >> jnp.uint32(13))) * jnp.uint32(0x5BD1E995)
    h = h ^ (h >> jnp.uint32(15))
    h = (h ^ (h >> jnp.uint32(16))) * jnp.uint32(0x27D4EB2D)
    h = h ^ (h >> jnp.uint32(15))
    return (h >> jnp.uint32(8)).astype(jnp.float32) * jnp.float32(2.0 / 16777216.0) - 1.0


def _value_noise(x: jax.Array, y: jax.Array, seed: int) -> jax.Array:
    fx, fy = jnp.floor(x), jnp.floor(y)
    tx, ty = x - fx, y - fy
    ix, iy = fx.astype(jnp.int32), fy.astype(jnp.int32)
    one = jnp.int32(1)
    v00 = _lattice_value(ix, iy, seed)
    v10 = _lattice_value(ix + one, iy, seed)
    v01 = _lattice_value(ix, iy + one, seed)
    v11 = _lattice_value(ix + one, iy + one, seed)
    sx = tx * tx * tx * (tx * (tx * 6.0 - 15.0) + 10.0)
    sy = ty * ty * ty * (ty * (ty * 6.0 - 15.0) + 10.0)
    return (v00 * (1 - sx) + v10 * sx) * (1 - sy) + (v01 * (1 - sx) + v11 * sx) * sy


def mountain_height(xy: jax.Array) -> jax.Array:
    """The terrain height H(x, y) of the `mountain` scene, for (..., 2) points."""
    xy = jnp.asarray(xy, dtype=jnp.float32)
    total = jnp.zeros(xy.shape[:-1], dtype=jnp.float32)
    for i, (a, f, (ox, oy)) in enumerate(_octaves()):
        total = total + a * _value_noise(xy[..., 0] * f + ox, xy[..., 1] * f + oy, _MOUNTAIN_SEED + 7919 * i)
    return total


def _height_excess_bound(delta: jax.Array) -> jax.Array:
    """E(Δ) ≥ H(q) + ∇H(q)·(p − q) − H(p) for all q at horizontal distance Δ from p (per octave: the Taylor
    remainder ½KΔ², twice the Lipschitz step 2GΔ, or the range 2A plus the gradient term GΔ)."""
    total = jnp.zeros_like(delta)
    for A, G, K in octave_bounds():
        total = total + jnp.minimum(jnp.minimum(0.5 * K * delta * delta, 2.0 * G * delta), 2.0 * A + G * delta)
    return total


# The bracket's lower end is kept, so any count is conservative. Six steps traced bdf_table's Mountain view in
# fewer iterations than 24 (a shorter b overshoots less deep into the terrain, where the step back is the
# Lipschitz-scaled Φ), at a quarter of the bisection's cost (BUILD_NOTES).
_BISECTION_STEPS = 6


def _heightfield_bound(x: jax.Array, full: bool = True) -> Bound:
    """Triple for the solid z ≤ H(x, y).

    phi = (z − H)/sqrt(1 + G²), G = Σ G_i the Lipschitz bound of H: the surface stays outside the cone of slope
    G around the vertical through p, so phi is a lower bound on the distance.

    ub above the terrain (h = z − H(p_xy) > 0). The normal at q is ∝ (−∇H(q), 1), so q is backfacing from p iff
    p lies on or below the tangent plane at q: p_z ≤ H(q) + ∇H(q)·(p_xy − q_xy), i.e. E(Δ) ≥ h with Δ the
    horizontal distance ‖p_xy − q_xy‖ (see `_height_excess_bound`). E is increasing with E(0) = 0, so every
    backfacing q has Δ ≥ Δ* = E⁻¹(h) (found by bisection, returning the lower end). Also the vertical gap is at
    least h − GΔ, so ‖q − p‖ ≥ f(Δ) = sqrt(Δ² + relu(h − GΔ)²), whose minimum over Δ ≥ Δ* is f(max(Δ*, Δ₀)),
    Δ₀ = hG/(1 + G²) the unconstrained minimiser (f(Δ₀) = h/sqrt(1 + G²) = phi). Near the terrain Δ* ~ sqrt(2h/K)
    while phi ~ h/G: this is the gain of the BDF on the mountain.
    uf: the fallback |phi| (only the complement would need it).
    """
    bounds = octave_bounds()
    G = sum(g for _, g, _ in bounds)
    lip = math.sqrt(1.0 + G * G)
    h = x[..., 2] - mountain_height(x[..., :2])
    phi = h / lip
    if not full:
        return Bound(phi, None, None)

    hp = relu(h)
    lo = jnp.zeros_like(hp)
    # E(Δ) ≥ G·Δ once Δ ≥ 2G_i/K_i for every octave, so E(hi) ≥ h at this upper end.
    hi = hp / G + max(2.0 * g / k for _, g, k in bounds)

    def halve(_, lo_hi):
        lo, hi = lo_hi
        mid = 0.5 * (lo + hi)
        below = _height_excess_bound(mid) < hp
        return jnp.where(below, mid, lo), jnp.where(below, hi, mid)

    delta_star, _ = jax.lax.fori_loop(0, _BISECTION_STEPS, halve, (lo, hi))
    delta = jnp.maximum(delta_star, hp * (G / (1.0 + G * G)))
    ub_above = hypot(delta, relu(hp - G * delta))
    ub = jnp.where(h > 0, jnp.maximum(ub_above, phi), -phi)
    return Bound(phi, ub, jnp.abs(phi))


def _mountain_bound(x: jax.Array, full: bool = True) -> Bound:
    x = as_points(x)
    w = _MOUNTAIN_HALF_WIDTH
    # The container is the square column |x|, |y| ≤ w over z ≥ floor, open at the top so that no lid face
    # (which would be backfacing from everywhere inside) caps the bound above the terrain.
    column = extrude_bound(
        box_bound(x[..., :2], jnp.asarray((w, w), dtype=jnp.float32), full), x[..., 2], _MOUNTAIN_FLOOR, INF
    )
    return intersect_bound(_heightfield_bound(x, full), column)


def mountain(name: str = "mountain") -> Scene:
    """Value-noise fbm terrain (4 octaves, fixed seed) scaled by 0.3, cut to |x|, |y| ≤ 2 over z ≥ −0.8.

    sdf: the heightfield term is divided by its Lipschitz bound and intersected by max with the exact column
    distance: a lower bound |Φ| ≤ dist with the true sign (not 1-Lipschitz-exact; ‖∇Φ‖ < 1 on the terrain).
    b: conservative (see `_heightfield_bound` and the intersection rule).
    """

    def sdf(x):
        return _mountain_bound(x, full=False).phi

    def bdf(x):
        t = _mountain_bound(x)
        return bdf_from(t.phi, t.ub)

    w = _MOUNTAIN_HALF_WIDTH
    top = sum(a for a, _, _ in _octaves())
    return Scene(name, sdf, bdf, False, None, ((-w, -w, _MOUNTAIN_FLOOR), (w, w, top)), sdf_exact=False)
