"""The medial tracer's bracket (issue 24 item 3, docs/derivations.md D16): with exact fields it changes no step;
with an overshooting M⁺ it loses only the rays whose overlong step passes a whole solid part and lands outside
again, which no sign test can see.

Measured lost rays: sphere-tracing hits at a clear angle (cos > 0.05) that the medial tracer misses, on 1500 rays of
`rays_toward_bounds(bounds, 1500, seed=3)`, ε = 1e-4, cap 400, with M⁺ → |Φ| + k·(M⁺ − |Φ|) (Φ and M⁻ exact); the
old rule (step back by Φ, no bracket, reimplemented here), the bracket, and the unrecoverable bound (rays whose
medial step from some point before the first hit lands past the first solid interval's exit and outside)
(`.venv/bin/python -m pytest -q -p no:xdist tests/test_medial_recovery.py -s -k overshooting`):

    scene     k = 1.5: old  new  bound     k = 3: old  new  bound
    sphere             0    0    0                0    0    0      convex, M⁺ = ∞: the scaled field is the exact one
    capsule            0    0    0                0    0    0      convex, M⁺ = ∞
    torus              0    0    0               73   73  161
    spheres            0    0    0                9    9   70
    torus, k = 3, medial_check = 1: 0 lost (the old rule without the check: 73)

With an exact Φ the old rule's step back by Φ never passes the entry either, so here every lost ray is a tunnel
(a step over a whole tube or ball that lands outside): the bracket's gain is on learned Φ (the steep-plane case).
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmf.fields import Field, field_from_scene
from dmf.geometry import scenes
from dmf.render.steps import medial_step
from dmf.render.tracers import Tracer, trace
from dmf.render.views import rays_toward_bounds
from tracing_testing import assert_lane_pool_equals_loops, random_rays

SCENE_NAMES = ("sphere", "capsule", "torus", "spheres")
EPSILON = 1e-4
CAP = 400
# The per-ray loops (lanes=0), compiled once per field: the lane pool is checked against them below.
_trace = jax.jit(trace, static_argnums=(0, 4))


def _sdf64(name, p):
    if name == "sphere":
        return np.linalg.norm(p, axis=-1) - 1.0
    if name == "capsule":
        q = p.copy()
        q[..., 2] -= np.clip(p[..., 2], -0.5, 0.5)
        return np.linalg.norm(q, axis=-1) - 0.3
    if name == "torus":
        return np.hypot(np.hypot(p[..., 0], p[..., 1]) - 1.0, p[..., 2]) - 0.3
    c = np.clip(np.floor(p), -2, 1) + 0.5
    return np.linalg.norm(p - c, axis=-1) - 0.35


def _scaled_field(name, factor):
    """The scene's exact field with the exterior medial excess M⁺ − |Φ| multiplied by `factor` (an M⁺ that
    overshoots, as a learned head can); M⁻ exact. Split as the network's is, so that the lane pool takes its
    split medial step (M⁻ only where a lane needs it)."""
    base = field_from_scene(scenes.get_scene(name))

    def medial_outside(params, x):
        phi, g, m = base.medial(params, x)
        return phi, g, jnp.abs(phi) + factor * (m - jnp.abs(phi)), x

    def medial_inside(params, x, phi):
        return base.medial(params, x)[2]

    def medial(params, x):
        phi, g, m_out, _ = medial_outside(params, x)
        return phi, g, jnp.where(phi < 0, medial_inside(params, x, phi), m_out)

    return Field(name=f"{name}:M+x{factor}", sdf=base.sdf, medial=medial, medial_outside=medial_outside,
                 medial_inside=medial_inside)


# ---- the old rule, only here: step back by s·Φ·understep with no bracket ------------------------------

def _old_medial_trace(field, o, d, tr):
    cap, big = 10.0 * tr.t_max, 4.0 * tr.t_max

    def one(o1, d1):
        def body(state):
            t, i, hit, s = state
            phi, g, m = field.medial(None, o1 + t * d1)
            phi = jnp.where(jnp.isfinite(phi), phi, big)
            s = jnp.where(i == 0, jnp.where(phi < 0, -1.0, 1.0), s)
            hit = jnp.abs(phi) < tr.epsilon
            step = jnp.where(s * phi > 0, medial_step(phi, g, m, d1, cap), s * phi) * tr.understep
            return jnp.where(hit, t, t + step), i + 1, hit, s

        def running(state):
            return (~state[2]) & (state[1] < tr.max_iterations) & (jnp.abs(state[0]) <= tr.t_max)

        t, i, hit, _ = jax.lax.while_loop(running, body, (jnp.float32(0), jnp.int32(0), False, jnp.float32(1)))
        return hit, i

    return jax.jit(jax.vmap(one))(o, d)


def _crossing(field, o, d, sphere):
    """Sphere-tracing hits where the ray crosses the surface at a clear angle (not its ε-halo), and the cosine."""
    normal = np.asarray(field.normal(None, o + jnp.where(sphere.hit, sphere.t, 0.0)[:, None] * d))
    cosine = np.abs(np.sum(normal * np.asarray(d), axis=1))
    return np.asarray(sphere.hit) & (cosine > 0.05), cosine


def _first_interval(name, o, d, t_max, samples=3000):
    """(entry, exit) of each ray's first solid interval in float64: sign changes of the exact Φ on a fine grid,
    refined by bisection. inf where the ray meets no solid."""
    o, d = np.asarray(o, np.float64), np.asarray(d, np.float64)
    ts = np.linspace(0.0, t_max, samples)
    inside = _sdf64(name, o[:, None] + ts[None, :, None] * d[:, None]) < 0
    out = []
    for want_inside, start in ((True, np.zeros(len(o), int)), (False, None)):
        if start is None:
            start = out[0][1]
        idx = np.array([np.argmax(row[s:] == want_inside) + s if s < samples and np.any(row[s:] == want_inside)
                        else samples for row, s in zip(inside, start)])
        lo = ts[np.clip(idx - 1, 0, samples - 1)]
        hi = ts[np.clip(idx, 0, samples - 1)]
        for _ in range(50):
            mid = 0.5 * (lo + hi)
            is_in = _sdf64(name, o + mid[:, None] * d) < 0
            lo, hi = np.where(is_in == want_inside, lo, mid), np.where(is_in == want_inside, mid, hi)
        out.append((np.where(idx < samples, hi, np.inf), idx))
    return out[0][0], np.where(np.isfinite(out[0][0]), out[1][0], np.inf)


def _unrecoverable(name, field, o, d, entry, exit_, tr, samples=3000):
    """Rays on which the medial step from some point before the first hit lands beyond the first solid interval's
    exit and outside (or past t_max): the step passes a whole solid part, and Φ shows no sign change."""
    frac = jnp.linspace(0.0, 1.0, samples, endpoint=False)
    entry_j = jnp.asarray(np.where(np.isfinite(entry), entry, 0.0), jnp.float32)
    cap = 10.0 * tr.t_max

    def landing(o1, d1, e1):
        t = frac * e1
        phi, g, m = field.medial(None, o1[None] + t[:, None] * d1[None])
        return t + tr.understep * medial_step(phi, g, m, d1[None], cap)

    land = np.asarray(jax.jit(jax.vmap(landing))(o, d, entry_j), np.float64)
    o64, d64 = np.asarray(o, np.float64), np.asarray(d, np.float64)
    outside = _sdf64(name, o64[:, None] + land[..., None] * d64[:, None]) > 0
    past = (land > exit_[:, None]) & (outside | (land > tr.t_max))
    return np.isfinite(entry) & np.any(past, axis=1)


# The fast tier keeps the concave torus and the sphere lattice (gaps between parts); the slow tier all four.
@pytest.mark.parametrize("name", [pytest.param(n, marks=() if n in ("torus", "spheres") else pytest.mark.slow)
                                  for n in SCENE_NAMES])
def test_every_crossing_is_found_on_the_exact_scenes_and_no_step_changes(name):
    scene = scenes.get_scene(name)
    field = field_from_scene(scene)
    o, d, t_max = rays_toward_bounds(scene.bounds, 1500, seed=2)
    tr = Tracer("sphere", epsilon=EPSILON, t_max=t_max, max_iterations=CAP, lanes=0)
    sphere = _trace(field, None, o, d, tr)
    medial = _trace(field, None, o, d, tr.replace(kind="medial"))
    crossing, cosine = _crossing(field, o, d, sphere)
    assert crossing.sum() > 300
    assert np.all(np.asarray(medial.hit)[crossing])
    # Both stop within ε of the surface: ε/cos along a ray that meets it at that angle.
    gap = np.abs(np.asarray(medial.t)[crossing] - np.asarray(sphere.t)[crossing])
    assert np.all(gap <= 3 * EPSILON / cosine[crossing]), float(gap.max())
    # The float64 exact first entry agrees too.
    entry, _ = _first_interval(name, o, d, t_max)
    assert np.all(np.abs(np.asarray(medial.t, np.float64)[crossing] - entry[crossing]) <= 3 * EPSILON / cosine[crossing])
    # D16: with an exact M no step lands across, so the bracket never forms and every step is the old rule's
    # (the bracket alone: the back-check, on by default, may reject a step and retry a shorter one).
    bracket_only = tr.replace(kind="medial", medial_check=0.0)
    unchecked = _trace(field, None, o, d, bracket_only)
    old_hit, old_iterations = _old_medial_trace(field, o, d, bracket_only)
    np.testing.assert_array_equal(np.asarray(unchecked.hit), np.asarray(old_hit))
    np.testing.assert_array_equal(np.asarray(unchecked.iterations), np.asarray(old_iterations))
    np.testing.assert_array_equal(np.asarray(medial.hit), np.asarray(unchecked.hit))


def _lost_counts(name, factors, **tracer_options):
    """{factor: (lost by the old rule, lost by the bracket, unrecoverable)} as boolean masks over the rays; the
    bracket alone (no back-check) unless `tracer_options` say otherwise."""
    tracer_options = {"medial_check": 0.0, **tracer_options}
    scene = scenes.get_scene(name)
    exact = field_from_scene(scene)
    o, d, t_max = rays_toward_bounds(scene.bounds, 1500, seed=3)
    tr = Tracer("medial", epsilon=EPSILON, t_max=t_max, max_iterations=CAP, lanes=0, **tracer_options)
    sphere = _trace(exact, None, o, d, tr.replace(kind="sphere"))
    crossing, _ = _crossing(exact, o, d, sphere)
    entry, exit_ = _first_interval(name, o, d, t_max)
    out = {}
    for factor in factors:
        field = _scaled_field(name, factor)
        new = _trace(field, None, o, d, tr)
        old_hit, _ = _old_medial_trace(field, o, d, tr)
        bound = crossing & _unrecoverable(name, field, o, d, entry, exit_, tr)
        out[factor] = crossing & ~np.asarray(old_hit), crossing & ~np.asarray(new.hit), bound
    return out


# The fast tier keeps the torus (finite M⁺, concave); the sphere and capsule are convex (M⁺ = ∞, so the scaled
# field is the exact one) and the lattice costs as much again: slow tier.
@pytest.mark.parametrize("name", [pytest.param(n, marks=() if n == "torus" else pytest.mark.slow) for n in SCENE_NAMES])
def test_an_overshooting_exterior_medial_head_loses_only_unrecoverable_rays(name):
    for factor, (lost_old, lost_new, bound) in _lost_counts(name, (1.5, 3.0)).items():
        print(f"\n{name} x{factor}: lost old {lost_old.sum()} new {lost_new.sum()} bound {bound.sum()}")
        # Every ray the bracket tracer loses is one no sign test can save (D16), and it loses no ray the old
        # rule kept.
        assert not np.any(lost_new & ~bound)
        assert lost_new.sum() <= bound.sum() and not np.any(lost_new & ~lost_old)


def test_with_the_back_check_an_overshooting_head_still_loses_only_unrecoverable_rays():
    lost_old, lost_new, bound = _lost_counts("torus", (3.0,), medial_check=1.0)[3.0]
    print(f"\ntorus x3 medial_check=1: lost old (unchecked) {lost_old.sum()} new {lost_new.sum()} bound {bound.sum()}")
    assert not np.any(lost_new & ~bound)


def _steep_plane():
    """The half-space z > 1 as a learned field can get it wrong on two heads: Φ exact outside but 2.2× too steep
    inside, and outside a gradient head pointing into the surface with M⁺ = |Φ| + 1, so the medial sphere reaches
    past the plane. Every medial step along an oblique ray lands inside, and every step back by Φ leaves again."""
    def sdf(params, x):
        depth = x[..., 2] - 1.0
        return jnp.where(depth > 0, -2.2 * depth, -depth)

    def medial(params, x):
        phi, vjp = jax.vjp(lambda p: sdf(params, p), x)
        (g,) = vjp(jnp.ones_like(phi))
        return phi, jnp.where(phi[..., None] > 0, -g, g), jnp.abs(phi) + 1.0

    return Field(name="steep-plane", sdf=sdf, medial=medial)


def test_a_ray_that_swings_across_a_learned_surface_until_its_cap_now_hits():
    field = _steep_plane()
    o = jnp.zeros((1, 3))
    d = jnp.asarray([[0.8, 0.0, 0.6]])
    tr = Tracer("medial", epsilon=EPSILON, t_max=10.0, max_iterations=200)
    old_hit, old_iterations = _old_medial_trace(field, o, d, tr)
    assert not bool(old_hit[0]) and int(old_iterations[0]) == 200
    new = trace(field, None, o, d, tr)
    assert bool(new.hit[0])
    # The plane z = 1 meets the ray at t = 1/0.6; ε/cos along it.
    assert abs(float(new.t[0]) - 1.0 / 0.6) < 3 * EPSILON / 0.6
    # Bisection alone would narrow a bracket as wide as t_max to ε in log2(t_max/ε) = 17 halvings (D16: each
    # bracketed evaluation halves the bracket or takes the field's own step); measured: 12 evaluations.
    assert int(new.iterations[0]) <= 2 + int(np.ceil(np.log2(10.0 / EPSILON)))


@pytest.mark.slow
def test_the_lane_pool_equals_the_per_ray_loops_on_bracketed_rays(key):
    """On the torus with M⁺ ×3 many rays bracket; inside starts take the split step's M⁻ branch."""
    field = _scaled_field("torus", 3.0)
    o, d = random_rays(key, 1500, scenes.get_scene("torus").bounds, inside_fraction=0.1)
    assert_lane_pool_equals_loops(field, o, d, Tracer("medial"))


