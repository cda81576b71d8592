"""Small numerics shared by the scene fields, and the bound triples with their CSG rules.

How the conservative bounds are built (the CSG scenes `gears` and `mountain`). Each primitive gives, at p,
    phi: its signed distance (or lower bound),
    ub:  a lower bound on the unsigned distance from p to its backfacing set,
    uf:  a lower bound on the unsigned distance from p to its front-facing set,
both ≥ |phi| (each set lies on the surface). Inside a solid the closest surface point is backfacing, so ub = |Φ|
there. Then, writing d(p, X) ≥ relu(Φ_X) and d(p, Xᶜ) ≥ relu(−Φ_X):
- complement: bf(Xᶜ) = ff(X) (the normal flips), so (phi, ub, uf) → (−phi, uf, ub).
- union: a point q of ∂(A∪B) lies on ∂A outside int B (normal n_A) or on ∂B outside int A, so
  bf(A∪B) ⊆ (bf(A) ∩ cl Bᶜ) ∪ (bf(B) ∩ cl Aᶜ) and ub_{A∪B} ≥ min(max(ub_A, d(p, Bᶜ)), max(ub_B, d(p, Aᶜ))).
  Outside both, that is min(ub_A, ub_B); it is exact when A and B are disjoint.
- intersection: likewise bf(A∩B) ⊆ (bf(A) ∩ B) ∪ (bf(B) ∩ A), so
  ub_{A∩B} ≥ min(max(ub_A, d(p, B)), max(ub_B, d(p, A))) — tighter than the bare min(ub_A, ub_B).
- extrusion P × [lo, hi] (a product): bf = (bf(P) × I) ∪ (P × bf(I)) and the distance to a product of sets is
  the hypot of the distances, so ub ≥ min(hypot(ub_P, d(z, I)), hypot(d(p_xy, P), ub_I)): exact for exact parts.
The same rules hold for uf. Finally b = where(Φ < 0, Φ, max(Φ, ub)) (`bdf_from`).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dmf.errors import DmfInputError

INF = float("inf")
# Squared norms below this are treated as zero. It keeps sqrt differentiable at the origin (gradient 0, not NaN)
# and is far below float32 resolution of any distance that matters here.
_TINY = 1e-30


# ----------------------------------------------------------------------------------------------------------------
# small numerics


def as_points(x) -> jax.Array:
    x = jnp.asarray(x, dtype=jnp.float32)
    if x.ndim < 1 or x.shape[-1] != 3:
        raise DmfInputError(f"scene fields take points of shape (..., 3), got shape {tuple(x.shape)}")
    return x


def norm(v: jax.Array) -> jax.Array:
    return jnp.sqrt(jnp.maximum(jnp.sum(v * v, axis=-1), _TINY))


def hypot(a: jax.Array, b: jax.Array) -> jax.Array:
    return jnp.sqrt(jnp.maximum(a * a + b * b, _TINY))


def safe_sqrt(s: jax.Array) -> jax.Array:
    return jnp.sqrt(jnp.maximum(s, _TINY))


def relu(a: jax.Array) -> jax.Array:
    return jnp.maximum(a, 0.0)


def inf_like(a: jax.Array) -> jax.Array:
    return jnp.full_like(a, INF)


def tangent_bdf(d: jax.Array, radius) -> jax.Array:
    """b of a solid swept by balls of one radius, from the distance d to the nearest centre: the tangent length
    sqrt(d² − r²) outside (docs/derivations.md D7), and Φ = d − r inside. Shared by sphere, torus, capsule and
    the sphere lattice."""
    return jnp.where(d > radius, safe_sqrt(d * d - radius * radius), d - radius)


def bdf_from(phi: jax.Array, ub: jax.Array) -> jax.Array:
    return jnp.where(phi < 0, phi, jnp.maximum(phi, ub))


# ----------------------------------------------------------------------------------------------------------------
# bound triples and CSG rules (see the module docstring for the proofs)


class Bound(NamedTuple):
    phi: jax.Array
    ub: jax.Array
    uf: jax.Array


# A triple built with full=False carries only phi (ub = uf = None): the sdf then costs no bound arithmetic, which
# keeps compile times of sdf and its gradient small.


def complement_bound(a: Bound) -> Bound:
    return Bound(-a.phi, a.uf, a.ub)


def union_bound(a: Bound, b: Bound) -> Bound:
    phi = jnp.minimum(a.phi, b.phi)
    if a.ub is None or b.ub is None:
        return Bound(phi, None, None)
    out_a, out_b = relu(-a.phi), relu(-b.phi)
    ub = jnp.minimum(jnp.maximum(a.ub, out_b), jnp.maximum(b.ub, out_a))
    uf = jnp.minimum(jnp.maximum(a.uf, out_b), jnp.maximum(b.uf, out_a))
    return Bound(phi, jnp.maximum(ub, jnp.abs(phi)), jnp.maximum(uf, jnp.abs(phi)))


def intersect_bound(a: Bound, b: Bound) -> Bound:
    phi = jnp.maximum(a.phi, b.phi)
    if a.ub is None or b.ub is None:
        return Bound(phi, None, None)
    in_a, in_b = relu(a.phi), relu(b.phi)
    ub = jnp.minimum(jnp.maximum(a.ub, in_b), jnp.maximum(b.ub, in_a))
    uf = jnp.minimum(jnp.maximum(a.uf, in_b), jnp.maximum(b.uf, in_a))
    return Bound(phi, jnp.maximum(ub, jnp.abs(phi)), jnp.maximum(uf, jnp.abs(phi)))


def extrude_bound(profile: Bound, z: jax.Array, lo: float, hi: float) -> Bound:
    """Product of a 2D profile (already evaluated at p_xy) with the interval [lo, hi] in z (hi may be inf)."""
    interval = interval_bound(z, lo, hi)
    phi = jnp.minimum(jnp.maximum(profile.phi, interval.phi), 0.0) + hypot(relu(profile.phi), relu(interval.phi))
    if profile.ub is None:
        return Bound(phi, None, None)
    ub = jnp.minimum(hypot(profile.ub, relu(interval.phi)), hypot(relu(profile.phi), interval.ub))
    uf = jnp.minimum(hypot(profile.uf, relu(interval.phi)), hypot(relu(profile.phi), interval.uf))
    return Bound(phi, jnp.maximum(ub, jnp.abs(phi)), jnp.maximum(uf, jnp.abs(phi)))


def interval_bound(z: jax.Array, lo: float, hi: float) -> Bound:
    # The end hi has normal +1: backfacing iff z ≤ hi; the end lo has normal −1: backfacing iff z ≥ lo.
    phi = jnp.maximum(lo - z, z - hi)
    d_hi, d_lo = jnp.abs(hi - z), jnp.abs(z - lo)
    inf = inf_like(z)
    ub = jnp.minimum(jnp.where(z <= hi, d_hi, inf), jnp.where(z >= lo, d_lo, inf))
    uf = jnp.minimum(jnp.where(z > hi, d_hi, inf), jnp.where(z < lo, d_lo, inf))
    return Bound(phi, ub, uf)


def box_bound(p: jax.Array, half: jax.Array, full: bool = True) -> Bound:
    """Exact triple for an axis-aligned box |p_i| ≤ half_i centred at 0, in any dimension (last axis).

    The face s·x_i = h_i has normal s·e_i, so it is backfacing from p iff s·p_i ≤ h_i (p on its inner side) and
    front-facing otherwise; every point of a flat face shares that status, so the distance to the set is the
    distance to the face rectangle: sqrt((s·p_i − h_i)² + Σ_{j≠i} relu(|p_j| − h_j)²).
    """
    half = jnp.broadcast_to(half, p.shape)
    a = jnp.abs(p) - half
    excess = relu(a)
    e2 = jnp.sum(excess * excess, axis=-1, keepdims=True)
    phi = safe_sqrt(e2[..., 0]) + jnp.minimum(jnp.max(a, axis=-1), 0.0)
    if not full:
        return Bound(phi, None, None)
    others = jnp.maximum(e2 - excess * excess, 0.0)
    inf = inf_like(p)
    ub = jnp.full_like(phi, INF)
    uf = jnp.full_like(phi, INF)
    for s in (1.0, -1.0):
        gap = s * p - half  # ≤ 0 on the inner side of the face s·x_i = h_i
        dist = safe_sqrt(gap * gap + others)
        ub = jnp.minimum(ub, jnp.min(jnp.where(gap <= 0, dist, inf), axis=-1))
        uf = jnp.minimum(uf, jnp.min(jnp.where(gap > 0, dist, inf), axis=-1))
    return Bound(phi, jnp.maximum(ub, jnp.abs(phi)), uf)


def disc_bound(p2: jax.Array, center: tuple[float, float], radius: float, full: bool = True) -> Bound:
    """Exact triple for a disc (a circular cylinder when extruded): the tangent length outside."""
    c = jnp.broadcast_to(jnp.asarray(center, dtype=jnp.float32), p2.shape)
    d = norm(p2 - c)
    phi = d - radius
    if not full:
        return Bound(phi, None, None)
    outside = phi > 0
    ub = jnp.where(outside, safe_sqrt(d * d - radius * radius), -phi)
    # Convex: from inside, every boundary point is backfacing, so the front-facing set is empty.
    uf = jnp.where(outside, phi, inf_like(phi))
    return Bound(phi, jnp.maximum(ub, jnp.abs(phi)), uf)
