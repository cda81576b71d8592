"""The `Scene` dataclass and the primitive solids: sphere, box, torus, capsule.

Every field takes points of shape (..., 3) and returns (...) float32; all are pure jnp, so jit, vmap and grad
apply. A `Scene` is a frozen, hashable dataclass (its fields are python floats, tuples and functions), so it can
be a static argument under jit.

Conventions (docs/algorithms.md §0, §1, §3):
- Φ < 0 inside. Where Φ is not an exact distance it is a lower bound in magnitude with the true sign
  (|Φ| ≤ distance to the surface), so a sphere-tracing step of |Φ| never crosses the surface.
- b is the backface distance: b = Φ inside, and outside b(p) = min over backfacing q (⟨n(q), q − p⟩ ≥ 0) of ‖q − p‖.
  A scene with `bdf_exact=False` returns a *conservative* b: Φ ≤ b ≤ b_true outside, b = Φ inside.
- M is the medial field: M⁻ inside, M⁺ outside, `inf` where the spoke never meets the medial axis.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from dmf.errors import DmfInputError
from dmf.geometry.scenes.bounds import (
    INF,
    as_points,
    bdf_from,
    box_bound,
    hypot,
    inf_like,
    norm,
    safe_sqrt,
    tangent_bdf,
)

Field = Callable[[jax.Array], jax.Array]
Bounds3 = tuple[tuple[float, float, float], tuple[float, float, float]]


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


def check_positive(**values: float) -> None:
    for key, value in values.items():
        if not (math.isfinite(value) and value > 0):
            raise DmfInputError(f"{key} must be a positive finite number, got {value!r}")


def sphere(radius: float = 1.0, name: str = "sphere") -> Scene:
    """Sphere of `radius` at the origin. All fields exact: b is the tangent length, M⁻ = R, M⁺ = ∞."""
    radius = float(radius)
    check_positive(radius=radius)

    def sdf(x):
        return norm(as_points(x)) - radius

    def bdf(x):
        d = norm(as_points(x))
        return tangent_bdf(d, radius)

    def medial(x):
        phi = sdf(x)
        return jnp.where(phi < 0, jnp.full_like(phi, radius), inf_like(phi))

    r = radius
    return Scene(name, sdf, bdf, True, medial, ((-r, -r, -r), (r, r, r)))


def box(half_extents=(0.5, 0.5, 0.5), name: str = "box") -> Scene:
    """Axis-aligned box |x_i| ≤ h_i. sdf and b exact (per-face test); no closed-form medial field here."""
    half = tuple(float(h) for h in np.broadcast_to(np.asarray(half_extents, dtype=np.float64), (3,)))
    check_positive(**{f"half_extents[{i}]": h for i, h in enumerate(half)})

    def bound(x):
        return box_bound(as_points(x), jnp.asarray(half, dtype=jnp.float32))

    def sdf(x):
        return bound(x).phi

    def bdf(x):
        t = bound(x)
        return bdf_from(t.phi, t.ub)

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
    check_positive(major_radius=R, minor_radius=r)
    if not r < R:
        raise DmfInputError(f"torus needs minor_radius < major_radius (a ring torus), got {r} ≥ {R}")

    def core(x):
        x = as_points(x)
        rho = safe_sqrt(x[..., 0] * x[..., 0] + x[..., 1] * x[..., 1])
        w_rho, w_z = rho - R, x[..., 2]
        return w_rho, w_z, hypot(w_rho, w_z)

    def sdf(x):
        return core(x)[2] - r

    def bdf(x):
        d = core(x)[2]
        return tangent_bdf(d, r)

    def medial(x):
        w_rho, _, d = core(x)
        u_rho = w_rho / d
        towards_axis = u_rho < 0
        rho_p = R + r * u_rho
        outer = jnp.where(towards_axis, rho_p / jnp.where(towards_axis, -u_rho, 1.0), INF)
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
    check_positive(half_length=h, radius=r)

    def seg_dist(x):
        x = as_points(x)
        zc = jnp.clip(x[..., 2], -h, h)
        return norm(x - jnp.stack([jnp.zeros_like(zc), jnp.zeros_like(zc), zc], axis=-1))

    def sdf(x):
        return seg_dist(x) - r

    def bdf(x):
        d = seg_dist(x)
        return tangent_bdf(d, r)

    def medial(x):
        phi = sdf(x)
        return jnp.where(phi < 0, jnp.full_like(phi, r), inf_like(phi))

    return Scene(name, sdf, bdf, True, medial, ((-r, -r, -h - r), (r, r, h + r)))
