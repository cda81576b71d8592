"""The combined medial/backface tracer (`Tracer("medial_backface")`, issue 15 item 5): on analytic scenes whose Φ, M
and b are exact it finds every hit sphere tracing finds, in fewer steps than medial tracing where rays pass
concave parts; where b adds
nothing it is the medial tracer; a ray that starts inside is traced as by the medial tracer; a b step is clipped
to land by t_max, so an infinite b (a half-space has no backfacing point) cannot carry a ray past its hit."""
import jax.numpy as jnp
import numpy as np
import pytest

from dmf.errors import DmfInputError
from dmf.fields import field_from_functions, field_from_scene
from dmf.geometry import scenes
from dmf.render.tracers import Tracer, trace
from dmf.render.views import rays_toward_bounds

# Every scene with exact Φ, M and b (docs/derivations.md D3, D7), and the most its combined tracer's mean
# iterations may be against the medial tracer's on these rays (`python -m benchmarks.tracer_steps --scenes
# sphere capsule torus spheres --cap 400`, two ray sets: 1.006 sphere, 1.022 capsule, 0.93 torus, 0.73
# spheres). On a convex part a b step lands inside where the medial step would have
# landed just short of the surface, and one step back costs what it saved; where the ray passes concave
# parts and gaps (the torus's hole, the lattice) b reaches past the exterior medial spheres.
EXACT = {"sphere": 1.03, "capsule": 1.05, "torus": 0.95, "spheres": 0.8}


def _rays(scene, n=3000, seed=0):
    return rays_toward_bounds(scene.bounds, n, seed)


# The fast tier keeps the concave torus (the case where the combined step differs most); the slow tier all four.
@pytest.mark.parametrize("name", [pytest.param(n, marks=() if n == "torus" else pytest.mark.slow) for n in EXACT])
def test_every_sphere_tracing_hit_is_found_and_concave_scenes_take_fewer_steps(name):
    scene = scenes.get_scene(name)
    field = field_from_scene(scene)
    o, d, t_max = _rays(scene)
    # A generous cap, so sphere tracing's grazing rays reach their hits.
    tracer = Tracer("sphere", t_max=t_max, max_iterations=400)
    st = trace(field, None, o, d, tracer)
    med = trace(field, None, o, d, tracer.replace(kind="medial"))
    both = trace(field, None, o, d, tracer.replace(kind="medial_backface"))
    # Rays that cross the surface at a clear angle: a ray that passes within ε of the surface without entering it
    # is a "hit" for sphere tracing only (its ε-halo), not a surface the larger steps skip.
    normal = np.asarray(field.normal(None, o + jnp.where(st.hit, st.t, 0.0)[:, None] * d))
    cosine = np.abs(np.sum(normal * np.asarray(d), axis=1))
    crossing = np.asarray(st.hit) & (cosine > 0.05)
    assert crossing.sum() > 500
    assert np.all(np.asarray(both.hit)[crossing]), f"{(~np.asarray(both.hit)[crossing]).sum()} crossings missed"
    # Both stop within ε of the surface, which is ε/cos along a ray meeting it at that angle.
    gap = np.abs(np.asarray(both.t)[crossing] - np.asarray(st.t)[crossing])
    assert np.all(gap <= 3 * tracer.epsilon / cosine[crossing]), float(np.max(gap))
    # No hit where sphere tracing misses, beyond ε-halo rays it stopped short of by its cap.
    extra = np.asarray(both.hit & ~st.hit)
    assert np.all(np.asarray(st.iterations)[extra] == 400)
    # A trajectory is not monotone in its steps, so this is a measured property of these scenes, not a theorem.
    assert float(jnp.mean(both.iterations)) <= EXACT[name] * float(jnp.mean(med.iterations))


def _sphere_with(bdf):
    scene = scenes.get_scene("sphere")
    return scene, field_from_functions("sphere-weak-b", scene.sdf, bdf=bdf, medial=scene.medial)


@pytest.mark.slow
@pytest.mark.parametrize("weak", ["half", "nan"])
def test_a_b_below_the_medial_step_gives_the_medial_tracer(weak):
    # b = Φ/2 is a valid (weak) bound that never beats the medial step (≥ |Φ|); a NaN b is no bound at all.
    # Either way every step is the medial tracer's, so the traces are the same.
    scene, field = _sphere_with((lambda x: 0.5 * scene.sdf(x)) if weak == "half"
                                else (lambda x: jnp.full(x.shape[:-1], jnp.nan)))
    o, d, t_max = _rays(scene, n=1000, seed=1)
    tracer = Tracer("medial", t_max=t_max, max_iterations=200, medial_check=0.0)  # the combined step has no check
    med = trace(field, None, o, d, tracer)
    both = trace(field, None, o, d, tracer.replace(kind="medial_backface"))
    assert int(jnp.sum(med.hit)) > 200
    np.testing.assert_array_equal(np.asarray(both.hit), np.asarray(med.hit))
    np.testing.assert_array_equal(np.asarray(both.iterations), np.asarray(med.iterations))
    # The same steps; the compiled programs differ, so their float32 rounding may, by a few ulps.
    np.testing.assert_allclose(np.asarray(both.t), np.asarray(med.t), rtol=1e-6, atol=1e-6)


