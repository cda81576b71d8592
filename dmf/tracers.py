"""Ray tracers over any `dmf.fields.Field`, as pure functions over batches of rays.

Each ray runs its own ``lax.while_loop`` with early exit; ``jax.vmap`` batches the rays (a vmapped while
loop runs until the last lane finishes, with finished lanes frozen). One iteration is one field
evaluation; a rejected relaxed/enhanced step costs its evaluation. The final normal (one SDF gradient per
ray, for shading) is not counted.

Sign convention. The first evaluation, at the origin, fixes the side s = ±1 the ray starts on; every
tracer then steps by s·f, so a ray that starts inside traces the complement and finds its exit point,
and a step that overshoots onto the other side is followed by a step back (stepping back by Φ once
inside, as the BDF tracer does by design).

Tracers (ALGORITHMS.md §2–3):
- ``sphere``   Hart: t ← t + Φ.
- ``relaxed``  try ω·r (ω = 1.6); evaluate r′ there; reject if ω·r > r + |r′|, then take the plain step r.
- ``enhanced`` Bálint & Valasek: d_i = r_i + ω r_i (d_{i−1} − r_{i−1} + r_i)/max(d_{i−1} + r_{i−1} − r_i, 1e-5),
               ω = 0.88, with the same reject rule.
- ``medial``   DMF algorithm 2: step to the exit of the medial sphere (centre x + (M − |Φ|)·sign(Φ)·ĝ,
               radius M), at least |Φ|, times ``understep`` (0.95, as the release); back by Φ once across.
- ``backface`` t ← t + b; inside b = Φ, so an overshoot steps back to the entry point.

The loop's result is not differentiable (``while_loop`` has no reverse mode), so `trace` ends with one
Newton step t ← t − Φ/(∇Φ·d) at the hit: its value removes the ε-dependence of the stopping point and its
derivative is the implicit-function derivative dt/dθ = −∂Φ/∂θ / (∇Φ·d), which makes renders
differentiable with respect to the field's params and the rays.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from dmf.errors import DmfInputError
from dmf.fields import Field, unit

TRACERS = ("sphere", "relaxed", "enhanced", "medial", "backface")
DEFAULT_OMEGA = {"relaxed": 1.6, "enhanced": 0.88}


@jax.tree_util.register_static
@dataclasses.dataclass(frozen=True)
class Tracer:
    """A tracer and its parameters: static (hashable) under jit."""
    kind: str = "sphere"
    epsilon: float = 1e-4
    t_max: float = 4.0
    max_iterations: int = 100
    omega: float | None = None  # relaxed/enhanced over-relaxation; None: the kind's default
    understep: float = 0.95  # medial: every step is multiplied by this (the release's 0.95)
    medial_cap: float | None = None  # medial: M − |Φ| is capped (M may be ∞); None: 10·t_max
    refine: bool = True  # the final differentiable Newton step

    def __post_init__(self):
        if self.kind not in TRACERS:
            raise DmfInputError(f"unknown tracer {self.kind!r}; choose one of {', '.join(TRACERS)}")
        if not (self.epsilon > 0 and self.t_max > 0 and self.max_iterations >= 1):
            raise DmfInputError("tracer needs epsilon > 0, t_max > 0 and max_iterations >= 1")

    @property
    def relaxation(self) -> float:
        return DEFAULT_OMEGA.get(self.kind, 1.0) if self.omega is None else float(self.omega)

    def replace(self, **kw) -> "Tracer":
        return dataclasses.replace(self, **kw)


def as_tracer(tracer: "Tracer | str", **overrides) -> Tracer:
    if isinstance(tracer, Tracer):
        return tracer.replace(**overrides) if overrides else tracer
    return Tracer(kind=str(tracer), **overrides)


class TraceResult(NamedTuple):
    t: jax.Array  # (N,) distance along the ray (inf where no hit)
    hit: jax.Array  # (N,) bool
    position: jax.Array  # (N, 3) o + t·d (the last point reached where no hit)
    normal: jax.Array  # (N, 3) unit SDF normal at the hit (0 where no hit)
    iterations: jax.Array  # (N,) int32 field evaluations


def _finite(f, big):
    """NaN and ±inf field values become a large positive value: the ray leaves as a miss, never NaN."""
    return jnp.where(jnp.isfinite(f), f, big)


def _side(i, f, s):
    return jnp.where(i == 0, jnp.where(f < 0, -1.0, 1.0), s)


def _running(tr: Tracer):
    def cond(state):
        t, i, hit = state[0], state[1], state[2]
        return (~hit) & (i < tr.max_iterations) & (jnp.abs(t) <= tr.t_max)

    return cond


def _march_signed(step_fn, tr: Tracer, o, d, params):
    """Sphere-type march t ← t + s·f for f = sphere: Φ, backface: b."""
    big = 4.0 * tr.t_max

    def body(state):
        t, i, hit, s = state
        f = _finite(step_fn(params, o + t * d), big)
        s = _side(i, f, s)
        hit = jnp.abs(f) < tr.epsilon
        return jnp.where(hit, t, t + s * f), i + 1, hit, s

    t, i, hit, _ = jax.lax.while_loop(_running(tr), body, (jnp.float32(0), jnp.int32(0), False, jnp.float32(1)))
    return t, hit, i


def _march_relaxed(field: Field, tr: Tracer, o, d, params, enhanced: bool):
    omega = tr.relaxation
    big = 4.0 * tr.t_max

    def body(state):
        t, i, hit, s, r, step = state
        f = _finite(field.sdf(params, o + (t + step) * d), big)
        s = _side(i, f, s)
        r_new = s * f
        reject = (step > 0) & (step > r + jnp.abs(r_new))
        if enhanced:
            # d_{i-1} = step, r_{i-1} = r, r_i = r_new: the step whose safety sphere still touches the
            # current one under a locally planar surface; plain steps where there is no history yet.
            ratio = (step - r + r_new) / jnp.maximum(step + r - r_new, 1e-5)
            relaxed = r_new + omega * r_new * jnp.clip(ratio, 0.0, big)
            has_history = (i > 0) & (r > 0)
        else:
            relaxed = omega * r_new
            has_history = True
        next_step = jnp.where((r_new > 0) & has_history, jnp.minimum(relaxed, big), r_new)
        accept = ~reject
        hit = accept & (jnp.abs(f) < tr.epsilon)
        t_new = jnp.where(accept, t + step, t)
        step_new = jnp.where(reject, r, jnp.where(hit, 0.0, next_step))
        r_out = jnp.where(accept, r_new, r)
        return t_new, i + 1, hit, s, r_out, step_new

    z = jnp.float32(0)
    init = (z, jnp.int32(0), False, jnp.float32(1), z, z)
    t, i, hit, *_ = jax.lax.while_loop(_running(tr), body, init)
    return t, hit, i


def medial_step(phi, g, m, d, cap):
    """Distance to the exit of the medial sphere along unit d, from a point with Φ = phi, direction g
    (∥ ∇Φ) and medial radius m; at least |Φ|. Finite, never NaN (M < |Φ|, M = ∞, g = 0 included).

    With k = M − |Φ| ≥ 0, σ = sign(Φ) and ĝ unit, a = x − c = −kσĝ, so β = −a·d = kσ(ĝ·d) and the
    discriminant β² − ‖a‖² + M² = β² + |Φ|(2k + |Φ|) ≥ 0; for β < 0 the exit β + δ is evaluated as
    q/(δ − β) to avoid cancellation when the sphere is huge."""
    abs_phi = jnp.abs(phi)
    g_unit = unit(g)
    has_dir = jnp.sum(g_unit * g_unit, axis=-1) > 0.5
    m = jnp.nan_to_num(m, nan=0.0, posinf=cap + abs_phi, neginf=0.0)
    k = jnp.where(has_dir, jnp.clip(m - abs_phi, 0.0, cap), 0.0)
    sigma = jnp.where(phi < 0, -1.0, 1.0)
    beta = k * sigma * jnp.sum(g_unit * d, axis=-1)
    q = abs_phi * (2.0 * k + abs_phi)
    disc = beta * beta + q
    ok = disc >= 0  # a NaN or negative discriminant falls back to |Φ| (the plain sphere step)
    delta = jnp.sqrt(jnp.where(ok, disc, 0.0))
    exit_far = jnp.where(beta >= 0, beta + delta, q / jnp.maximum(delta - beta, 1e-30))
    exit_far = jnp.where(ok & jnp.isfinite(exit_far), exit_far, abs_phi)
    return jnp.maximum(exit_far, abs_phi)


def _march_medial(field: Field, tr: Tracer, o, d, params):
    cap = 10.0 * tr.t_max if tr.medial_cap is None else float(tr.medial_cap)
    big = 4.0 * tr.t_max

    def body(state):
        t, i, hit, s = state
        phi, g, m = field.medial(params, o + t * d)
        phi = _finite(phi, big)
        s = _side(i, phi, s)
        hit = jnp.abs(phi) < tr.epsilon
        forward = medial_step(phi, g, m, d, cap)
        step = jnp.where(s * phi > 0, forward, s * phi) * tr.understep
        return jnp.where(hit, t, t + step), i + 1, hit, s

    t, i, hit, _ = jax.lax.while_loop(_running(tr), body, (jnp.float32(0), jnp.int32(0), False, jnp.float32(1)))
    return t, hit, i


def march(field: Field, params, origin: jax.Array, direction: jax.Array, tracer: Tracer):
    """One ray (origin (3,), unit direction (3,)) → (t, hit, iterations); not differentiable."""
    tr = tracer
    if tr.kind == "sphere":
        return _march_signed(field.sdf, tr, origin, direction, params)
    if tr.kind == "backface":
        field.require("bdf")
        return _march_signed(field.bdf, tr, origin, direction, params)
    if tr.kind == "medial":
        field.require("medial")
        return _march_medial(field, tr, origin, direction, params)
    return _march_relaxed(field, tr, origin, direction, params, enhanced=tr.kind == "enhanced")


def trace(field: Field, params, origins: jax.Array, directions: jax.Array, tracer: "Tracer | str" = "sphere",
          **tracer_options) -> TraceResult:
    """Trace rays (N, 3) + unit directions (N, 3). jit-able (field and tracer are static) and
    differentiable with respect to params, origins and directions through the final Newton step."""
    tr = as_tracer(tracer, **tracer_options)
    o_stop, d_stop, p_stop = jax.lax.stop_gradient((origins, directions, params))
    t, hit, iters = jax.vmap(lambda o, d: march(field, p_stop, o, d, tr))(o_stop, d_stop)
    t = jnp.where(hit, t, jnp.float32(tr.t_max))
    x0 = origins + t[:, None] * directions
    if tr.refine:
        f, g = field.sdf_and_grad(params, x0)
        slope = jax.lax.stop_gradient(jnp.sum(g * directions, axis=-1))
        slope = jnp.where(jnp.abs(slope) > 1e-6, slope, jnp.where(slope < 0, -1e-6, 1e-6))
        # Clipped so a grazing hit cannot be thrown far; the clip keeps the implicit derivative inside it.
        delta = jnp.clip(-f / slope, -4.0 * tr.epsilon, 4.0 * tr.epsilon)
        t = jnp.where(hit, t + delta, t)
        position = origins + t[:, None] * directions
    else:
        position = x0
    normal = jnp.where(hit[:, None], field.normal(params, position), 0.0)
    t_out = jnp.where(hit, t, jnp.inf)
    return TraceResult(t_out, hit, position, normal, iters)


def trace_chunked(field: Field, params, origins, directions, tracer: "Tracer | str" = "sphere",
                  chunk_size: int = 16384, **tracer_options) -> TraceResult:
    """`trace` over fixed-size chunks with lax.map, so memory stays bounded for any number of rays."""
    tr = as_tracer(tracer, **tracer_options)
    n = origins.shape[0]
    chunk = int(min(chunk_size, n))
    n_chunks = -(-n // chunk)
    pad = n_chunks * chunk - n
    if pad:
        # Padding rays point away from nothing in particular; they are dropped below.
        origins = jnp.concatenate([origins, jnp.broadcast_to(origins[:1], (pad, 3))])
        directions = jnp.concatenate([directions, jnp.broadcast_to(directions[:1], (pad, 3))])
    o = origins.reshape(n_chunks, chunk, 3)
    d = directions.reshape(n_chunks, chunk, 3)
    out = jax.lax.map(lambda od: trace(field, params, od[0], od[1], tr), (o, d))
    return jax.tree_util.tree_map(lambda a: a.reshape((n_chunks * chunk,) + a.shape[2:])[:n], out)