def test_bracketed_tracing_is_jit_able_and_differentiable():
    """Moving the origin along d by δ moves the hit by −δ: dt/do · d = −1 on every hit, bracketed ones included."""
    field = _scaled_field("torus", 3.0)
    o, d, t_max = rays_toward_bounds(scenes.get_scene("torus").bounds, 64, seed=5)
    tr = Tracer("medial", epsilon=EPSILON, t_max=t_max, max_iterations=CAP)

    def depth_sum(origins):
        res = trace(field, None, origins, d, tr)
        return jnp.sum(jnp.where(res.hit, res.t, 0.0)), res.hit

    (_, hit), grad = jax.jit(jax.value_and_grad(depth_sum, has_aux=True))(o)
    hit = np.asarray(hit)
    assert hit.sum() > 10
    along = np.sum(np.asarray(grad) * np.asarray(d), axis=1)
    # The Newton step is clipped to 4ε so that a grazing hit cannot be thrown far, and a clipped step carries no
    # derivative: the property holds where the step from the loop's stopping point stays inside the clip.
    stop = trace(field, None, o, d, tr.replace(refine=False))
    f, g = field.sdf_and_grad(None, o + jnp.where(stop.hit, stop.t, 0.0)[:, None] * d)
    newton = np.abs(np.asarray(f)) / np.maximum(np.abs(np.sum(np.asarray(g) * np.asarray(d), axis=1)), 1e-6)
    unclipped = hit & (newton < 3.9 * EPSILON)
    assert unclipped.sum() >= 0.9 * hit.sum()
    np.testing.assert_allclose(along[unclipped], -1.0, atol=1e-3)
    assert np.all(np.isfinite(np.asarray(grad)))
