"""The medial sphere's step along a ray (docs/derivations.md D3), shared by the medial tracers of
`dmf.render.tracers`."""
import jax.numpy as jnp

from dmf.fields import unit


def medial_step(phi, g, m, d, cap, scale=1.0):
    """Distance to the exit of the medial sphere along unit d, from a point with Φ = phi, direction g
    (∥ ∇Φ) and medial radius m; at least |Φ|. Finite, never NaN (M < |Φ|, M = ∞, g = 0 included).

    With k = M − |Φ| ≥ 0, σ = sign(Φ) and ĝ unit, a = x − c = −kσĝ, so β = −a·d = kσ(ĝ·d) and the
    discriminant β² − ‖a‖² + M² = β² + |Φ|(2k + |Φ|) ≥ 0; for β < 0 the exit β + δ is evaluated as
    q/(δ − β) to avoid cancellation when the sphere is huge. `scale` < 1 shrinks the excess k (a more
    cautious sphere that still contains the distance ball)."""
    abs_phi = jnp.abs(phi)
    g_unit = unit(g)
    has_dir = jnp.sum(g_unit * g_unit, axis=-1) > 0.5
    m = jnp.nan_to_num(m, nan=0.0, posinf=cap + abs_phi, neginf=0.0)
    k = jnp.where(has_dir, scale * jnp.clip(m - abs_phi, 0.0, cap), 0.0)
    sigma = jnp.where(phi < 0, -1.0, 1.0)
    beta = k * sigma * jnp.sum(g_unit * d, axis=-1)
    q = abs_phi * (2.0 * k + abs_phi)
    disc = beta * beta + q
    ok = disc >= 0  # a NaN or negative discriminant falls back to |Φ| (the plain sphere step)
    delta = jnp.sqrt(jnp.where(ok, disc, 0.0))
    exit_far = jnp.where(beta >= 0, beta + delta, q / jnp.maximum(delta - beta, 1e-30))
    exit_far = jnp.where(ok & jnp.isfinite(exit_far), exit_far, abs_phi)
    return jnp.maximum(exit_far, abs_phi)
