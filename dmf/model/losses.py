"""Loss terms of the deep medial field, each a pure function, and their weighted total.

The terms and default weights are the official release's (docs/algorithms.md §1, Losses table). Two supervised terms
are added: volume SDF against the exact Φ (the release leaves it at 0) and direct supervision of M by the
exact medial field (off in the release). Terms take arrays (and, where the term needs the field at new
points, a batched field function), so they can be checked on analytic SDFs and medial fields.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from dmf.errors import reject_unknown_keys
from dmf.model import network


def _sq_norm(v: jax.Array) -> jax.Array:
    return jnp.sum(v * v, axis=-1)


def _norm(v: jax.Array) -> jax.Array:
    # sqrt has an infinite derivative at 0; the floor keeps the eikonal term's gradient finite there.
    return jnp.sqrt(jnp.maximum(_sq_norm(v), 1e-12))


# ---- SDF terms --------------------------------------------------------------------------------------

def zero_set_sdf(sdf_surface: jax.Array) -> jax.Array:
    return jnp.mean(sdf_surface**2)


def zero_set_gradient(grad_surface: jax.Array, normals: jax.Array) -> jax.Array:
    return jnp.mean(_sq_norm(grad_surface - normals))


def volume_sdf(sdf_volume: jax.Array, sdf_target: jax.Array) -> jax.Array:
    return jnp.mean((sdf_volume - sdf_target) ** 2)


def eikonal(grad_sdf: jax.Array, grad_head: jax.Array) -> jax.Array:
    return jnp.mean((_norm(grad_sdf) - 1.0) ** 2) + jnp.mean((_norm(grad_head) - 1.0) ** 2)


def gradient_head(grad_sdf: jax.Array, grad_head: jax.Array) -> jax.Array:
    return jnp.mean(_sq_norm(grad_sdf - grad_head))


def surface_regulariser(sdf_volume: jax.Array, sharpness: float = 100.0) -> jax.Array:
    return jnp.mean(jnp.exp(-sharpness * jnp.abs(sdf_volume)))


def curvature(hessian_times_gradient: jax.Array) -> jax.Array:
    """mean Σ_k |(H_Φ ∇Φ)_k|: penalises the change of ∇Φ along itself (the spokes should be straight)."""
    return jnp.mean(jnp.sum(jnp.abs(hessian_times_gradient), axis=-1))


def curvature_weight(base: float, progress: jax.Array) -> jax.Array:
    """The release's schedule base · 10^(−(1+4t)), t = step/total."""
    return base * jnp.power(10.0, -(1.0 + 4.0 * progress))


# ---- medial terms -----------------------------------------------------------------------------------

def maximality(m: jax.Array, sdf_value: jax.Array) -> jax.Array:
    """mean ReLU(|Φ| − M)²: M must contain the distance ball."""
    return jnp.mean(jax.nn.relu(jnp.abs(sdf_value) - m) ** 2)


def inscription(
    sdf_fn: Callable[[jax.Array], jax.Array],
    x: jax.Array,
    sdf_value: jax.Array,
    grad_sdf: jax.Array,
    m: jax.Array,
) -> jax.Array:
    """mean (|Φ(c)| − M)², c = proj_M(x): the medial ball must touch the surface at its centre's distance.

    Gradients flow through c, as in the release."""
    c = network.medial_center_from(x, sdf_value, grad_sdf, m)
    return jnp.mean((jnp.abs(sdf_fn(c)) - m) ** 2)


def orthogonality(grad_m: jax.Array, grad_sdf: jax.Array, normalised: bool = True, eps: float = 1e-6) -> jax.Array:
    """mean (∇M·∇Φ)²; the normalised form divides by ‖∇M‖²‖∇Φ‖² + ε, which avoids the reported collapse of
    M when ∇M starts parallel to ∇Φ (docs/algorithms.md §1, "A known failure")."""
    dot = jnp.sum(grad_m * grad_sdf, axis=-1)
    if normalised:
        return jnp.mean(dot**2 / (_sq_norm(grad_m) * _sq_norm(grad_sdf) + eps))
    return jnp.mean(dot**2)


BACKFACE_RELATIVE_SCALE = 0.1  # s of the log-space backface error
BACKFACE_OVERSHOOT_WEIGHT = 4.0  # an overshoot can step through a surface; an undershoot only costs a step


