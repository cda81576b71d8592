"""Ray tracers over any `dmf.fields.Field`, as pure functions over batches of rays.

Each tracer is a per-ray state machine whose body makes one field evaluation, run by ``lax.while_loop`` with
per-ray early exit. Two drivers: ``jax.vmap`` of the per-ray loop (lanes=0: a vmapped while loop runs until
the last ray of the batch finishes, finished rays frozen but still evaluated), and the default lane pool
(`march_queue`): a fixed number of lanes, each taking the next ray from a queue as soon as its ray finishes,
so the evaluations are the sum of the rays' iterations plus one pool's tail. One iteration is one field
evaluation; a rejected relaxed/enhanced step costs its evaluation. The final Newton step and normal (one
SDF value-and-gradient and one SDF gradient per hit; misses need none) are not counted.

Cost (issue 13 item 6). A medial step in the lane pool evaluates only the heads it reads where the field
offers the split (`Field.medial_outside` / `medial_inside`, the network does): Φ, the gradient head and M⁺
for every lane, M⁻ only on an iteration where some active lane is inside on a ray that started inside. The
final step orders the rays hits first and runs the gradients over groups of rays behind a ``lax.cond`` (see
`_finish`), so misses cost nothing there.

Sign convention. The first evaluation, at the origin, fixes the side s = ±1 the ray starts on; every
tracer then steps by s·f, so a ray that starts inside traces the complement and finds its exit point,
and a step that overshoots onto the other side is followed by a step back (stepping back by Φ once
inside, as the BDF tracer does by design).

Tracers (docs/algorithms.md §2–3):
- ``sphere``   Hart: t ← t + Φ.
- ``relaxed``  try ω·r (ω = 1.6); evaluate r′ there; reject if ω·r > r + |r′|, then take the plain step r.
- ``enhanced`` Bálint & Valasek: d_i = r_i + ω r_i (d_{i−1} − r_{i−1} + r_i)/max(d_{i−1} + r_{i−1} − r_i, 1e-5),
               ω = 0.88, with the same reject rule.
- ``auto_relaxed`` Bán & Valasek 2023: the step is ω·r with ω = max(1, 2/(1 − m)), where m is a running
               estimate of the slope of f along the ray (m ← m + β(M − m) after each accepted step, M the
               last step's (r′ − r)/step, β = 0.3; m = −1 at the start and after a rejection); at least ε.
               Under a locally planar surface f(t + z) = r + m·z, ω·r is the longest step whose two
               spheres still touch, so the reject rule is relaxed's: z > r + |r′| stays and steps ω = 1 next.
- ``medial``   DMF algorithm 2: step to the exit of the medial sphere (centre x + (M − |Φ|)·sign(Φ)·ĝ,
               radius M), at least |Φ|, times ``understep`` (0.95, as the release); back by Φ once across,
               inside the bracket of the last points known on either side, halving it where a step would
               pass its middle (docs/derivations.md D16: no change with an exact M).
               ``medial_check`` > 0 (ours, off by default): a step is kept only if the landing point's own
               medial sphere looking back along −d, scaled by medial_check, plus the start's |Φ| covers it;
               otherwise the ray goes back and retries ``medial_retry`` (0.5) of the step, at least |Φ|
               (0: the plain step), itself checked in turn. A learned M that overshoots
               (contains a thin part) is then caught by a second, independent sphere, at the cost of the
               rejected evaluation. A step that leaves t_max ends the ray before any check can run.
- ``backface`` t ← t + b; inside b = Φ, so an overshoot steps back to the entry point.
- ``medial_backface`` (ours, issue 15 item 5): outside, on a ray that started outside, the larger of the
               medial step (× understep) and b, clipped to land by t_max; otherwise the medial tracer's step
               (`_medial_backface_update` has the proof; docs/derivations.md D15). Needs M and b, as a
               network trained with `dmf train --bdf` or a scene with both has; one evaluation per step.

``cone`` > 0 makes every hit test |f| < ε + cone·t on the traced value f (a pixel footprint that grows along
the ray, as in Keinert et al. 2014's screen-space termination; for the backface tracer f = b is not a
distance outside, so it only loosens the test); 0 keeps the fixed ε of the papers' tables.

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
from dmf.fields import Field
from dmf.render.steps import medial_step

TRACERS = ("sphere", "relaxed", "enhanced", "auto_relaxed", "medial", "backface", "medial_backface")
# auto_relaxed's parameter is not a step factor but the weight β of its running slope estimate (the
# authors' default, autoParam = 0.3 in their renderer).
DEFAULT_OMEGA = {"relaxed": 1.6, "enhanced": 0.88, "auto_relaxed": 0.3}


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
    medial_scale: float = 1.0  # medial: the sphere's excess M − |Φ| is multiplied by this
    medial_check: float = 1.0  # medial: > 0 keeps a step only if the landing's backward sphere × this + |Φ| covers it
    medial_retry: float = 0.5  # medial_check: a rejected step is retried at this fraction of its length (at least |Φ|)
    cone: float = 0.0  # hit when |f| < ε + cone·t (a pixel footprint growing along the ray); 0: fixed ε
    refine: bool = True  # the final differentiable Newton step
    lanes: int = 4096  # > 0: march through a pool of this many lanes refilled from a ray queue; 0: vmapped loops

    def __post_init__(self):
        if self.kind not in TRACERS:
            raise DmfInputError(f"unknown tracer {self.kind!r}; choose one of {', '.join(TRACERS)}")
        if not (self.epsilon > 0 and self.t_max > 0 and self.max_iterations >= 1 and self.lanes >= 0):
            raise DmfInputError("tracer needs epsilon > 0, t_max > 0, max_iterations >= 1 and lanes >= 0")
        if not (self.cone >= 0 and self.medial_check >= 0 and 0 <= self.medial_retry < 1
                and 0 < self.medial_scale <= 1 and 0 < self.understep <= 1):
            raise DmfInputError("tracer needs cone >= 0, medial_check >= 0, medial_retry in [0, 1), "
                                "medial_scale and understep in (0, 1]")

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


def _running(tr: Tracer, state) -> jax.Array:
    t, i, hit = state[0], state[1], state[2]
    return (~hit) & (i < tr.max_iterations) & (jnp.abs(t) <= tr.t_max)


# Every tracer is a per-ray state machine: a state tuple (t, iterations, hit, side, ...) that starts at zero and
# a body that makes exactly one field evaluation. The drivers below run it per ray (vmapped while loops) or
# through a fixed pool of lanes that refill from a ray queue.

def _zeros(n_extra: int):
    z = jnp.float32(0)
    return (z, jnp.int32(0), jnp.bool_(False), jnp.float32(1)) + (z,) * n_extra


def _signed_body(step_fn, tr: Tracer, bracket: bool = False):
    """Sphere-type march t ← t + s·f for f = sphere: Φ, backface: b.

    bracket (the backface tracer): a step back from inside that lands outside ends as a hit when it was
    shorter than 16ε. In exact arithmetic a step back by |Φ| never leaves the solid; in float32 it can, by a
    rounding error, and there b is the tangent length, ≈ sqrt(2Rδ) ≫ ε a distance δ outside, so the ray
    would step in and back out again until its iteration cap (a few rays of bdf_table's Spheres view)."""
    big = 4.0 * tr.t_max

    def body(params, o, d, state):
        t, i, hit, s, last = state
        f = _finite(step_fn(params, o + t * d), big)
        s = _side(i, f, s)
        hit = jnp.abs(f) < tr.epsilon + tr.cone * t
        if bracket:
            hit = hit | ((last < 0) & (last > -16.0 * tr.epsilon) & (s * f > 0))
        return jnp.where(hit, t, t + s * f), i + 1, hit, s, s * f

    return _zeros(1), body


def _relaxed_body(field: Field, tr: Tracer, enhanced: bool):
    omega = tr.relaxation
    big = 4.0 * tr.t_max

    def body(params, o, d, state):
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
        hit = accept & (jnp.abs(f) < tr.epsilon + tr.cone * (t + step))
        t_new = jnp.where(accept, t + step, t)
        step_new = jnp.where(reject, r, jnp.where(hit, 0.0, next_step))
        r_out = jnp.where(accept, r_new, r)
        return t_new, i + 1, hit, s, r_out, step_new

    return _zeros(2), body


def _auto_relaxed_body(field: Field, tr: Tracer):
    """Auto-relaxed sphere tracing (Bán & Valasek 2023, "Automatic Step Size Relaxation in Sphere Tracing").

    State: t (the last accepted point), r = s·f(t), z the step tried next and m the slope estimate. The
    first evaluation (z = 0) is at the origin; then every evaluation is at t + z. A step whose spheres
    do not touch (z > r + |r′|) is rejected: the ray stays, m resets to −1 (ω = 1, the plain step r
    next). An accepted step that lands inside (r′ < 0, a relaxed step can cross the surface) is followed
    by plain steps back, as relaxed's are, and the slope estimate restarts.

    Why it never skips a surface that sphere tracing finds: an accepted step satisfies z ≤ r + |r′|, so the
    segment [t, t + z] lies in the union of the two unbounding balls (radius r at t, |r′| at t + z), which
    hold no surface point of a 1-Lipschitz f; a rejected step moves nothing."""
    beta = tr.relaxation
    big = 4.0 * tr.t_max

    def body(params, o, d, state):
        t, i, hit, s, r, z, m = state
        f = _finite(field.sdf(params, o + (t + z) * d), big)
        s = _side(i, f, s)
        r_new = s * f
        first = i == 0
        reject = ~first & (z > r + jnp.abs(r_new))
        accept = ~reject
        slope = (r_new - r) / jnp.maximum(z, 1e-5)
        crossed = r_new < 0  # inside after an accepted step: step back plainly, the estimate restarts
        m_new = jnp.where(first | reject | crossed | (r < 0), -1.0, m + beta * (slope - m))
        t_new = jnp.where(accept, t + z, t)
        r_out = jnp.where(accept, r_new, r)
        omega = jnp.maximum(1.0, 2.0 / (1.0 - jnp.minimum(m_new, 0.0)))
        forward = jnp.maximum(tr.epsilon, jnp.minimum(r_out * omega, big))
        hit = accept & (jnp.abs(f) < tr.epsilon + tr.cone * (t + z))
        # After a rejection the plain step r (ω = 1 as m = −1); inside, the step back r < 0.
        z_new = jnp.where(hit, 0.0, jnp.where(r_out < 0, r_out, jnp.where(reject, r, forward)))
        return t_new, i + 1, hit, s, r_out, z_new, m_new

    init = (jnp.float32(0), jnp.int32(0), jnp.bool_(False), jnp.float32(1), jnp.float32(0), jnp.float32(0),
            jnp.float32(-1))
    return init, body


def _medial_constants(tr: Tracer):
    return (10.0 * tr.t_max if tr.medial_cap is None else float(tr.medial_cap)), 4.0 * tr.t_max


def _medial_update(tr: Tracer, d, state, phi, g, m):
    """One medial step from the field's (Φ, g, M) at the ray's current point.

    The bracket (docs/derivations.md D16). t_out is the farthest point known on the side the ray started on
    (s·Φ > 0) and t_in the nearest known on the other side (∞ until a step lands there); once it is finite,
    [t_out, t_in] holds a sign change of Φ and the ray stays strictly inside it: a step that would pass the
    bracket's midpoint lands on the midpoint. Before any crossing, and always with an exact M (a step never
    crosses), the steps are the plain medial ones; once across, a learned M that overshot cannot make the ray
    swing across the surface until its cap or step back past t_out. Every bracketed evaluation either halves
    the bracket or moves by the field's own step; a bracket narrower than the hit threshold is a hit. It cannot
    see a step that passes a whole thin part and lands on the starting side again: no sign change."""
    cap, big = _medial_constants(tr)
    # t_prev, r_prev: where the last step started and its |Φ| there.
    t, i, hit, s, t_prev, r_prev, t_out, t_in = state
    phi = _finite(phi, big)
    s = _side(i, phi, s)
    threshold = tr.epsilon + tr.cone * t
    own_side = s * phi > 0
    forward = medial_step(phi, g, m, d, cap, tr.medial_scale)
    step = jnp.where(own_side, forward, s * phi) * tr.understep
    # The last step trusted one learned sphere. Its landing point's own medial sphere, looking back
    # along -d, with the start's distance ball must cover that step too, or it may have skipped a thin
    # part the first sphere wrongly contained: then go back and retry a shorter step. Both
    # spheres come from evaluations already made, so the check costs none unless it rejects.
    if tr.medial_check > 0:
        backward = medial_step(phi, g, m, -d, cap, tr.medial_scale)
        taken = t - t_prev
        reject = (i > 0) & (jnp.abs(phi) >= threshold) & own_side & (taken > r_prev + tr.medial_check * backward)
        retry = t_prev + jnp.maximum(r_prev * tr.understep, tr.medial_retry * taken)
    else:
        reject, retry = jnp.bool_(False), t
    # A rejected landing is on the starting side but may lie beyond a skipped thin part: not a bracket end.
    t_out = jnp.where(own_side & ~reject, t, t_out)
    t_in = jnp.where(own_side, t_in, jnp.minimum(t_in, t))
    hit = (jnp.abs(phi) < threshold) | (t_in - t_out < threshold)
    middle = 0.5 * (t_out + t_in)  # ∞ until bracketed, which no step passes
    landing = t + step
    landing = jnp.where(own_side, jnp.minimum(landing, middle), jnp.maximum(landing, middle))
    t_new = jnp.where(hit, t, jnp.where(reject, retry, landing))
    return (t_new, i + 1, hit, s, jnp.where(reject, t_prev, t), jnp.where(reject, r_prev, jnp.abs(phi)),
            t_out, t_in)


def _medial_body(field: Field, tr: Tracer):
    def body(params, o, d, state):
        phi, g, m = field.medial(params, o + state[0] * d)
        return _medial_update(tr, d, state, phi, g, m)

    return (*_zeros(3), jnp.float32(jnp.inf)), body


def _medial_backface_update(tr: Tracer, d, state, phi, g, m, b):
    """One combined step from the field's (Φ, g, M, b) at the ray's current point x.

    Why the larger step is safe (exact fields; docs/derivations.md D15). Let x be outside on a ray that
    started outside, and τ* the ray's first surface point beyond x.
    - Medial step τ_M: the segment [x, x + τ_M·d) lies in the open medial ball, which holds no surface point
      (D3), so τ_M ≤ τ* and the landing point is outside, before the first hit.
    - Backface step b: a point where the ray leaves the solid is backfacing from x and at least b away
      (D6), so [x, x + b·d) holds no exit; two entries need an exit between them, so it holds at most one
      entry. The landing point is either outside with no crossing before it, or inside with exactly the
      first hit τ* before it.
    - Inside after such a step: back along −d to the exit of the interior medial sphere, which holds no
      surface either, so the ray stays in the solid, no farther back than τ*.
    So the ray closes in on τ* from both sides and never skips it. The medial understep only shortens steps.
    Where that is not proven, the step is the medial tracer's:
    - a ray that started inside traces the complement, and there b = Φ bounds nothing new: medial only;
    - a b that lands inside beyond t_max would end the ray before its back steps, losing a hit τ* ≤ t_max:
      b is clipped to land at t_max (one more evaluation there for a ray that misses);
    - a NaN b is not a bound: medial only.
    A bracket keeps learned fields from oscillating: t_out, the farthest point known outside, and t_in, the
    nearest known inside (the state's last two entries). A step back that would reach t_out, or one forward
    that would reach t_in, lands halfway instead, so the bracket around a zero of Φ shrinks at least as
    bisection does. With exact fields no back step reaches t_out (it stops at τ* > t_out) and a forward step
    past t_in stays inside the same solid interval; the halfway point is safe as well. For a learned M or b
    the steps are only as safe as the heads (neither is ≤ its truth by construction): the tunnelling is
    measured (experiments.tracing_iterations --bdf)."""
    cap, big = _medial_constants(tr)
    t, i, hit, s, t_out, t_in = state
    phi = _finite(phi, big)
    s = _side(i, phi, s)
    hit = jnp.abs(phi) < tr.epsilon + tr.cone * t
    outward = s * phi > 0
    medial = jnp.where(outward, medial_step(phi, g, m, d, cap, tr.medial_scale), s * phi) * tr.understep
    bracketed = s > 0
    t_out = jnp.where(outward, t, t_out)
    t_in = jnp.where(outward | ~bracketed, t_in, jnp.minimum(t_in, t))
    backface = jnp.minimum(jnp.where(jnp.isnan(b), 0.0, b), tr.t_max - t)
    forward = t + jnp.maximum(medial, backface)
    forward = jnp.where(forward < t_in, forward, 0.5 * (t + t_in))
    back = t - medial_step(phi, g, m, -d, cap, tr.medial_scale) * tr.understep
    back = jnp.where(back > t_out, back, 0.5 * (t_out + t))
    t_new = jnp.where(bracketed, jnp.where(outward, forward, back), t + medial)
    return jnp.where(hit, t, t_new), i + 1, hit, s, t_out, t_in


def _medial_backface_body(field: Field, tr: Tracer):
    def body(params, o, d, state):
        phi, g, m, b = field.medial_and_bdf(params, o + state[0] * d)
        return _medial_backface_update(tr, d, state, phi, g, m, b)

    return (*_zeros(1), jnp.float32(jnp.inf)), body


def _split_medial_pool_step(field: Field, tr: Tracer, params):
    """The lane pool's medial step for a field with ``medial_outside``/``medial_inside``: Φ, g and M⁺ for every
    lane, and M⁻ (one more head) only when some active lane is inside on a ray that started inside — the
    only lanes whose step reads M⁻ (a ray that started outside steps back by Φ once inside). Camera rays
    start outside, so their march evaluates three of the network's four heads per step. The values are
    those of ``field.medial``, so hits, depths and iteration counts are unchanged."""
    big = 4.0 * tr.t_max

    def step(origins, directions, state, active):
        t, i, s = state[0], state[1], state[3]
        phi, g, m_out, features = field.medial_outside(params, origins + t[:, None] * directions)
        inside_start = (_side(i, _finite(phi, big), s) < 0) & (phi < 0)
        m_in = jax.lax.cond(jnp.any(active & inside_start),
                            lambda: field.medial_inside(params, features, phi), lambda: jnp.zeros_like(phi))
        m = jnp.where(phi < 0, m_in, m_out)
        return jax.vmap(lambda d, st, p, gg, mm: _medial_update(tr, d, st, p, gg, mm))(directions, state, phi, g, m)

    return step


def tracer_parts(field: Field, tracer: Tracer):
    """(initial state, body(params, origin, direction, state) -> state) of one ray's state machine."""
    tr = tracer
    if tr.kind == "sphere":
        return _signed_body(field.sdf, tr)
    if tr.kind == "backface":
        field.require("bdf")
        return _signed_body(field.bdf, tr, bracket=True)
    if tr.kind == "medial":
        field.require("medial")
        return _medial_body(field, tr)
    if tr.kind == "medial_backface":
        field.require("medial")
        field.require("bdf")
        return _medial_backface_body(field, tr)
    if tr.kind == "auto_relaxed":
        return _auto_relaxed_body(field, tr)
    if tr.kind in ("relaxed", "enhanced"):
        return _relaxed_body(field, tr, enhanced=tr.kind == "enhanced")
    # A name in TRACERS without a branch here must not fall through to another tracer's state machine, which
    # the exact-intersection tests would pass without noticing.
    raise NotImplementedError(f"tracer {tr.kind!r} is in TRACERS but has no state machine in tracer_parts")


def march(field: Field, params, origin: jax.Array, direction: jax.Array, tracer: Tracer):
    """One ray (origin (3,), unit direction (3,)) → (t, hit, iterations); not differentiable."""
    init, body = tracer_parts(field, tracer)
    state = jax.lax.while_loop(lambda s: _running(tracer, s), lambda s: body(params, origin, direction, s), init)
    return state[0], state[2], state[1]


def march_queue(field: Field, params, origins: jax.Array, directions: jax.Array, tracer: Tracer, lanes: int):
    """All rays through a fixed pool of `lanes` ray slots: each loop iteration evaluates the field once per
    lane, and a lane whose ray finishes takes the next ray from the queue. A vmapped while loop instead
    evaluates every lane until the slowest ray of the batch is done (one grazing ray costs the whole
    batch its iteration cap); here the work is the sum of the rays' iterations plus one lane pool's tail.
    Returns (t, hit, iterations) per ray, like `march`; not differentiable."""
    n = origins.shape[0]
    b = int(min(lanes, n))
    init, body = tracer_parts(field, tracer)
    lane_init = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (b,) + jnp.shape(a)), init)
    if tracer.kind == "medial" and field.medial_outside is not None:
        step = _split_medial_pool_step(field, tracer, params)
    else:
        vstep = jax.vmap(lambda o, d, s: body(params, o, d, s))
        step = lambda o, d, s, active: vstep(o, d, s)  # noqa: E731
    running = jax.vmap(lambda s: _running(tracer, s))

    def select(mask, a, c):
        return jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, c)

    def loop_body(carry):
        lane_ray, state, active, next_ray, res_t, res_hit, res_it = carry
        new = step(origins[lane_ray], directions[lane_ray], state, active)
        new = jax.tree_util.tree_map(lambda a, c: select(active, a, c), new, state)
        still = running(new) & active
        finished = active & ~still
        slot = jnp.where(finished, lane_ray, n)  # out of range: dropped
        res_t = res_t.at[slot].set(new[0], mode="drop")
        res_hit = res_hit.at[slot].set(new[2], mode="drop")
        res_it = res_it.at[slot].set(new[1], mode="drop")
        rank = jnp.cumsum(finished.astype(jnp.int32)) - 1
        candidate = next_ray + rank
        refill = finished & (candidate < n)
        lane_ray = jnp.where(refill, candidate, lane_ray)
        next_ray = jnp.minimum(next_ray + jnp.sum(finished.astype(jnp.int32)), n)
        fresh = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, lane_ray.shape + jnp.shape(a)), init)
        state = jax.tree_util.tree_map(lambda a, z: select(refill, z, a), new, fresh)
        return lane_ray, state, still | refill, next_ray, res_t, res_hit, res_it

    carry = (jnp.arange(b, dtype=jnp.int32), lane_init, jnp.ones((b,), bool), jnp.int32(b),
             jnp.zeros((n,), jnp.float32), jnp.zeros((n,), bool), jnp.zeros((n,), jnp.int32))
    # Once the queue is empty the pool drains: a few rays near their iteration cap would keep every lane
    # busy. So the pool shrinks by 8× whenever the queue is empty and the active rays fit (compacted first).
    sizes = [b]
    while sizes[-1] >= 512:
        sizes.append(sizes[-1] // 8)
    for size, next_size in zip(sizes, sizes[1:] + [0]):
        def cond(c, next_size=next_size):
            active = c[2]
            drained = (c[3] >= n) & (jnp.sum(active.astype(jnp.int32)) <= next_size)
            return jnp.any(active) & ~drained

        carry = jax.lax.while_loop(cond, loop_body, carry)
        if next_size:
            lane_ray, state, active = carry[:3]
            keep = jnp.argsort(~active, stable=True)[:next_size]  # the active lanes first
            state = jax.tree_util.tree_map(lambda a: a[keep], state)
            carry = (lane_ray[keep], state, active[keep]) + carry[3:]
    return carry[4], carry[5], carry[6]


FINISH_CHUNK = 2048  # rays per final-step evaluation: small enough that the last, part-filled one wastes little


def _newton_delta(f, g, directions, tr: Tracer):
    slope = jax.lax.stop_gradient(jnp.sum(g * directions, axis=-1))
    slope = jnp.where(jnp.abs(slope) > 1e-6, slope, jnp.where(slope < 0, -1e-6, 1e-6))
    # Clipped so a grazing hit cannot be thrown far; the clip keeps the implicit derivative inside it.
    return jnp.clip(-f / slope, -4.0 * tr.epsilon, 4.0 * tr.epsilon)


def _finish(field: Field, params, origins, directions, t, hit, iters, tr: Tracer,
            chunk: int = FINISH_CHUNK) -> TraceResult:
    """Positions, normals and the differentiable Newton step, from the loop's (stopped) t.

    Only hits need the field (a miss's position is o + t_max·d and its normal 0), so the rays are ordered
    hits first and the Newton step and normal run over fixed-size groups of `chunk` rays (lax.map), each
    behind a lax.cond on whether it holds a hit: the two Φ-gradients (value-and-gradient at the stopping
    point, gradient at the refined point) are paid per hit plus one part-filled group, not per ray.
    Static shapes throughout, and differentiable (the gathers, lax.map and lax.cond all have reverse
    mode). The values are those of a Newton step and normal on every hit (tests/test_tracers.py checks them
    against one)."""
    n = t.shape[0]
    chunk = int(min(chunk, n))
    groups = -(-n // chunk)
    pad = groups * chunk - n
    t = jnp.where(hit, t, jnp.float32(tr.t_max))
    order = jnp.argsort(~hit, stable=True).astype(jnp.int32)  # hits first
    hit_sorted = hit[order]
    if pad:  # padding rays are misses: they never switch a group's evaluation on
        order = jnp.concatenate([order, jnp.zeros((pad,), jnp.int32)])
        hit_sorted = jnp.concatenate([hit_sorted, jnp.zeros((pad,), bool)])

    def group(args):
        idx, h = args

        def evaluate():
            o, d, t0 = origins[idx], directions[idx], t[idx]
            if tr.refine:
                f, g = field.sdf_and_grad(params, o + t0[:, None] * d)
                delta = jnp.where(h, _newton_delta(f, g, d, tr), 0.0)
            else:
                delta = jnp.zeros_like(t0)
            normal = jnp.where(h[:, None], field.normal(params, o + (t0 + delta)[:, None] * d), 0.0)
            return delta, normal

        return jax.lax.cond(jnp.any(h), evaluate,
                            lambda: (jnp.zeros((chunk,), jnp.float32), jnp.zeros((chunk, 3), jnp.float32)))

    delta_s, normal_s = jax.lax.map(group, (order.reshape(groups, chunk), hit_sorted.reshape(groups, chunk)))
    inverse = jnp.zeros((n,), jnp.int32).at[order[:n]].set(jnp.arange(n, dtype=jnp.int32))
    delta = delta_s.reshape(-1)[inverse]
    normal = normal_s.reshape(-1, 3)[inverse]
    t = jnp.where(hit, t + delta, t)
    position = origins + t[:, None] * directions
    return TraceResult(jnp.where(hit, t, jnp.inf), hit, position, normal, iters)


def _march_all(field, params, origins, directions, tr: Tracer):
    if tr.lanes > 0:
        return march_queue(field, params, origins, directions, tr, tr.lanes)
    return jax.vmap(lambda o, d: march(field, params, o, d, tr))(origins, directions)


def trace(field: Field, params, origins: jax.Array, directions: jax.Array, tracer: "Tracer | str" = "sphere",
          **tracer_options) -> TraceResult:
    """Trace rays (N, 3) + unit directions (N, 3). jit-able (field and tracer are static) and
    differentiable with respect to params, origins and directions through the final Newton step."""
    tr = as_tracer(tracer, **tracer_options)
    o_stop, d_stop, p_stop = jax.lax.stop_gradient((origins, directions, params))
    t, hit, iters = _march_all(field, p_stop, o_stop, d_stop, tr)
    return _finish(field, params, origins, directions, t, hit, iters, tr)


def _pad_rows(a, total):
    pad = total - a.shape[0]
    return jnp.concatenate([a, jnp.broadcast_to(a[:1], (pad,) + a.shape[1:])]) if pad else a


def trace_chunked(field: Field, params, origins, directions, tracer: "Tracer | str" = "sphere",
                  chunk_size: int = 16384, **tracer_options) -> TraceResult:
    """`trace` with memory bounded by `chunk_size` rays for any number of rays: the marching runs through the
    lane pool (or per chunk with lanes=0), and the final gradient evaluations run over chunks with lax.map."""
    tr = as_tracer(tracer, **tracer_options)
    n = origins.shape[0]
    chunk = int(min(chunk_size, n))
    if tr.lanes > 0:
        # The lane pool takes any number of rays; then one ordering of all of them, hits first, so that the
        # final step's groups (at most chunk rays each, memory bounded) hold only hits.
        o_stop, d_stop, p_stop = jax.lax.stop_gradient((origins, directions, params))
        t, hit, iters = march_queue(field, p_stop, o_stop, d_stop, tr, tr.lanes)
        return _finish(field, params, origins, directions, t, hit, iters, tr, chunk=min(chunk, FINISH_CHUNK))
    n_chunks = -(-n // chunk)
    total = n_chunks * chunk
    o = _pad_rows(origins, total).reshape(n_chunks, chunk, 3)
    d = _pad_rows(directions, total).reshape(n_chunks, chunk, 3)
    out = jax.lax.map(lambda od: trace(field, params, od[0], od[1], tr), (o, d))
    return jax.tree_util.tree_map(lambda a: a.reshape((total,) + a.shape[2:])[:n], out)


def trace_hits(field: Field, params, origins, directions, tracer: "Tracer | str" = "sphere",
               chunk_size: int = 16384, **tracer_options) -> tuple[jax.Array, jax.Array]:
    """(hit, iterations) of `trace_chunked` without its final step: for rays whose only output is whether
    they hit (shadow rays), the Newton step and the normal's gradient would be thrown away. Not
    differentiable (hit is a boolean)."""
    tr = as_tracer(tracer, **tracer_options)
    o, d, p = jax.lax.stop_gradient((origins, directions, params))
    if tr.lanes > 0:
        _, hit, iters = march_queue(field, p, o, d, tr, tr.lanes)
        return hit, iters
    n = o.shape[0]
    chunk = int(min(chunk_size, n))
    n_chunks = -(-n // chunk)
    total = n_chunks * chunk
    oc = _pad_rows(o, total).reshape(n_chunks, chunk, 3)
    dc = _pad_rows(d, total).reshape(n_chunks, chunk, 3)
    _, hit, iters = jax.lax.map(lambda od: jax.vmap(lambda a, b: march(field, p, a, b, tr))(od[0], od[1]), (oc, dc))
    return hit.reshape(total)[:n], iters.reshape(total)[:n]
