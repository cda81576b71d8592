"""Tracers against exact ray intersections on analytic scenes, step counts, and NaN-safety."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from dmf.fields import Field, field_from_functions, field_from_scene
from dmf.geometry import scenes
from dmf.render.tracers import TRACERS, Tracer, medial_step, trace, tracer_parts
from tracing_testing import (EXACT, random_tiny_network_params, assert_lane_pool_equals_loops, exact_sdf64, exact_sphere, exact_spheres, random_rays,
                             reference_trace, unambiguous)

CASES = [(s, t) for s in ("sphere", "torus", "box", "spheres") for t in TRACERS
         if not (s == "box" and t in ("medial", "medial_backface"))]  # the box has no medial field


@pytest.mark.parametrize("scene_name,kind", CASES)
def test_tracers_match_exact_intersections(scene_name, kind, key):
    scene = scenes.get_scene(scene_name)
    field = field_from_scene(scene)
    o, d = random_rays(key, 256, scene.bounds, inside_fraction=0.1)
    t_exact = EXACT[scene_name](o, d)
    keep = unambiguous(scene_name, o, d, t_exact)
    assert keep.mean() > 0.8
    res = jax.jit(trace, static_argnums=(0, 4))(field, None, jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32),
                                                Tracer(kind, epsilon=1e-5, t_max=10.0, max_iterations=3000))
    hit = np.asarray(res.hit)
    exact_hit = np.isfinite(t_exact)
    assert exact_hit[keep].mean() > 0.2 and (~exact_hit[keep]).mean() > 0.05  # both cases exercised
    np.testing.assert_array_equal(hit[keep], exact_hit[keep])
    both = keep & exact_hit
    err = np.abs(np.asarray(res.t, np.float64)[both] - t_exact[both])
    assert err.max() < 1e-3, f"{scene_name}/{kind}: depth error {err.max():.2e}"
    # Hit positions lie on the surface; normals are unit and agree with the exact gradient.
    p = np.asarray(res.position, np.float64)[both]
    assert np.abs(exact_sdf64(scene_name, p)).max() < 1e-3
    n = np.asarray(res.normal)[both]
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-4)
    for name in ("t", "position", "normal"):
        arr = np.asarray(getattr(res, name))
        assert not np.isnan(arr).any()


def test_inside_origin_finds_exit_point():
    field = field_from_scene(scenes.get_scene("sphere"))
    o = jnp.zeros((3, 3))
    d = jnp.eye(3)
    for kind in TRACERS:
        res = trace(field, None, o, d, Tracer(kind, t_max=4.0, max_iterations=200))
        np.testing.assert_allclose(np.asarray(res.t), 1.0, atol=1e-4)
        np.testing.assert_allclose(np.asarray(res.normal), np.eye(3), atol=1e-3)


@pytest.mark.slow  # a speed property; the backface tracer's hits are checked by the exact-intersection test
def test_backface_takes_fewer_iterations_than_sphere_on_spheres(key):
    from dmf.render import render
    from dmf.render.camera import orbit

    field = field_from_scene(scenes.get_scene("spheres"))
    cam = orbit(25.0, 20.0, 5.5, width=48)
    means = {}
    for kind in ("sphere", "backface"):
        im = render(field, None, cam, Tracer(kind, epsilon=1e-4, t_max=12.0, max_iterations=200))
        means[kind] = float(np.asarray(im.iterations).mean())
        hit_fraction = float(np.asarray(im.hit).mean())
        assert 0.3 < hit_fraction < 0.95
    assert means["backface"] < 0.9 * means["sphere"], means


def test_iteration_counts_on_a_plane():
    """Closed forms on the plane z = 1.25 (outside below), values exact in float32. Sphere tracing head-on: 2
    evaluations (the step, then |Φ| < ε at the hit). Relaxed: the first ω·r = 2.0 step overshoots by 0.75 and is
    accepted exactly at the boundary of the reject rule (ω r = r + |r′|), then steps back by Φ: 3. A ray parallel
    to the plane steps 1.25 at a time: evaluations at t = 0, 1.25, 2.5, 3.75, then t > t_max = 4."""
    plane = field_from_functions("plane", lambda x: 1.25 - x[..., 2])
    o = jnp.zeros((1, 3))
    d = jnp.array([[0.0, 0.0, 1.0]])
    assert int(trace(plane, None, o, d, Tracer("sphere")).iterations[0]) == 2
    relaxed = trace(plane, None, o, d, Tracer("relaxed"))
    assert int(relaxed.iterations[0]) == 3 and abs(float(relaxed.t[0]) - 1.25) < 1e-6
    along = jnp.array([[1.0, 0.0, 0.0]])
    far = trace(plane, None, o, along, Tracer("sphere", t_max=4.0, max_iterations=50))
    assert not bool(far.hit[0]) and int(far.iterations[0]) == 4
    capped = trace(plane, None, o, along, Tracer("sphere", t_max=100.0, max_iterations=7))
    assert int(capped.iterations[0]) == 7


def _overclaiming_field():
    """A sphere (r = 0.5) and, behind it along +x, a wall x ∈ [0.99, 1.01]; the medial function claims every
    sphere is 1 larger than |Φ| (an overshooting learned M). A ray skimming the top of the sphere towards
    the wall then takes a medial step straight through the wall."""
    def sdf(params, x):
        ball = jnp.linalg.norm(x, axis=-1) - 0.5
        shape = (1,) * (x.ndim - 1) + (3,)
        q = jnp.abs(x - jnp.array([1.0, 0.0, 0.0]).reshape(shape)) - jnp.array([0.01, 1.0, 1.0]).reshape(shape)
        wall = jnp.linalg.norm(jnp.maximum(q, 0.0), axis=-1) + jnp.minimum(jnp.max(q, axis=-1), 0.0)
        return jnp.minimum(ball, wall)

    def medial(params, x):
        phi, vjp = jax.vjp(lambda p: sdf(params, p), x)
        (g,) = vjp(jnp.ones_like(phi))
        return phi, g, jnp.abs(phi) + 1.0

    return Field(name="overclaiming", sdf=sdf, medial=medial)


def test_medial_check_stops_an_overshooting_sphere_from_tunnelling():
    field = _overclaiming_field()
    o = jnp.array([[-2.0, 0.51, 0.0]])
    d = jnp.array([[1.0, 0.0, 0.0]])
    kw = dict(epsilon=1e-4, t_max=12.0, max_iterations=400)
    sphere = trace(field, None, o, d, Tracer("sphere", **kw))
    assert bool(sphere.hit[0]) and abs(float(sphere.t[0]) - 2.99) < 1e-3  # the wall's front face
    trusting = trace(field, None, o, d, Tracer("medial", medial_check=0.0, **kw))
    assert not bool(trusting.hit[0])  # tunnelled through the wall
    for retry in (0.0, 0.5):  # a rejected step falls back to the plain step, or is retried at half its length
        checked = trace(field, None, o, d, Tracer("medial", medial_check=1.0, medial_retry=retry, **kw))
        assert bool(checked.hit[0]) and abs(float(checked.t[0]) - 2.99) < 1e-3, retry


def test_medial_check_changes_nothing_where_the_medial_field_is_exact(key):
    """On the torus with its exact M, the back-check keeps the hits and depths of plain medial tracing."""
    scene = scenes.get_scene("torus")
    field = field_from_scene(scene)
    o, d = random_rays(key, 256, scene.bounds)
    o, d = jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32)
    kw = dict(epsilon=1e-5, t_max=10.0, max_iterations=3000)
    plain = trace(field, None, o, d, Tracer("medial", medial_check=0.0, **kw))
    checked = trace(field, None, o, d, Tracer("medial", medial_check=1.0, medial_retry=0.5, **kw))
    np.testing.assert_array_equal(np.asarray(checked.hit), np.asarray(plain.hit))
    h = np.asarray(plain.hit)
    assert h.mean() > 0.2
    np.testing.assert_allclose(np.asarray(checked.t)[h], np.asarray(plain.t)[h], atol=1e-3)


def test_cone_hits_a_ray_that_passes_within_its_footprint():
    """A ray passing 0.01 above the unit sphere misses with a fixed ε and hits once ε + cone·t exceeds 0.01 at
    the closest approach (t = 2). Not the backface tracer: outside, b is the tangent length (0.14 there), not
    a distance, so a footprint test on b does not apply."""
    field = field_from_scene(scenes.sphere(1.0))
    o = jnp.array([[-2.0, 1.01, 0.0]])
    d = jnp.array([[1.0, 0.0, 0.0]])
    for kind in ("sphere", "relaxed", "enhanced", "medial"):
        kw = dict(epsilon=1e-4, t_max=6.0, max_iterations=500)
        assert not bool(trace(field, None, o, d, Tracer(kind, **kw)).hit[0]), kind
        wide = trace(field, None, o, d, Tracer(kind, cone=0.01, **kw))
        assert bool(wide.hit[0]) and 1.5 < float(wide.t[0]) < 2.5, kind


def test_backface_step_back_that_leaves_by_rounding_is_a_hit():
    """Three camera rays of bdf_table's Spheres view (256², float32) whose step back from inside landed a
    rounding error outside, where b (the tangent length) is ≫ ε: they stepped in and out until the cap of
    1000. Now they hit at the exact intersection within a few iterations."""
    field = field_from_scene(scenes.get_scene("spheres"))
    o = jnp.asarray([[4.8420491218566895, 3.5247232913970947, 8.386674880981445]] * 3, jnp.float32)
    d = jnp.asarray([[-0.5974643230438232, -0.22750058770179749, -0.768947184085846],
                     [-0.5180099606513977, -0.24028079211711884, -0.820932924747467],
                     [-0.5591694712638855, -0.2665928900241852, -0.7850209474563599]], jnp.float32)
    res = trace(field, None, o, d, Tracer("backface", epsilon=1e-4, t_max=20.0, max_iterations=1000))
    assert bool(np.all(np.asarray(res.hit))) and int(np.max(np.asarray(res.iterations))) < 50
    t_exact = exact_spheres(np.asarray(o, np.float64), np.asarray(d, np.float64))
    np.testing.assert_allclose(np.asarray(res.t, np.float64), t_exact, atol=1e-3)


# The fast tier checks the lane pool on the sphere and medial tracers (the two state machines every other
# one is a variant of); the slow tier on all of them.
@pytest.mark.parametrize("tracer", [
    pytest.param(t, marks=() if t.kind in ("sphere", "medial") and t.medial_check else pytest.mark.slow,
                 id=t.kind + ("" if t.medial_check else "_unchecked"))
    for t in (Tracer("sphere"), Tracer("relaxed"), Tracer("enhanced"), Tracer("auto_relaxed"), Tracer("backface"),
              Tracer("medial", medial_check=0.0), Tracer("medial"))])
def test_lane_pool_matches_per_ray_loops(tracer, key):
    """The lane pool (refills from the ray queue, then shrinks 600 → 75 lanes) against one vmapped while loop
    per ray: the same per-ray state machine, so the same hits, depths and iteration counts."""
    scene = scenes.get_scene("torus")
    o, d = random_rays(key, 1500, scene.bounds, inside_fraction=0.1)
    assert_lane_pool_equals_loops(field_from_scene(scene), o, d, tracer)


# ---- NaN safety --------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=None)
def _adversarial_field(mode):
    """Fields that break naive tracers: a zero gradient, M < |Φ|, M = ∞ / NaN, and a gradient head pointing
    the wrong way (which makes the naive discriminant negative)."""
    base = lambda x: jnp.linalg.norm(x, axis=-1) - 0.5  # noqa: E731

    def medial(params, x):
        phi = base(x)
        g = x
        if mode == "zero_grad":
            g = jnp.zeros_like(x)
        m = jnp.where(phi < 0, 0.5, jnp.inf)
        if mode == "small_m":
            m = 0.1 * jnp.abs(phi)
        if mode == "nan_m":
            m = jnp.full_like(phi, jnp.nan)
        if mode == "flipped":
            g = -x * 3.0
            m = jnp.abs(phi) * 5.0
        return phi, g, m

    sdf = (lambda params, x: jnp.zeros(x.shape[:-1])) if mode == "flat" else (lambda params, x: base(x))
    return Field(name=f"adversarial:{mode}", sdf=sdf, medial=medial, bdf=lambda params, x: base(x))


vec3 = st.tuples(*[st.floats(-3, 3, allow_nan=False, width=32)] * 3)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(origin=vec3, direction=vec3, mode=st.sampled_from(["zero_grad", "small_m", "nan_m", "flipped", "flat", "none"]),
       kind=st.sampled_from(TRACERS))
def test_tracers_never_nan(origin, direction, mode, kind):
    d = np.asarray(direction, np.float32)
    if np.linalg.norm(d) < 1e-3:
        d = np.array([0, 0, 1], np.float32)
    d = d / np.linalg.norm(d)
    field = _adversarial_field(mode)
    res = trace(field, None, jnp.asarray([origin], jnp.float32), jnp.asarray([d]), Tracer(kind, max_iterations=64))
    for name in ("position", "normal", "iterations"):
        assert not np.isnan(np.asarray(getattr(res, name))).any(), name
    assert not np.isnan(np.asarray(res.t)).any()
    assert 1 <= int(res.iterations[0]) <= 64


# XLA on CPU flushes subnormals to zero, so a subnormal Φ would "step" 0 < |Φ|: not a tracer property.
finite = st.floats(-1e3, 1e3, allow_nan=False, allow_subnormal=False, width=32)


@settings(max_examples=200, deadline=None)
@given(phi=finite, g=st.tuples(finite, finite, finite), m=st.one_of(finite, st.just(float("inf")), st.just(float("nan"))),
       d=st.tuples(finite, finite, finite))
def test_medial_step_finite_and_at_least_phi(phi, g, m, d):
    d = np.asarray(d, np.float32)
    d = d / np.linalg.norm(d) if np.linalg.norm(d) > 1e-3 else np.array([1, 0, 0], np.float32)
    step = float(medial_step(jnp.float32(phi), jnp.asarray(g, jnp.float32), jnp.float32(m), jnp.asarray(d), 40.0))
    assert np.isfinite(step)
    assert step >= abs(np.float32(phi)) * (1 - 1e-6)


def test_medial_scale_is_the_step_of_a_sphere_with_a_scaled_excess(key):
    """scale s on M − |Φ| is the same step as the medial radius |Φ| + s·(M − |Φ|)."""
    k1, k2, k3, k4 = jax.random.split(key, 4)
    phi = jax.random.uniform(k1, (256,), minval=-0.5, maxval=0.5)
    g = jax.random.normal(k2, (256, 3))
    m = jnp.abs(phi) + jax.random.uniform(k3, (256,), maxval=2.0)
    d = jax.random.normal(k4, (256, 3))
    d = d / jnp.linalg.norm(d, axis=1, keepdims=True)
    scaled = medial_step(phi, g, m, d, 40.0, 0.6)
    shrunk = medial_step(phi, g, jnp.abs(phi) + 0.6 * (m - jnp.abs(phi)), d, 40.0)
    np.testing.assert_allclose(np.asarray(scaled), np.asarray(shrunk), rtol=1e-5, atol=1e-6)
    assert bool(jnp.all(scaled <= medial_step(phi, g, m, d, 40.0) + 1e-6))


def test_medial_step_is_the_exit_of_the_medial_sphere(key):
    """Against the textbook β + sqrt(β² − ‖a‖² + M²) in float64 on random well-conditioned inputs."""
    k1, k2, k3, k4 = jax.random.split(key, 4)
    n = 200
    phi = np.asarray(jax.random.uniform(k1, (n,), minval=-1, maxval=1), np.float64)
    g = np.asarray(jax.random.normal(k2, (n, 3)), np.float64)
    m = np.abs(phi) + np.asarray(jax.random.uniform(k3, (n,), maxval=2), np.float64)
    d = np.asarray(jax.random.normal(k4, (n, 3)), np.float64)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    gh = g / np.linalg.norm(g, axis=1, keepdims=True)
    a = -(m - np.abs(phi))[:, None] * np.sign(phi)[:, None] * gh  # x − c
    beta = -np.sum(a * d, -1)
    want = np.maximum(beta + np.sqrt(beta ** 2 - np.sum(a * a, -1) + m ** 2), np.abs(phi))
    got = np.asarray(medial_step(jnp.asarray(phi, jnp.float32), jnp.asarray(g, jnp.float32),
                                 jnp.asarray(m, jnp.float32), jnp.asarray(d, jnp.float32), 40.0))
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)


# ---- a tiny trained network: medial tracing agrees with sphere tracing -------------------------------

def _hidden(layers, h, beta, drop_last):
    names = sorted(layers, key=lambda k: int(k.split("_")[1]))
    if drop_last:
        names = names[:-1]
    for name in names:
        h = jax.nn.softplus(beta * (h @ layers[name]["w"] + layers[name]["b"][None, :])) / beta
    return h


@pytest.fixture(scope="module")
def tiny_sphere_network():
    """A small dmf.model.network fitted to a sphere of radius 0.35: its random backbone and head hidden layers are kept
    as features and every head's output layer is solved by ridge least squares (seconds, unlike an optimiser on
    this shared CPU). Targets: Φ, the gradient head = x/|x|, M⁻ = R inside, M⁺ = 0.99·cap outside (the true M⁺
    of a sphere is ∞)."""
    from dmf.model import network

    config = network.NetworkConfig(fourier_features=0, width=64, depth=2, head_width=64, head_depth=1,
                                   exterior_cap=3.0, softplus_beta=10.0)
    params = network.init(jax.random.PRNGKey(0), config)
    x = np.asarray(jax.random.uniform(jax.random.PRNGKey(1), (4096, 3), minval=-0.7, maxval=0.7), np.float64)
    phi = np.linalg.norm(x, axis=-1) - 0.35
    beta = float(params["constants"]["softplus_beta"])
    h = _hidden(params["backbone"], jnp.asarray(x, jnp.float32), beta, drop_last=False)
    # dmf.model.network's medial heads predict a radius h (M = smooth max(h, |Φ|)): h⁻ = softplus(z⁻), h⁺ = cap·σ(z⁺).
    targets = {
        "sdf": phi[:, None],
        "grad": x / np.linalg.norm(x, axis=-1, keepdims=True),
        "medial_inner": np.full((len(x), 1), np.log(np.expm1(0.35))),
    }
    heads = dict(params["heads"])
    for name, target in targets.items():
        layers = dict(heads[name])
        feats = np.asarray(_hidden(layers, h, beta, drop_last=True), np.float64)
        a = np.concatenate([feats, np.ones((len(feats), 1))], 1)
        w = np.linalg.solve(a.T @ a + 1e-6 * np.eye(a.shape[1]), a.T @ target)
        last = sorted(layers, key=lambda k: int(k.split("_")[1]))[-1]
        layers[last] = {"w": jnp.asarray(w[:-1], jnp.float32), "b": jnp.asarray(w[-1], jnp.float32)}
        heads[name] = layers
    outer = dict(heads["medial_outer"])
    last = sorted(outer, key=lambda k: int(k.split("_")[1]))[-1]
    outer[last] = {"w": jnp.zeros_like(outer[last]["w"]), "b": jnp.full_like(outer[last]["b"], 4.6)}
    heads["medial_outer"] = outer
    params = dict(params, heads=heads)
    fit = np.asarray(network.apply(params, jnp.asarray(x, jnp.float32)).sdf)
    assert np.abs(fit - phi).mean() < 0.02  # it is a sphere-like field, not noise
    return params


def test_medial_tracing_matches_sphere_tracing_on_a_network(tiny_sphere_network):
    from dmf.fields import field_from_network
    from dmf.render.camera import camera_rays, orbit

    field = field_from_network()
    cam = orbit(30.0, 15.0, 1.6, width=24)
    o, d = camera_rays(cam)
    ref = trace(field, tiny_sphere_network, o, d, Tracer("sphere", epsilon=1e-5, max_iterations=300))
    med = trace(field, tiny_sphere_network, o, d, Tracer("medial", epsilon=1e-5, max_iterations=300))
    hr, hm = np.asarray(ref.hit), np.asarray(med.hit)
    assert 0.1 < hr.mean() < 0.9
    # A grazing silhouette ray may differ; everything else must agree.
    assert (hr == hm).mean() > 0.99
    # Away from grazing incidence the two stop within ε/cos of the same root.
    facing = np.abs(np.sum(np.asarray(ref.normal) * np.asarray(d), -1)) > 0.2
    both = hr & hm & facing
    assert both.sum() > 50
    np.testing.assert_allclose(np.asarray(med.t)[both], np.asarray(ref.t)[both], atol=1e-3)
    assert np.asarray(med.iterations)[both].mean() < np.asarray(ref.iterations)[both].mean()


# ---- the dmf trace command -----------------------------------------------------------------------------

def test_trace_command_on_a_scene_matches_closed_form(tmp_path, key):
    from dmf.atomic import load_npz
    from dmf.cli import main

    o, d = random_rays(key, 64, scenes.get_scene("sphere").bounds)
    np.save(tmp_path / "rays.npy", np.concatenate([o, d], 1))
    assert main(["trace", "--scene", "sphere", "--tracer", "enhanced", "--rays", str(tmp_path / "rays.npy"),
                 "--out", str(tmp_path / "o.npz"), "--max-iterations", "500", "--epsilon", "1e-5"]) == 0
    out = load_npz(tmp_path / "o.npz")
    assert set(out) == {"t", "hit", "position", "normal", "iterations"}
    t_exact = exact_sphere(o, d)
    keep = unambiguous("sphere", o, d, t_exact)
    np.testing.assert_array_equal(out["hit"][keep], np.isfinite(t_exact)[keep])
    both = keep & out["hit"]
    np.testing.assert_allclose(out["t"][both], t_exact[both], atol=1e-3)


def test_trace_command_maps_model_coordinates(tmp_path, tiny_sphere_network):
    """A model stored with a normalisation: rays in mesh units go in, t and positions come back in mesh units."""
    from dmf.atomic import load_npz
    from dmf.cli import main
    from dmf.fields import field_from_network
    from dmf.model.model_io import save_model

    center, scale = np.array([10.0, -2.0, 3.0]), 0.25  # normalised = (x − center)·scale
    save_model(tmp_path / "model", tiny_sphere_network,
               {"normalization": {"center": center.tolist(), "scale": scale}})
    o_n = np.array([[0.0, 0.0, -1.5], [0.1, 0.05, -1.5], [0.0, 1.0, -1.5]])
    d = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    np.save(tmp_path / "rays.npy", np.concatenate([o_n / scale + center, d], 1))
    assert main(["trace", "--model", str(tmp_path / "model"), "--tracer", "sphere", "--rays",
                 str(tmp_path / "rays.npy"), "--out", str(tmp_path / "o.npz"), "--epsilon", "1e-5",
                 "--max-iterations", "300"]) == 0
    out = load_npz(tmp_path / "o.npz")
    ref = trace(field_from_network(), tiny_sphere_network, jnp.asarray(o_n, jnp.float32), jnp.asarray(d, jnp.float32),
                Tracer("sphere", epsilon=1e-5, max_iterations=300, t_max=4.0))
    np.testing.assert_array_equal(out["hit"], np.asarray(ref.hit))
    assert out["hit"][:2].all() and not out["hit"][2]
    np.testing.assert_allclose(out["t"][:2], np.asarray(ref.t)[:2] / scale, rtol=1e-4)
    np.testing.assert_allclose(out["position"][:2], np.asarray(ref.position)[:2] / scale + center, atol=1e-3)


def test_trace_command_rejects_bad_rays(tmp_path, capsys):
    from dmf.cli import main

    np.save(tmp_path / "r5.npy", np.ones((4, 5)))
    np.save(tmp_path / "nonunit.npy", np.ones((4, 6)))
    for name in ("r5.npy", "nonunit.npy", "missing.npy"):
        assert main(["trace", "--scene", "sphere", "--tracer", "sphere", "--rays", str(tmp_path / name),
                     "--out", str(tmp_path / "o.npz")]) == 2
    assert not (tmp_path / "o.npz").exists()
    assert "Traceback" not in capsys.readouterr().err


# ---- the fast path (issue 13 item 6) equals the previous one --------------------------------------------

def _assert_same_trace(fast, slow, one_step_apart: float = 0.0):
    """The same hits, iterations, depths, normals and positions. With ``one_step_apart`` > 0, that share of the
    rays may stop one iteration apart (then only their depth is compared, to 1e-4): two programs that fuse a
    network's sums differently round Φ differently, and a ray whose Φ lands within rounding of ε stops one
    step earlier in one of them."""
    np.testing.assert_array_equal(np.asarray(fast.hit), np.asarray(slow.hit))
    steps = np.asarray(fast.iterations).astype(np.int64) - np.asarray(slow.iterations)
    apart = steps != 0
    assert np.all(np.abs(steps) <= (1 if one_step_apart else 0)) and apart.mean() <= one_step_apart, steps[apart]
    h = np.asarray(slow.hit)
    np.testing.assert_array_equal(np.isinf(np.asarray(fast.t)), ~h)
    same = ~apart
    np.testing.assert_allclose(np.asarray(fast.t)[h & apart], np.asarray(slow.t)[h & apart], atol=1e-4)
    np.testing.assert_allclose(np.asarray(fast.t)[h & same], np.asarray(slow.t)[h & same], atol=1e-5)
    np.testing.assert_allclose(np.asarray(fast.normal)[same], np.asarray(slow.normal)[same], atol=1e-4)
    np.testing.assert_allclose(np.asarray(fast.position)[same], np.asarray(slow.position)[same], atol=1e-5)


@pytest.fixture(scope="module")
def random_tiny_network():
    return random_tiny_network_params()


def test_network_medial_split_equals_apply(random_tiny_network):
    from dmf.model import network

    x = jax.random.uniform(jax.random.PRNGKey(0), (500, 3), minval=-1.0, maxval=1.0)
    out = network.apply(random_tiny_network, x)
    phi, g, m_out, features = network.apply_medial_outside(random_tiny_network, x)
    m_in = network.medial_inner_from_features(random_tiny_network, features, phi)
    for a, b in ((phi, out.sdf), (g, out.grad), (m_out, out.medial_outer), (m_in, out.medial_inner)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)


@pytest.mark.slow
@pytest.mark.parametrize("tracer", [Tracer("sphere"), Tracer("medial", medial_check=0.0), Tracer("medial")],
                         ids=["sphere", "medial_unchecked", "medial_check"])
def test_fast_path_equals_the_reference_on_a_random_network(tracer, random_tiny_network):
    """Rays from random points in a box (about half start inside, so the lane pool evaluates M⁻ on some
    steps and not on others), through the lane pool and the chunked final step (groups of 128 rays, the
    last part-filled), against `reference_trace`: same hits and iterations, depths within 1e-5."""
    from dmf.fields import field_from_network
    from dmf.render.tracers import trace_chunked

    field = field_from_network()
    k1, k2 = jax.random.split(jax.random.PRNGKey(5))
    o = jax.random.uniform(k1, (1000, 3), minval=-1.0, maxval=1.0)
    d = jax.random.normal(k2, (1000, 3))
    d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
    tr = tracer.replace(epsilon=1e-4, t_max=4.0, max_iterations=100, lanes=256)
    fast = trace_chunked(field, random_tiny_network, o, d, tr, chunk_size=128)
    ref = reference_trace(field, random_tiny_network, o, d, tr)
    h = np.asarray(ref.hit)
    assert 0.2 < h.mean() < 0.98
    inside = np.asarray(field.sdf(random_tiny_network, o)) < 0
    assert 0.1 < inside.mean() < 0.9
    _assert_same_trace(fast, ref)
    unchunked = trace(field, random_tiny_network, o, d, tr)
    _assert_same_trace(unchunked, ref)


@pytest.mark.slow
def test_fast_medial_path_equals_the_reference_on_camera_rays(tiny_sphere_network):
    """Camera rays all start outside: the lane pool never evaluates the M⁻ head, and nothing changes."""
    from dmf.fields import field_from_network
    from dmf.render.camera import camera_rays, orbit
    from dmf.render.tracers import trace_chunked

    field = field_from_network()
    o, d = camera_rays(orbit(30.0, 15.0, 1.6, width=32))
    tr = Tracer("medial", epsilon=1e-5, max_iterations=300, lanes=512)
    fast = trace_chunked(field, tiny_sphere_network, o, d, tr)
    ref = reference_trace(field, tiny_sphere_network, o, d, tr)
    assert 0.1 < np.asarray(ref.hit).mean() < 0.9
    _assert_same_trace(fast, ref, one_step_apart=0.005)  # 2 of 1024 rays on an AMD EPYC host


@pytest.mark.slow
@pytest.mark.parametrize("kind", TRACERS)
def test_fast_path_equals_the_reference_on_a_scene(kind, key):
    from dmf.render.tracers import trace_chunked

    scene = scenes.get_scene("torus")
    field = field_from_scene(scene)
    o, d = random_rays(key, 700, scene.bounds, inside_fraction=0.1)
    o, d = jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32)
    ref = reference_trace(field, None, o, d, Tracer(kind, epsilon=1e-5, t_max=10.0, max_iterations=300))
    for lanes in (300, 0):
        tr = Tracer(kind, epsilon=1e-5, t_max=10.0, max_iterations=300, lanes=lanes)
        _assert_same_trace(trace_chunked(field, None, o, d, tr, chunk_size=256), ref)


@pytest.mark.slow  # a speed property; its hits are checked by the exact-intersection test
def test_auto_relaxed_keeps_sphere_tracings_hits_in_fewer_steps(key):
    """Auto-relaxed tracing (Bán & Valasek 2023) on the analytic scenes: every ray that sphere tracing hits,
    it hits at the same depth, and it misses no more; along a ray grazing a plane, where sphere tracing
    crawls (each step shrinks by the sine of the angle), its slope estimate lengthens the steps towards 2×."""
    for name in ("torus", "spheres"):  # (every scene's exact intersections: test_tracers_match_exact_intersections)
        scene = scenes.get_scene(name)
        field = field_from_scene(scene)
        o, d = random_rays(key, 256, scene.bounds, inside_fraction=0.1)
        o, d = jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32)
        kw = dict(epsilon=1e-5, t_max=10.0, max_iterations=3000)
        plain = trace(field, None, o, d, Tracer("sphere", **kw))
        auto = trace(field, None, o, d, Tracer("auto_relaxed", **kw))
        h = np.asarray(plain.hit)
        assert h.any(), name
        np.testing.assert_array_equal(np.asarray(auto.hit)[h], True, err_msg=name)
        np.testing.assert_allclose(np.asarray(auto.t)[h], np.asarray(plain.t)[h], atol=1e-3, err_msg=name)
        assert np.asarray(auto.iterations).mean() < np.asarray(plain.iterations).mean(), name
    plane = field_from_functions("plane", lambda x: x[..., 1])  # y = 0
    o = jnp.asarray([[0.0, 1.0, 0.0]], jnp.float32)
    d = jnp.asarray([[np.cos(0.1), -np.sin(0.1), 0.0]], jnp.float32)  # 0.1 rad below the horizon
    kw = dict(epsilon=1e-4, t_max=20.0, max_iterations=3000)
    st = trace(plane, None, o, d, Tracer("sphere", **kw))
    ar = trace(plane, None, o, d, Tracer("auto_relaxed", **kw))
    assert bool(st.hit[0]) and bool(ar.hit[0])
    assert abs(float(ar.t[0]) - 1.0 / np.sin(0.1)) < 1e-3
    assert int(ar.iterations[0]) < 0.6 * int(st.iterations[0])


def test_a_tracer_name_without_a_state_machine_is_an_error():
    """A name that passes Tracer's check but has no branch in tracer_parts must not fall through to another
    tracer's state machine (a recipe check found a new name silently running the relaxed tracer, and the
    exact-intersection tests passed)."""
    field = field_from_scene(scenes.get_scene("torus"))
    unknown = Tracer("sphere")
    object.__setattr__(unknown, "kind", "not_a_tracer")  # as a name added to TRACERS alone would be
    with pytest.raises(NotImplementedError, match="not_a_tracer"):
        tracer_parts(field, unknown)
    for kind in TRACERS:
        tracer_parts(field_from_scene(scenes.get_scene("spheres")), Tracer(kind))  # every listed name has one
