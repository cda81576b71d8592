"""Analytic scenes: signed distance, backface distance and medial fields in closed form.

Every field takes points of shape (..., 3) and returns (...) float32; all are pure jnp, so jit, vmap and grad
apply. A `Scene` is a frozen, hashable dataclass (its fields are python floats, tuples and functions), so it can
be a static argument under jit. `get_scene(name)` returns the same object every time, so jit caches hit.

Conventions (ALGORITHMS.md §0, §1, §3):
- Φ < 0 inside. Where Φ is not an exact distance it is a lower bound in magnitude with the true sign
  (|Φ| ≤ distance to the surface), so a sphere-tracing step of |Φ| never crosses the surface.
- b is the backface distance: b = Φ inside, and outside b(p) = min over backfacing q (⟨n(q), q − p⟩ ≥ 0) of ‖q − p‖.
  A scene with `bdf_exact=False` returns a *conservative* b: Φ ≤ b ≤ b_true outside, b = Φ inside.
- M is the medial field: M⁻ inside, M⁺ outside, `inf` where the spoke never meets the medial axis.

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
The same rules hold for uf. Finally b = where(Φ < 0, Φ, max(Φ, ub)).
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from dmf.errors import DmfInputError

__all__ = [
    "Scene",
    "sphere",
    "box",
    "torus",
    "capsule",
    "spheres_lattice",
    "gears",
    "mountain",
    "union",
    "transform",
    "sdf_and_grad",
    "SCENES",
    "get_scene",
]

Field = Callable[[jax.Array], jax.Array]
Bounds3 = tuple[tuple[float, float, float], tuple[float, float, float]]

_INF = float("inf")
# Squared norms below this are treated as zero. It keeps sqrt differentiable at the origin (gradient 0, not NaN)
# and is far below float32 resolution of any distance that matters here.
_TINY = 1e-30


@dataclasses.dataclass(frozen=True)
class Scene:
    """An analytic solid. Fields map (..., 3) float32 points to (...) float32 values."""

    name: str
    sdf: Field
    bdf: Field
    bdf_exact: bool
    medial: Optional[Field]
    bounds: Bounds3
    sdf_exact: bool = True

    def __post_init__(self):
        # Jitted fields: eager calls compile once per input shape instead of dispatching hundreds of small ops
        # (gears, mountain); under an outer jit, vmap or grad they inline as usual.
        for field in ("sdf", "bdf", "medial"):
            fn = getattr(self, field)
            if fn is not None and not hasattr(fn, "lower"):
                object.__setattr__(self, field, jax.jit(fn))


# ----------------------------------------------------------------------------------------------------------------
# small numerics


def _points(x) -> jax.Array:
    x = jnp.asarray(x, dtype=jnp.float32)
    if x.ndim < 1 or x.shape[-1] != 3:
        raise DmfInputError(f"scene fields take points of shape (..., 3), got shape {tuple(x.shape)}")
    return x


def _norm(v: jax.Array) -> jax.Array:
    return jnp.sqrt(jnp.maximum(jnp.sum(v * v, axis=-1), _TINY))


def _hypot(a: jax.Array, b: jax.Array) -> jax.Array:
    return jnp.sqrt(jnp.maximum(a * a + b * b, _TINY))


def _safe_sqrt(s: jax.Array) -> jax.Array:
    return jnp.sqrt(jnp.maximum(s, _TINY))


def _relu(a: jax.Array) -> jax.Array:
    return jnp.maximum(a, 0.0)


def _inf_like(a: jax.Array) -> jax.Array:
    return jnp.full_like(a, _INF)


def _bdf_from(phi: jax.Array, ub: jax.Array) -> jax.Array:
    return jnp.where(phi < 0, phi, jnp.maximum(phi, ub))


# ----------------------------------------------------------------------------------------------------------------
# bound triples and CSG rules (see the module docstring for the proofs)


class _Bound(NamedTuple):
    phi: jax.Array
    ub: jax.Array
    uf: jax.Array


# A triple built with full=False carries only phi (ub = uf = None): the sdf then costs no bound arithmetic, which
# keeps compile times of sdf and its gradient small.


def _complement(a: _Bound) -> _Bound:
    return _Bound(-a.phi, a.uf, a.ub)


def _union(a: _Bound, b: _Bound) -> _Bound:
    phi = jnp.minimum(a.phi, b.phi)
    if a.ub is None or b.ub is None:
        return _Bound(phi, None, None)
    out_a, out_b = _relu(-a.phi), _relu(-b.phi)
    ub = jnp.minimum(jnp.maximum(a.ub, out_b), jnp.maximum(b.ub, out_a))
    uf = jnp.minimum(jnp.maximum(a.uf, out_b), jnp.maximum(b.uf, out_a))
    return _Bound(phi, jnp.maximum(ub, jnp.abs(phi)), jnp.maximum(uf, jnp.abs(phi)))


def _intersect(a: _Bound, b: _Bound) -> _Bound:
    phi = jnp.maximum(a.phi, b.phi)
    if a.ub is None or b.ub is None:
        return _Bound(phi, None, None)
    in_a, in_b = _relu(a.phi), _relu(b.phi)
    ub = jnp.minimum(jnp.maximum(a.ub, in_b), jnp.maximum(b.ub, in_a))
    uf = jnp.minimum(jnp.maximum(a.uf, in_b), jnp.maximum(b.uf, in_a))
    return _Bound(phi, jnp.maximum(ub, jnp.abs(phi)), jnp.maximum(uf, jnp.abs(phi)))


def _extrude(profile: _Bound, z: jax.Array, lo: float, hi: float) -> _Bound:
    """Product of a 2D profile (already evaluated at p_xy) with the interval [lo, hi] in z (hi may be inf)."""
    interval = _interval_bound(z, lo, hi)
    phi = jnp.minimum(jnp.maximum(profile.phi, interval.phi), 0.0) + _hypot(_relu(profile.phi), _relu(interval.phi))
    if profile.ub is None:
        return _Bound(phi, None, None)
    ub = jnp.minimum(
        _hypot(profile.ub, _relu(interval.phi)), _hypot(_relu(profile.phi), interval.ub)
    )
    uf = jnp.minimum(
        _hypot(profile.uf, _relu(interval.phi)), _hypot(_relu(profile.phi), interval.uf)
    )
    return _Bound(phi, jnp.maximum(ub, jnp.abs(phi)), jnp.maximum(uf, jnp.abs(phi)))


def _interval_bound(z: jax.Array, lo: float, hi: float) -> _Bound:
    # The end hi has normal +1: backfacing iff z ≤ hi; the end lo has normal −1: backfacing iff z ≥ lo.
    phi = jnp.maximum(lo - z, z - hi)
    d_hi, d_lo = jnp.abs(hi - z), jnp.abs(z - lo)
    inf = _inf_like(z)
    ub = jnp.minimum(jnp.where(z <= hi, d_hi, inf), jnp.where(z >= lo, d_lo, inf))
    uf = jnp.minimum(jnp.where(z > hi, d_hi, inf), jnp.where(z < lo, d_lo, inf))
    return _Bound(phi, ub, uf)


def _box_bound(p: jax.Array, half: jax.Array, full: bool = True) -> _Bound:
    """Exact triple for an axis-aligned box |p_i| ≤ half_i centred at 0, in any dimension (last axis).

    The face s·x_i = h_i has normal s·e_i, so it is backfacing from p iff s·p_i ≤ h_i (p on its inner side) and
    front-facing otherwise; every point of a flat face shares that status, so the distance to the set is the
    distance to the face rectangle: sqrt((s·p_i − h_i)² + Σ_{j≠i} relu(|p_j| − h_j)²).
    """
    half = jnp.broadcast_to(half, p.shape)
    a = jnp.abs(p) - half
    excess = _relu(a)
    e2 = jnp.sum(excess * excess, axis=-1, keepdims=True)
    phi = _safe_sqrt(e2[..., 0]) + jnp.minimum(jnp.max(a, axis=-1), 0.0)
    if not full:
        return _Bound(phi, None, None)
    others = jnp.maximum(e2 - excess * excess, 0.0)
    inf = _inf_like(p)
    ub = jnp.full_like(phi, _INF)
    uf = jnp.full_like(phi, _INF)
    for s in (1.0, -1.0):
        gap = s * p - half  # ≤ 0 on the inner side of the face s·x_i = h_i
        dist = _safe_sqrt(gap * gap + others)
        ub = jnp.minimum(ub, jnp.min(jnp.where(gap <= 0, dist, inf), axis=-1))
        uf = jnp.minimum(uf, jnp.min(jnp.where(gap > 0, dist, inf), axis=-1))
    return _Bound(phi, jnp.maximum(ub, jnp.abs(phi)), uf)


def _disc_bound(p2: jax.Array, center: tuple[float, float], radius: float, full: bool = True) -> _Bound:
    """Exact triple for a disc (a circular cylinder when extruded): the tangent length outside."""
    c = jnp.broadcast_to(jnp.asarray(center, dtype=jnp.float32), p2.shape)
    d = _norm(p2 - c)
    phi = d - radius
    if not full:
        return _Bound(phi, None, None)
    outside = phi > 0
    ub = jnp.where(outside, _safe_sqrt(d * d - radius * radius), -phi)
    # Convex: from inside, every boundary point is backfacing, so the front-facing set is empty.
    uf = jnp.where(outside, phi, _inf_like(phi))
    return _Bound(phi, jnp.maximum(ub, jnp.abs(phi)), uf)


# ----------------------------------------------------------------------------------------------------------------
# primitives


def _check_positive(**values: float) -> None:
    for key, value in values.items():
        if not (math.isfinite(value) and value > 0):
            raise DmfInputError(f"{key} must be a positive finite number, got {value!r}")


def sphere(radius: float = 1.0, name: str = "sphere") -> Scene:
    """Sphere of `radius` at the origin. All fields exact: b is the tangent length, M⁻ = R, M⁺ = ∞."""
    radius = float(radius)
    _check_positive(radius=radius)

    def sdf(x):
        return _norm(_points(x)) - radius

    def bdf(x):
        d = _norm(_points(x))
        return jnp.where(d > radius, _safe_sqrt(d * d - radius * radius), d - radius)

    def medial(x):
        phi = sdf(x)
        return jnp.where(phi < 0, jnp.full_like(phi, radius), _inf_like(phi))

    r = radius
    return Scene(name, sdf, bdf, True, medial, ((-r, -r, -r), (r, r, r)))


def box(half_extents=(0.5, 0.5, 0.5), name: str = "box") -> Scene:
    """Axis-aligned box |x_i| ≤ h_i. sdf and b exact (per-face test); no closed-form medial field here."""
    half = tuple(float(h) for h in np.broadcast_to(np.asarray(half_extents, dtype=np.float64), (3,)))
    _check_positive(**{f"half_extents[{i}]": h for i, h in enumerate(half)})

    def bound(x):
        return _box_bound(_points(x), jnp.asarray(half, dtype=jnp.float32))

    def sdf(x):
        return bound(x).phi

    def bdf(x):
        t = bound(x)
        return _bdf_from(t.phi, t.ub)

    lo = tuple(-h for h in half)
    return Scene(name, sdf, bdf, True, None, (lo, half))


def torus(major_radius: float = 1.0, minor_radius: float = 0.3, name: str = "torus") -> Scene:
    """Ring torus around the z axis. sdf, b and M exact.

    b: the torus is the union of the balls of radius r centred on its core circle, and each surface point lies on
    one such ball with the same normal; so bf(torus) ⊆ ∪ bf(ball) and b ≥ min over balls of the tangent length
    sqrt(d_c² − r²) = sqrt(d² − r²), d the distance to the core circle. The bound is attained: from the nearest
    core point c, the tangent circle of p on ball(c) meets the meridian circle of c (both lie in the meridian
    plane of p), and that point is on the torus with ⟨n, q − p⟩ = 0. So b = sqrt(d² − r²) exactly.

    M: inside, the core circle is the medial axis, M⁻ = r. Outside, the spoke from the closest point p (in the
    meridian half-plane of x) keeps p as its closest point until it reaches the z axis, where all meridians tie;
    so M⁺ = ρ_p / (−u_ρ) when the spoke points towards the axis (u_ρ < 0, i.e. ρ_p < R) and ∞ otherwise.
    """
    R, r = float(major_radius), float(minor_radius)
    _check_positive(major_radius=R, minor_radius=r)
    if not r < R:
        raise DmfInputError(f"torus needs minor_radius < major_radius (a ring torus), got {r} ≥ {R}")

    def core(x):
        x = _points(x)
        rho = _safe_sqrt(x[..., 0] * x[..., 0] + x[..., 1] * x[..., 1])
        w_rho, w_z = rho - R, x[..., 2]
        return w_rho, w_z, _hypot(w_rho, w_z)

    def sdf(x):
        return core(x)[2] - r

    def bdf(x):
        d = core(x)[2]
        return jnp.where(d > r, _safe_sqrt(d * d - r * r), d - r)

    def medial(x):
        w_rho, _, d = core(x)
        u_rho = w_rho / d
        towards_axis = u_rho < 0
        rho_p = R + r * u_rho
        outer = jnp.where(towards_axis, rho_p / jnp.where(towards_axis, -u_rho, 1.0), _INF)
        return jnp.where(d < r, jnp.full_like(d, r), outer)

    e = R + r
    return Scene(name, sdf, bdf, True, medial, ((-e, -e, -r), (e, e, r)))


def capsule(half_length: float = 0.5, radius: float = 0.3, name: str = "capsule") -> Scene:
    """Capsule: the points within `radius` of the segment z ∈ [−half_length, half_length] on the z axis.

    sdf and b exact. b = sqrt(d² − r²), d the distance to the segment: the union-of-balls argument of `torus`
    gives ≥, and the tangent circle of p on the ball at the nearest segment point c meets the surface of the
    capsule (its equator ring when c is interior, its cap when c is an end), which gives ≤.
    Convex, so M⁻ = radius and M⁺ = ∞.
    """
    h, r = float(half_length), float(radius)
    _check_positive(half_length=h, radius=r)

    def seg_dist(x):
        x = _points(x)
        zc = jnp.clip(x[..., 2], -h, h)
        return _norm(x - jnp.stack([jnp.zeros_like(zc), jnp.zeros_like(zc), zc], axis=-1))

    def sdf(x):
        return seg_dist(x) - r

    def bdf(x):
        d = seg_dist(x)
        return jnp.where(d > r, _safe_sqrt(d * d - r * r), d - r)

    def medial(x):
        phi = sdf(x)
        return jnp.where(phi < 0, jnp.full_like(phi, r), _inf_like(phi))

    return Scene(name, sdf, bdf, True, medial, ((-r, -r, -h - r), (r, r, h + r)))


# ----------------------------------------------------------------------------------------------------------------
# the BDF paper's scenes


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
    _check_positive(radius=R, cells=float(n))
    if not R < 0.5:
        raise DmfInputError(f"spheres_lattice needs radius < 0.5 so the spheres are disjoint, got {R}")
    lo_c, hi_c = -n + 0.5, n - 0.5

    def nearest(x):
        x = _points(x)
        c = jnp.clip(jnp.floor(x), float(-n), float(n - 1)) + 0.5
        w = x - c
        return c, w, _norm(w)

    def sdf(x):
        return nearest(x)[2] - R

    def bdf(x):
        d = nearest(x)[2]
        return jnp.where(d > R, _safe_sqrt(d * d - R * R), d - R)

    def medial(x):
        c, w, d = nearest(x)
        u = w / d[..., None]
        bounded = jnp.where(u > 0, c < hi_c, c > lo_c) & (u != 0)
        t_axis = jnp.where(bounded, 0.5 / jnp.where(bounded, jnp.abs(u), 1.0), _INF)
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


def _union_disjoint_many(parts: _Bound) -> _Bound:
    """Union over the last axis of parts that do not overlap each other (the teeth): the union rule with
    d(p, ∪_{j≠k} X_j ᶜ) ≥ max_{j≠k} relu(−phi_j), the largest over the others taken by a top-two trick."""
    phi = jnp.min(parts.phi, axis=-1)
    if parts.ub is None:
        return _Bound(phi, None, None)
    out = _relu(-parts.phi)
    first = jnp.argmax(out, axis=-1)
    top1 = jnp.max(out, axis=-1, keepdims=True)
    is_first = jax.lax.broadcasted_iota(jnp.int32, out.shape, out.ndim - 1) == first[..., None].astype(jnp.int32)
    top2 = jnp.max(jnp.where(is_first, 0.0, out), axis=-1, keepdims=True)
    others = jnp.where(is_first, top2, top1)
    ub = jnp.min(jnp.maximum(parts.ub, others), axis=-1)
    uf = jnp.min(jnp.maximum(parts.uf, others), axis=-1)
    return _Bound(phi, jnp.maximum(ub, jnp.abs(phi)), jnp.maximum(uf, jnp.abs(phi)))


def _gear_profile(
    p2: jax.Array, cx: float, teeth: int, pitch_r: float, axle_r: float, phase: float, full: bool
) -> _Bound:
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
    teeth_bound = _union_disjoint_many(_box_bound(jnp.stack([u, v], axis=-1), half, full))
    profile = _union(_disc_bound(q, (0.0, 0.0), root_r, full), teeth_bound)
    return _intersect(profile, _complement(_disc_bound(q, (0.0, 0.0), axle_r, full)))


def _gears_bound(x: jax.Array, full: bool = True) -> _Bound:
    x = _points(x)
    p2, z = x[..., :2], x[..., 2]
    h = _GEAR_HALF_THICKNESS
    acc = None
    for gear in _GEARS:
        g = _extrude(_gear_profile(p2, *gear, full=full), z, -h, h)
        acc = g if acc is None else _union(acc, g)
    return acc


def gears(name: str = "gears") -> Scene:
    """Two meshing spur gears (12 and 8 box-shaped teeth by rotation, axle holes), extruded to |z| ≤ 0.2.

    sdf: built by min/max CSG of exact 2D disc and box distances, then the exact extrusion formula. Min/max of
    distances is exact outside a union and inside an intersection and a lower bound in magnitude elsewhere, so
    Φ is a 1-Lipschitz lower bound |Φ| ≤ dist with the true sign (exact over most of space), safe for tracing.
    b: conservative, by the CSG rules of the module docstring over exact primitive triples; the extrusion rule is
    exact, so the loss is only at the unions (tooth/disc overlaps) and the axle subtraction.
    """

    def sdf(x):
        return _gears_bound(x, full=False).phi

    def bdf(x):
        t = _gears_bound(x)
        return _bdf_from(t.phi, t.ub)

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


def _octave_bounds() -> tuple[tuple[float, float, float], ...]:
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
    for A, G, K in _octave_bounds():
        total = total + jnp.minimum(jnp.minimum(0.5 * K * delta * delta, 2.0 * G * delta), 2.0 * A + G * delta)
    return total


# The bracket's lower end is kept, so any count is conservative. Six steps traced bdf_table's Mountain view in
# fewer iterations than 24 (a shorter b overshoots less deep into the terrain, where the step back is the
# Lipschitz-scaled Φ), at a quarter of the bisection's cost (BUILD_NOTES).
_BISECTION_STEPS = 6


def _heightfield_bound(x: jax.Array, full: bool = True) -> _Bound:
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
    bounds = _octave_bounds()
    G = sum(g for _, g, _ in bounds)
    lip = math.sqrt(1.0 + G * G)
    h = x[..., 2] - mountain_height(x[..., :2])
    phi = h / lip
    if not full:
        return _Bound(phi, None, None)

    hp = _relu(h)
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
    ub_above = _hypot(delta, _relu(hp - G * delta))
    ub = jnp.where(h > 0, jnp.maximum(ub_above, phi), -phi)
    return _Bound(phi, ub, jnp.abs(phi))


def _mountain_bound(x: jax.Array, full: bool = True) -> _Bound:
    x = _points(x)
    w = _MOUNTAIN_HALF_WIDTH
    # The container is the square column |x|, |y| ≤ w over z ≥ floor, open at the top so that no lid face
    # (which would be backfacing from everywhere inside) caps the bound above the terrain.
    column = _extrude(
        _box_bound(x[..., :2], jnp.asarray((w, w), dtype=jnp.float32), full), x[..., 2], _MOUNTAIN_FLOOR, _INF
    )
    return _intersect(_heightfield_bound(x, full), column)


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
        return _bdf_from(t.phi, t.ub)

    w = _MOUNTAIN_HALF_WIDTH
    top = sum(a for a, _, _ in _octaves())
    return Scene(name, sdf, bdf, False, None, ((-w, -w, _MOUNTAIN_FLOOR), (w, w, top)), sdf_exact=False)


# ----------------------------------------------------------------------------------------------------------------
# combinators


def union(*scenes: Scene, disjoint: bool = False, name: Optional[str] = None) -> Scene:
    """Union of scenes: Φ = min Φ_i; b = min b_i outside (conservative; exact if `disjoint` and every b_i exact).

    Pass disjoint=True only for solids that do not touch: then Φ and b are exact where each part's are. The
    medial field of a union has no general closed form (the parts change each other's exterior axis): None.
    """
    if not scenes:
        raise DmfInputError("union needs at least one scene")

    def sdf(x):
        return jnp.min(jnp.stack([s.sdf(x) for s in scenes], axis=0), axis=0)

    def bdf(x):
        phi = sdf(x)
        b = jnp.min(jnp.stack([s.bdf(x) for s in scenes], axis=0), axis=0)
        return jnp.where(phi < 0, phi, jnp.maximum(b, phi))

    lo = tuple(min(s.bounds[0][i] for s in scenes) for i in range(3))
    hi = tuple(max(s.bounds[1][i] for s in scenes) for i in range(3))
    exact = bool(disjoint) and all(s.bdf_exact for s in scenes)
    label = name if name is not None else "union(" + ",".join(s.name for s in scenes) + ")"
    sdf_exact = bool(disjoint) and all(s.sdf_exact for s in scenes)
    return Scene(label, sdf, bdf, exact, None, (lo, hi), sdf_exact=sdf_exact)


def transform(scene: Scene, rotation=None, translation=None, scale: float = 1.0, name: Optional[str] = None) -> Scene:
    """Similarity transform x ↦ s·R·x + t of a scene: f'(x) = s·f(Rᵀ(x − t)/s) for Φ, b and M.

    All three fields are similarity-covariant: distances scale by s and rotations preserve normals, hence the
    backfacing test. `rotation` must be orthogonal (3x3); the parameters become python constants in the closure.
    """
    R = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
    t = np.zeros(3) if translation is None else np.asarray(translation, dtype=np.float64)
    s = float(scale)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)) or not np.allclose(R @ R.T, np.eye(3), atol=1e-5):
        raise DmfInputError("transform rotation must be an orthogonal 3x3 matrix")
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise DmfInputError(f"transform translation must be 3 finite numbers, got shape {t.shape}")
    _check_positive(scale=s)
    # x_local = Rᵀ(x − t)/s, written row-wise as (x − t) @ R / s.
    R_const = tuple(tuple(float(v) for v in row) for row in R)
    t_const = tuple(float(v) for v in t)

    def to_local(x):
        x = _points(x)
        offset = jnp.broadcast_to(jnp.asarray(t_const, dtype=jnp.float32), x.shape)
        return (x - offset) @ jnp.asarray(R_const, dtype=jnp.float32) / s

    def sdf(x):
        return s * scene.sdf(to_local(x))

    def bdf(x):
        return s * scene.bdf(to_local(x))

    medial = None
    if scene.medial is not None:
        inner_medial = scene.medial

        def medial(x):
            return s * inner_medial(to_local(x))

    lo, hi = np.asarray(scene.bounds[0]), np.asarray(scene.bounds[1])
    corners = np.array([[(lo, hi)[(k >> i) & 1][i] for i in range(3)] for k in range(8)])
    world = s * corners @ R.T + t
    bounds = (tuple(float(v) for v in world.min(axis=0)), tuple(float(v) for v in world.max(axis=0)))
    label = name if name is not None else f"transformed({scene.name})"
    return Scene(label, sdf, bdf, scene.bdf_exact, medial, bounds, sdf_exact=scene.sdf_exact)


def sdf_and_grad(scene: Scene, x) -> tuple[jax.Array, jax.Array]:
    """Φ(x) and ∇Φ(x) by autodiff, for points of shape (..., 3): returns (...) and (..., 3)."""
    return _sdf_and_grad(scene, _points(x))


@functools.partial(jax.jit, static_argnums=0)
def _sdf_and_grad(scene: Scene, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    flat = x.reshape(-1, 3)
    phi, grad = jax.vmap(jax.value_and_grad(scene.sdf))(flat)
    return phi.reshape(x.shape[:-1]), grad.reshape(x.shape)


# ----------------------------------------------------------------------------------------------------------------
# registry

SCENES: dict[str, Scene] = {
    "sphere": sphere(),
    "box": box(),
    "torus": torus(),
    "capsule": capsule(),
    "spheres": spheres_lattice(),
    "gears": gears(),
    "mountain": mountain(),
}


def get_scene(name: str) -> Scene:
    """The registered scene `name` (the same object on every call, so it is a stable static argument)."""
    try:
        return SCENES[name]
    except KeyError:
        raise DmfInputError(f"unknown scene {name!r}; choose from {', '.join(sorted(SCENES))}") from None