def backface_supervision(b_pred: jax.Array, b_target: jax.Array, sdf_target: jax.Array, cap: jax.Array) -> jax.Array:
    """Squared log-space error of the backface head against the exact BDF at points outside (Φ* > 0).

    The target is min(b*, Φ* + cap): b* is ∞ where no face faces away (a point in front of every face of a
    convex region), and the cap keeps such points from dominating, as for M⁺. The error is taken in log
    space, as medial_supervision's, and an overshoot weighs BACKFACE_OVERSHOOT_WEIGHT times an undershoot,
    since a step past b* can cross the surface and one short of it only costs an iteration."""
    outside = sdf_target > 0
    # Inside points are masked out, and given harmless values first: a NaN in the branch `where` drops still
    # reaches the gradient.
    target = jnp.where(outside, jnp.minimum(b_target, sdf_target + cap), 1.0)
    pred = jnp.where(outside, jnp.maximum(b_pred, 0.0), 1.0)
    err = jnp.log(pred + BACKFACE_RELATIVE_SCALE) - jnp.log(target + BACKFACE_RELATIVE_SCALE)
    weight = jnp.where(err > 0, BACKFACE_OVERSHOOT_WEIGHT, 1.0)
    sq = jnp.where(outside, weight * err * err, 0.0)
    return jnp.sum(sq) / jnp.maximum(jnp.sum(outside.astype(sq.dtype)), 1.0)


def medial_supervision(m_pred: jax.Array, m_target: jax.Array, mask: jax.Array, relative_scale: float | None) -> jax.Array:
    """Masked squared error against the exact medial field.

    With ``relative_scale`` s the error is taken in log space, log(pred + s) − log(target + s): exterior
    targets span [0, cap] (the unbounded spokes sit at the cap), and an absolute error lets the few huge
    targets dominate (docs/findings.md F7 measured a 0.23 exterior median that way). The error must be symmetric in
    the ratio: dividing the error by (target + s) instead is minimised by shrinking every prediction
    (overshooting a small target costs (pred/s)², undershooting a large one at most 1), which is what
    kept M⁺ ≈ 0.1 everywhere on bunny_20k."""
    if relative_scale is not None:
        err = jnp.log(m_pred + relative_scale) - jnp.log(m_target + relative_scale)
    else:
        err = m_pred - m_target
    w = mask.astype(err.dtype)
    return jnp.sum(w * err**2) / jnp.maximum(jnp.sum(w), 1.0)


# ---- the total ---------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class LossWeights:
    zero_set_sdf: float = 10000.0
    zero_set_gradient: float = 10.0
    volume_sdf: float = 0.0
    eikonal: float = 1.0
    gradient_head: float = 1.0
    surface_regulariser: float = 1.0
    curvature: float = 1.0  # scaled by 10^(−(1+4t))
    maximality: float = 100.0
    inscription: float = 500.0
    orthogonality: float = 0.03
    medial_inner: float = 0.0  # direct supervision of M⁻ by the exact field
    medial_outer: float = 0.0  # direct supervision of M⁺ (relative error, capped target)
    backface: float = 0.0  # supervision of the optional backface head by the exact BDF (`dmf train --bdf`)
    orthogonality_normalised: bool = True
    outer_relative_scale: float = 0.3  # s of the log-space exterior error log((M + s)/(M* + s))

    def as_dict(self):
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d) -> LossWeights:
        """The inverse of as_dict; missing keys take their defaults, unknown keys are a DmfInputError."""
        reject_unknown_keys("loss weights", d, [f.name for f in dataclasses.fields(cls)])
        return cls(**d)


TERMS = (
    "zero_set_sdf", "zero_set_gradient", "volume_sdf", "eikonal", "gradient_head", "surface_regulariser",
    "curvature", "maximality", "inscription", "orthogonality", "medial_inner", "medial_outer", "backface",
)


def _value_and_input_grad(params, x):
    """Network output and ∇Φ at each point."""
    out, _, _, grad = _value_radii_and_input_grad(params, x)
    return out, grad


def _value_radii_and_input_grad(params, x):
    """Network output, the medial radii and ∇Φ at each point, from one forward pass (∇Φ by a per-point
    reverse-mode gradient: forward-mode and hand-propagated ∇Φ cost more, docs/levers.md)."""
    def single(p):
        def sdf_with_aux(q):
            out, r_in, r_out = network.apply_with_radii(params, q)
            return out.sdf, (out, r_in, r_out)
        (_, (out, r_in, r_out)), g = jax.value_and_grad(sdf_with_aux, has_aux=True)(p)
        return out, r_in, r_out, g
    return jax.vmap(single)(x)


def _medial_and_grad(params, x):
    return jax.vmap(jax.value_and_grad(lambda p: network.signed_medial(network.apply(params, p))))(x)


def hessian_times_gradient(sdf_single: Callable[[jax.Array], jax.Array], x: jax.Array) -> jax.Array:
    """H_Φ ∇Φ at each point (a jvp of the gradient along itself: no full Hessian)."""
    grad_fn = jax.grad(sdf_single)

    def single(p):
        return jax.jvp(grad_fn, (p,), (grad_fn(p),))[1]
    return jax.vmap(single)(x)


