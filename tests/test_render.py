"""The renderer: cameras, jit from user code, gradients against finite differences, chunking, shadows."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmf.fields import Field, field_from_functions
from dmf.render import iteration_stats, render
from dmf.render.camera import camera_rays, look_at, orbit, orbit_views, pixel_rays
from dmf.render.tracers import Tracer


def sphere_field(radius=0.5):
    return field_from_functions("sphere", lambda x: jnp.linalg.norm(x, axis=-1) - radius)


def test_camera_rays_are_unit_and_centred():
    cam = look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), fov_degrees=90.0, width=5, height=3)
    o, d = camera_rays(cam)
    assert o.shape == (15, 3) and d.shape == (15, 3)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(d), axis=1), 1.0, atol=1e-6)
    centre = np.asarray(d).reshape(3, 5, 3)[1, 2]
    np.testing.assert_allclose(centre, [0, 0, -1], atol=1e-6)
    # Row 0 is the top: its rays point up (+y); the last column points right (+x when looking down −z).
    _, top = pixel_rays(cam, jnp.array([0]), jnp.array([2]))
    _, right = pixel_rays(cam, jnp.array([1]), jnp.array([4]))
    assert float(top[0, 1]) > 0 and float(right[0, 0]) > 0
    # fov 90°: the top edge of the image is at 45°; the top pixel centre is at atan(2/3).
    np.testing.assert_allclose(float(top[0, 1]) / -float(top[0, 2]), 2 / 3, rtol=1e-5)


def test_orbit_distance_and_target():
    cam = orbit(45.0, 30.0, 2.0, target=(0.1, 0.2, 0.3), width=4)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(cam.eye) - [0.1, 0.2, 0.3]), 2.0, rtol=1e-6)
    fwd = np.asarray(cam.rotation[2])
    np.testing.assert_allclose(fwd, ([0.1, 0.2, 0.3] - np.asarray(cam.eye)) / 2.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(cam.rotation) @ np.asarray(cam.rotation).T, np.eye(3), atol=1e-6)


def test_orbit_views_are_evenly_spaced_from_the_first_azimuth():
    cams = orbit_views(4, 10.0, first_azimuth_degrees=30.0, distance=2.0, target=(0.1, 0.0, 0.0), width=4)
    for i, cam in enumerate(cams):
        want = orbit(30.0 + 90.0 * i, 10.0, 2.0, target=(0.1, 0.0, 0.0), width=4)
        np.testing.assert_array_equal(np.asarray(cam.eye), np.asarray(want.eye))
        np.testing.assert_array_equal(np.asarray(cam.rotation), np.asarray(want.rotation))


def test_render_depth_matches_closed_form_sphere():
    cam = look_at((0.0, 0.0, 2.0), width=16)
    im = render(sphere_field(), None, cam, Tracer("sphere", epsilon=1e-5))
    o, d = (np.asarray(a, np.float64) for a in camera_rays(cam))
    b = np.sum(o * d, 1)
    disc = b * b - (np.sum(o * o, 1) - 0.25)
    want = np.where(disc >= 0, -b - np.sqrt(np.maximum(disc, 0)), np.inf).reshape(16, 16)
    hit = np.asarray(im.hit)
    np.testing.assert_array_equal(hit, np.isfinite(want))
    np.testing.assert_allclose(np.asarray(im.depth)[hit], want[hit], atol=2e-4)
    assert np.all(np.isinf(np.asarray(im.depth)[~hit]))
    assert im.rgb.shape == (16, 16, 3) and im.position.shape == (16, 16, 3)
    s = iteration_stats(im.iterations, im.hit)
    assert s["hit_fraction"] == hit.mean() and s["iterations_hit"]["min"] >= 2


def test_chunked_render_equals_unchunked():
    cam = orbit(10.0, 10.0, 2.0, width=9, height=7)
    field = sphere_field()
    a = render(field, None, cam, "medial" if field.medial else "sphere", chunk_size=1000)
    b = render(field, None, cam, "sphere", chunk_size=5)  # 63 rays: 13 chunks, the last padded
    for k in ("hit", "iterations"):
        np.testing.assert_array_equal(np.asarray(getattr(a, k)), np.asarray(getattr(b, k)))
    for k in ("depth", "normal", "shading"):  # equal up to the vectorisation of float reductions
        np.testing.assert_allclose(np.asarray(getattr(a, k)), np.asarray(getattr(b, k)), rtol=1e-6, atol=1e-7)


def test_jit_render_from_user_code():
    field = sphere_field()
    cam = orbit(0.0, 0.0, 2.0, width=8)
    eager = render(field, None, cam, Tracer("enhanced"))
    jitted = jax.jit(render)(field, None, cam, Tracer("enhanced"))
    np.testing.assert_allclose(np.asarray(jitted.depth), np.asarray(eager.depth), rtol=1e-6)

    @jax.jit
    def mean_depth_over_orbit(distance):
        # The camera pose is traced data: rendering inside user code, under jit, from traced values.
        c = orbit(0.0, 0.0, 2.0, width=8)
        c = type(c)(c.eye * distance / 2.0, c.rotation, c.tan_half_fov, c.width, c.height)
        im = render(field, None, c, Tracer("sphere"))
        return jnp.sum(jnp.where(im.hit, im.depth, 0.0)) / jnp.sum(im.alpha)

    near, far = float(mean_depth_over_orbit(2.0)), float(mean_depth_over_orbit(3.0))
    assert far > near + 0.9  # the camera moved back by 1


def test_render_memory_is_bounded_by_the_chunk():
    """Compiled, not run: at 2048² the temporaries must stay far below the full-image working set."""
    field = sphere_field()
    cam = orbit(0.0, 0.0, 2.0, width=2048)
    compiled = jax.jit(render, static_argnames=("chunk_size",)).lower(
        field, None, cam, Tracer("sphere"), chunk_size=16384).compile()
    stats = compiled.memory_analysis()
    if stats is None:
        pytest.skip("this backend reports no memory analysis")
    n = 2048 * 2048
    outputs = n * 4 * (1 + 3 + 3 + 1 + 1 + 1 + 3 + 1)  # the images themselves
    assert stats.temp_size_in_bytes < 0.5 * outputs + 64 * 2 ** 20, stats


# ---- gradients ---------------------------------------------------------------------------------------

def _tiny_network_field():
    """A sphere perturbed by a tiny dmf.model.network: Φ = |x| − 0.5 + 0.05·net(x)."""
    from dmf.model import network

    def sdf(params, x):
        return jnp.linalg.norm(x, axis=-1) - 0.5 + 0.05 * network.apply(params, x).sdf

    return Field(name="test:perturbed-sphere", sdf=sdf)


@pytest.fixture(scope="module")
def tiny_params():
    from dmf.model import network

    config = network.NetworkConfig(fourier_features=4, fourier_sigma=1.0, width=16, depth=2, head_width=8,
                                   head_depth=1, softplus_beta=10.0)
    return network.init(jax.random.PRNGKey(0), config)


@pytest.mark.slow  # 11-19 s cold: the fast tier must stay under 6 minutes with the install
def test_render_gradient_matches_finite_differences(tiny_params):
    field = _tiny_network_field()
    cam = orbit(20.0, 10.0, 1.8, width=12)
    tracer = Tracer("sphere", epsilon=1e-6, max_iterations=200)
    base = render(field, tiny_params, cam, tracer)
    hit = np.asarray(base.hit)
    # Only pixels whose 3×3 neighbourhood is all hit: a silhouette pixel flipping is a discontinuity, not a
    # derivative; the weights are fixed data, so the scalar is smooth in the params.
    pad = np.pad(hit, 1)
    interior = np.ones_like(hit)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            interior &= pad[1 + dy:1 + dy + hit.shape[0], 1 + dx:1 + dx + hit.shape[1]]
    assert interior.sum() > 20
    w = jnp.asarray(interior, jnp.float32)

    @jax.jit
    def scalar(params):
        im = render(field, params, cam, tracer)
        depth = jnp.where(im.hit, im.depth, 0.0)
        return jnp.sum(w * im.shading) + jnp.sum(w * depth) + jnp.sum(w[..., None] * im.normal[..., :1])

    grad = jax.grad(scalar)(tiny_params)
    leaves = jax.tree_util.tree_leaves(grad)
    assert all(np.isfinite(np.asarray(g)).all() for g in leaves)
    # Directions in parameter space (constants excluded: they are stop_gradient'ed): the normalised gradient,
    # along which the derivative is ‖∇‖, and a random unit direction.
    structure = jax.tree_util.tree_structure(grad)

    def unit_tree(leaves_):
        tree = jax.tree_util.tree_unflatten(structure, leaves_)
        tree = dict(tree, constants=jax.tree_util.tree_map(jnp.zeros_like, tiny_params["constants"]))
        norm = jnp.sqrt(sum(jnp.sum(v * v) for v in jax.tree_util.tree_leaves(tree)))
        return jax.tree_util.tree_map(lambda v: v / norm, tree)

    keys = jax.random.split(jax.random.PRNGKey(1), len(leaves))
    directions = [unit_tree(leaves), unit_tree([jax.random.normal(k, g.shape) for k, g in zip(keys, leaves)])]
    grad = dict(grad, constants=jax.tree_util.tree_map(jnp.zeros_like, tiny_params["constants"]))
    grad_norm = float(jnp.sqrt(sum(jnp.sum(g * g) for g in jax.tree_util.tree_leaves(grad))))
    assert grad_norm > 1e-2  # the params actually move the image
    h = 3e-2
    for direction in directions:
        analytic = float(sum(jnp.sum(g * v) for g, v in zip(jax.tree_util.tree_leaves(grad),
                                                            jax.tree_util.tree_leaves(direction))))
        plus = jax.tree_util.tree_map(lambda p, v: p + h * v, tiny_params, direction)
        minus = jax.tree_util.tree_map(lambda p, v: p - h * v, tiny_params, direction)
        fd = (float(scalar(plus)) - float(scalar(minus))) / (2 * h)
        assert abs(fd - analytic) <= 0.03 * grad_norm, (fd, analytic, grad_norm)
    np.testing.assert_allclose(fd, analytic, rtol=0.1, atol=0.01 * grad_norm)


def test_render_gradient_with_respect_to_the_camera():
    """d(depth)/d(eye) along the view axis is −1 per unit of approach for a centred sphere, per pixel."""
    field = sphere_field()

    @jax.jit
    def centre_depth(z):
        cam = look_at(jnp.stack([0.0, 0.0, z]), width=3)
        im = render(field, None, cam, Tracer("sphere", epsilon=1e-6))
        return im.depth[1, 1]

    assert float(centre_depth(2.0)) == pytest.approx(1.5, abs=1e-5)
    assert float(jax.jit(jax.grad(centre_depth))(2.0)) == pytest.approx(1.0, abs=1e-4)


@pytest.mark.slow
def test_hard_shadows_of_a_sphere_on_a_plane():
    def sdf(x):
        ball = jnp.linalg.norm(x - jnp.broadcast_to(jnp.array([0.0, 0.5, 0.0]), x.shape), axis=-1) - 0.3
        return jnp.minimum(ball, x[..., 1])

    field = field_from_functions("ball-on-plane", sdf)
    cam = look_at((0.0, 2.5, 2.0), (0.0, 0.0, 0.0), width=40)
    light = jnp.array([0.0, 1.0, 0.0])
    im = render(field, None, cam, Tracer("sphere", t_max=8.0, max_iterations=300), light=light, shadows=True)
    pos = np.asarray(im.position)
    on_plane = np.asarray(im.hit) & (np.abs(pos[..., 1]) < 1e-3)
    r = np.hypot(pos[..., 0], pos[..., 2])
    clear = on_plane & (np.abs(r - 0.3) > 0.02)
    assert clear.sum() > 200 and (on_plane & (r < 0.28)).sum() > 5
    np.testing.assert_array_equal(np.asarray(im.shadow)[clear], (r < 0.3)[clear])
    shading = np.asarray(im.shading)
    np.testing.assert_allclose(shading[clear & (r < 0.3)], 0.2, atol=1e-5)  # ambient only
    assert (np.asarray(im.shadow_iterations)[clear] > 0).all()
    # Shadow rays skip the final step (trace_hits): their hits and iterations are those of one plain while loop per
    # shadow ray from the same start, through the lane pool and the vmapped loops alike.
    from dmf.render.tracers import march

    for lanes in (4096, 0):
        tr = Tracer("sphere", t_max=8.0, max_iterations=300, lanes=lanes)
        got = render(field, None, cam, tr, light=light, shadows=True)
        np.testing.assert_array_equal(np.asarray(got.hit), np.asarray(im.hit))
        start = (got.position + got.normal * 8.0 * tr.epsilon).reshape(-1, 3)
        _, s_hit, s_it = jax.vmap(lambda o: march(field, None, o, light, tr))(start)
        hit = np.asarray(got.hit).reshape(-1)
        np.testing.assert_array_equal(np.asarray(got.shadow).reshape(-1), hit & np.asarray(s_hit))
        np.testing.assert_array_equal(np.asarray(got.shadow_iterations).reshape(-1), np.where(hit, np.asarray(s_it), 0))


# ---- the dmf render command ----------------------------------------------------------------------------

def test_render_command_writes_exr_and_stats(tmp_path):
    import json

    from dmf.cli import main
    from dmf.render.exr import RENDER_CHANNELS, read_exr

    out, stats, preview = tmp_path / "s.exr", tmp_path / "s.json", tmp_path / "s.png"
    rc = main(["render", "--scene", "sphere", "--tracer", "medial", "--res", "24", "16", "--view", "0", "0", "3",
               "--max-iterations", "50", "--out", str(out), "--stats", str(stats), "--preview", str(preview)])
    assert rc == 0 and preview.exists()
    channels, meta = read_exr(out)
    assert set(RENDER_CHANNELS) <= set(channels) and channels["Z"].shape == (16, 24)
    assert meta["tracer"]["kind"] == "medial" and meta["tracer"]["max_iterations"] == 50
    assert meta["field"] == "scene:sphere" and meta["camera"]["width"] == 24
    hit = channels["trace.hit"] > 0
    # Camera at distance 3 on +z looking at a unit sphere: depth is 2 on the axis and more elsewhere.
    assert 2.0 - 1e-4 < channels["Z"][hit].min() < 2.01
    p = np.stack([channels["P.X"], channels["P.Y"], channels["P.Z"]], -1)[hit]
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), 1.0, atol=1e-3)
    s = json.loads(stats.read_text())["stats"]
    for k in ("iterations_hit", "iterations_all", "hit_fraction", "compile_s", "run_s"):
        assert k in s
    assert s["iterations_hit"]["min"] <= s["iterations_hit"]["mean"] <= s["iterations_hit"]["max"]
    assert s["hit_fraction"] == pytest.approx(hit.mean())


def test_render_command_errors_exit_2_and_write_nothing(tmp_path, capsys):
    from dmf.cli import main

    assert main(["render", "--scene", "nosuch", "--tracer", "sphere", "--out", str(tmp_path / "a.exr")]) == 2
    assert main(["render", "--scene", "box", "--tracer", "medial", "--res", "8", "--out", str(tmp_path / "b.exr")]) == 2
    assert main(["render", "--scene", "box", "--tracer", "sphere", "--out", str(tmp_path / "c.png")]) == 2
    err = capsys.readouterr().err
    assert err.count("dmf: error:") == 3 and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_render_gradient_of_the_fast_path_equals_the_reference(tiny_params):
    """The hits-only final step (issue 13 item 6) gives the values and parameter gradients of a Newton step and
    normal on every ray (tracing_testing.reference_trace), shaded the same way."""
    from dmf.render.renderer import default_light, shade
    from tracing_testing import reference_trace

    field = _tiny_network_field()
    cam = orbit(20.0, 10.0, 1.8, width=10)
    tr = Tracer("sphere", epsilon=1e-6, max_iterations=200)
    light = default_light(cam)

    def fast(params):
        im = render(field, params, cam, tr, chunk_size=64)
        return jnp.sum(jnp.where(im.hit, im.depth, 0.0)) + jnp.sum(im.shading) + jnp.sum(im.normal[..., 0])

    def reference(params):
        o, d = camera_rays(cam)
        res = reference_trace(field, params, o, d, tr)
        return (jnp.sum(jnp.where(res.hit, res.t, 0.0)) + jnp.sum(shade(res.normal, res.hit, light))
                + jnp.sum(res.normal[..., 0]))

    (v_fast, g_fast), (v_ref, g_ref) = (jax.jit(jax.value_and_grad(f))(tiny_params) for f in (fast, reference))
    np.testing.assert_allclose(float(v_fast), float(v_ref), rtol=1e-5)
    for a, b in zip(jax.tree_util.tree_leaves(g_fast), jax.tree_util.tree_leaves(g_ref)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-3, atol=1e-4)