@pytest.mark.slow
def test_rays_that_start_inside_are_traced_as_by_the_medial_tracer():
    # Inside a scene b = Φ: for the complement's march it bounds nothing, so the combined tracer is medial's.
    for name in ("torus", "spheres"):
        scene = scenes.get_scene(name)
        field = field_from_scene(scene)
        o, d, t_max = _rays(scene, n=2000, seed=2)
        lo, hi = (np.asarray(b) for b in scene.bounds)
        inside_start = np.asarray(scene.sdf(o)) < 0
        # Origins on the solid: points sphere tracing finds from outside, pushed in by half a percent of the size.
        st = trace(field, None, o, d, Tracer("sphere", t_max=t_max, max_iterations=400))
        x = o + (st.t + 0.005 * float(np.max(hi - lo)))[:, None] * d
        x = jnp.where(st.hit[:, None], x, o)
        inside = np.asarray(scene.sdf(x)) < 0
        assert inside.sum() > 300 and not inside_start.any()
        tracer = Tracer("medial", t_max=t_max, max_iterations=200, medial_check=0.0)  # the combined step has no check
        xi, di = x[inside], d[inside]
        med = trace(field, None, xi, di, tracer)
        both = trace(field, None, xi, di, tracer.replace(kind="medial_backface"))
        np.testing.assert_array_equal(np.asarray(both.hit), np.asarray(med.hit))
        np.testing.assert_array_equal(np.asarray(both.iterations), np.asarray(med.iterations))
        np.testing.assert_allclose(np.asarray(both.t), np.asarray(med.t), rtol=1e-6, atol=1e-6)


def test_an_infinite_b_is_clipped_to_land_by_t_max():
    # The half-space z < 0 has no backfacing point from above it: b = ∞ there, exactly, and M = ∞ on both sides.
    field = field_from_functions("half-space", lambda x: x[..., 2],
                                 bdf=lambda x: jnp.where(x[..., 2] > 0, jnp.inf, x[..., 2]),
                                 medial=lambda x: jnp.full(x.shape[:-1], jnp.inf))
    n = 64
    angles = np.linspace(0.2, 1.4, n)  # downward rays at 11°–80° below the horizon, from z = 1
    o = jnp.asarray(np.stack([np.zeros(n), np.zeros(n), np.ones(n)], 1), jnp.float32)
    d = jnp.asarray(np.stack([np.cos(angles), np.zeros(n), -np.sin(angles)], 1), jnp.float32)
    t_true = 1.0 / np.sin(angles)
    t_max = 3.0
    out = trace(field, None, o, d, Tracer("medial_backface", t_max=t_max, max_iterations=200))
    reach = t_true < t_max - 1e-3
    assert 10 < reach.sum() < n
    np.testing.assert_array_equal(np.asarray(out.hit)[reach], True)
    np.testing.assert_allclose(np.asarray(out.t)[reach], t_true[reach], rtol=1e-4)
    assert not np.asarray(out.hit)[t_true > t_max + 1e-3].any()


def test_the_combined_tracer_needs_both_fields():
    o, d = jnp.asarray([[0.0, 0.0, 3.0]]), jnp.asarray([[0.0, 0.0, -1.0]])
    for name in ("box", "gears"):  # b, but no medial field
        with pytest.raises(DmfInputError, match="provides no medial"):
            trace(field_from_scene(scenes.get_scene(name)), None, o, d, "medial_backface")
    no_bdf = field_from_functions("ball", lambda x: jnp.linalg.norm(x, axis=-1) - 1.0,
                                  medial=lambda x: jnp.full(x.shape[:-1], 1.0))
    with pytest.raises(DmfInputError, match="provides no bdf"):
        trace(no_bdf, None, o, d, "medial_backface")


@pytest.mark.slow
def test_a_wrong_interior_medial_field_still_finds_every_hit():
    # M⁻ = ∞ on the sphere (the truth is R): every step back after an overshoot leaves the solid, past the entry.
    # The next forward steps and the bracket (a step never reaches a point already known to be on the other
    # side) still bring each ray to its hit, as the learned heads' errors must be survived.
    scene = scenes.get_scene("sphere")
    field = field_from_functions("sphere-wrong-inner-M", scene.sdf, bdf=scene.bdf,
                                 medial=lambda x: jnp.full(x.shape[:-1], jnp.inf))
    o, d, t_max = _rays(scene, n=2000, seed=3)
    st = trace(field, None, o, d, Tracer("sphere", t_max=t_max, max_iterations=400))
    both = trace(field, None, o, d, Tracer("medial_backface", t_max=t_max, max_iterations=100))
    assert int(jnp.sum(st.hit)) > 1000
    np.testing.assert_array_equal(np.asarray(both.hit), np.asarray(st.hit))
    hit = np.asarray(st.hit)
    np.testing.assert_allclose(np.asarray(both.t)[hit], np.asarray(st.t)[hit], atol=1e-3)
    assert int(jnp.max(both.iterations)) < 100