class Batch(NamedTuple):
    """One training step's samples (a pytree of fixed-shape arrays; see training.sample_batch)."""

    surface: jax.Array  # (n_s, d) surface points
    normals: jax.Array  # (n_s, d) their unit normals
    volume: jax.Array  # (n_v, d) volume points
    volume_sdf: jax.Array  # (n_v,) their exact Φ (read only when volume_sdf is weighted)
    medial: jax.Array  # (n_m, d) points for the medial terms
    medial_target: jax.Array  # (n_m,) the exact M there, capped
    medial_inside: jax.Array  # (n_m,) bool: Φ* < 0
    medial_valid: jax.Array  # (n_m,) bool: the exact M is finite and below the cap
    curvature: jax.Array | None = None  # (n_c, d) points for the curvature term; None when it is unweighted
    volume_bdf: jax.Array | None = None  # (n_v,) the exact BDF at the volume points; None when unweighted


def loss_terms(params, batch: Batch, weights: LossWeights) -> dict[str, jax.Array]:
    """Every term with a non-zero weight (unweighted)."""
    w = weights
    terms: dict[str, jax.Array] = {}
    out_s, grad_s = _value_and_input_grad(params, batch.surface)
    out_v, grad_v = _value_and_input_grad(params, batch.volume)
    if w.zero_set_sdf:
        terms["zero_set_sdf"] = zero_set_sdf(out_s.sdf)
    if w.zero_set_gradient:
        terms["zero_set_gradient"] = zero_set_gradient(grad_s, batch.normals)
    if w.volume_sdf:
        terms["volume_sdf"] = volume_sdf(out_v.sdf, batch.volume_sdf)
    if w.backface:
        if batch.volume_bdf is None or out_v.backface is None:
            raise ValueError("the backface term is weighted but the batch has no BDF or the network no backface head")
        cap = jax.lax.stop_gradient(params["constants"]["exterior_cap"])
        terms["backface"] = backface_supervision(out_v.backface, batch.volume_bdf, batch.volume_sdf, cap)
    grad_all = jnp.concatenate([grad_s, grad_v], axis=0)
    head_all = jnp.concatenate([out_s.grad, out_v.grad], axis=0)
    if w.eikonal:
        terms["eikonal"] = eikonal(grad_all, head_all)
    if w.gradient_head:
        terms["gradient_head"] = gradient_head(grad_all, head_all)
    if w.surface_regulariser:
        terms["surface_regulariser"] = surface_regulariser(out_v.sdf)
    if w.curvature:
        if batch.curvature is None:
            raise ValueError("the curvature term is weighted but the batch has no curvature points")
        terms["curvature"] = curvature(
            hessian_times_gradient(lambda q: network.apply(params, q).sdf, batch.curvature))

    need_medial = w.maximality or w.inscription or w.orthogonality or w.medial_inner or w.medial_outer
    if need_medial:
        xm = batch.medial
        # The supervised terms read the raw head radii (see network.apply_with_radii: no dead zone below |Φ|).
        if w.inscription or w.orthogonality:
            out_m, radius_inner, radius_outer, grad_m_sdf = _value_radii_and_input_grad(params, xm)
        else:  # supervision and maximality need values only: skip the input gradient's double backprop
            (out_m, radius_inner, radius_outer), grad_m_sdf = network.apply_with_radii(params, xm), None
        m = network.signed_medial(out_m)
        if w.maximality:
            terms["maximality"] = maximality(m, out_m.sdf)
        if w.inscription:
            terms["inscription"] = inscription(
                lambda c: network.apply(params, c).sdf, xm, out_m.sdf, grad_m_sdf, m
            )
        if w.orthogonality:
            _, grad_m = _medial_and_grad(params, xm)
            terms["orthogonality"] = orthogonality(grad_m, grad_m_sdf, normalised=w.orthogonality_normalised)
        if w.medial_inner:
            mask = batch.medial_inside & batch.medial_valid
            terms["medial_inner"] = medial_supervision(radius_inner, batch.medial_target, mask, None)
        if w.medial_outer:
            # Unbounded spokes carry the cap as target; the relative error keeps them from dominating.
            mask = jnp.logical_not(batch.medial_inside)
            terms["medial_outer"] = medial_supervision(
                radius_outer, batch.medial_target, mask, w.outer_relative_scale
            )
    return terms


def total_loss(params, batch: Batch, weights: LossWeights, progress) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Weighted sum of the terms, and every term (unweighted). ``progress`` (step/total, in [0, 1]) only
    schedules the curvature weight."""
    terms = loss_terms(params, batch, weights)
    total = jnp.float32(0.0)
    for name, value in terms.items():
        wt = curvature_weight(weights.curvature, progress) if name == "curvature" else getattr(weights, name)
        total = total + wt * value
    return total, terms
