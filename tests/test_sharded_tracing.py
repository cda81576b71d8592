"""Rays split over two (host) devices give the pixels of one device: `trace_in_chunks(..., mesh=ray_mesh())`
and `dmf render/trace --all-devices`."""
import jax
import numpy as np
import OpenImageIO as oiio
import pytest

from dmf.apps import sources
from dmf.fields import field_from_network
from dmf.cli import main
from dmf.model import network, training
from dmf.render import ray_mesh, trace_in_chunks
from dmf.render.tracers import Tracer


def _rays(n=1001, seed=0):
    rng = np.random.default_rng(seed)
    o = np.tile(np.array([[0.0, -2.0, 0.3]], np.float32), (n, 1))
    d = rng.normal(size=(n, 3)).astype(np.float32)
    d[:, 1] = np.abs(d[:, 1]) + 2.0
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


@pytest.mark.slow
@pytest.mark.parametrize("tracer", ["medial"])  # the split is the caller's, the same for every tracer
def test_rays_over_two_devices_match_one(tracer, tmp_path):
    assert len(jax.devices()) >= 2
    mesh = ray_mesh(jax.devices()[:2])
    o, d = _rays()
    scene = sources.load_field_source(scene="torus")
    params = network.init(jax.random.PRNGKey(0), training.preset("quick").network)
    for field, p in ((scene.field, scene.params), (field_from_network(), params)):
        # 333 rays per chunk: not a multiple of the two devices (rounded up to 334), and the last chunk padded.
        one, _ = trace_in_chunks(field, p, Tracer(tracer), o, d, 333, shadows=True)
        two, _ = trace_in_chunks(field, p, Tracer(tracer), o, d, 333, shadows=True, mesh=mesh)
        assert one.hit.any() and not one.hit.all()
        np.testing.assert_array_equal(one.hit, two.hit)
        np.testing.assert_array_equal(one.iterations, two.iterations)
        np.testing.assert_array_equal(one.shadow, two.shadow)
        np.testing.assert_allclose(one.depth[one.hit], two.depth[one.hit], atol=1e-6)
        # The network's autodiff normals round differently in the sharded program: 1.3e-5 on 1 of 555 hits.
        np.testing.assert_allclose(one.normal[one.hit], two.normal[one.hit], atol=1e-4)


@pytest.mark.slow
def test_render_command_on_all_devices(tmp_path):
    base = ["render", "--scene", "torus", "--tracer", "medial", "--res", "40", "32"]
    assert main(base + ["--out", str(tmp_path / "one.exr")]) == 0
    assert main(base + ["--out", str(tmp_path / "two.exr"), "--all-devices"]) == 0
    a, b = (oiio.ImageBuf(str(tmp_path / f"{n}.exr")) for n in ("one", "two"))
    names = list(a.spec().channelnames)
    assert names == list(b.spec().channelnames) and "Z" in names
    pa, pb = a.get_pixels(oiio.FLOAT), b.get_pixels(oiio.FLOAT)
    z = names.index("Z")
    finite = np.isfinite(pa[..., z])
    np.testing.assert_array_equal(finite, np.isfinite(pb[..., z]))
    np.testing.assert_allclose(pa[finite], pb[finite], atol=1e-5)


@pytest.mark.slow
def test_a_jitted_render_under_a_mesh_splits_the_rays_over_its_devices():
    from dmf.render import render
    from dmf.render.camera import orbit

    scene = sources.load_field_source(scene="torus")
    camera = orbit(30.0, 20.0, 2.5, fov_degrees=40.0, width=24, height=16)  # 8 rows of the image per device
    mesh = ray_mesh(jax.devices()[:2])
    one = jax.jit(render, static_argnames=("tracer",))(scene.field, scene.params, camera, tracer=Tracer("medial"))
    with jax.set_mesh(mesh):
        two = jax.jit(render, static_argnames=("tracer",))(scene.field, scene.params, camera, tracer=Tracer("medial"))
    explicit = render(scene.field, scene.params, camera, Tracer("medial"), mesh=mesh)
    for images in (two, explicit):
        # Each device holds (and so traced) its own rows of the image: the blocks are not replicated.
        assert len({s.device for s in images.depth.addressable_shards}) == 2
        assert {s.data.size for s in images.depth.addressable_shards} == {images.depth.size // 2}
        hit = np.asarray(one.hit)
        assert hit.any() and not hit.all()
        np.testing.assert_array_equal(hit, np.asarray(images.hit))
        np.testing.assert_array_equal(np.asarray(one.iterations), np.asarray(images.iterations))
        np.testing.assert_allclose(np.asarray(one.depth)[hit], np.asarray(images.depth)[hit], atol=1e-6)


def test_rays_not_a_multiple_of_the_devices_are_padded_and_dropped():
    from dmf.render import render_rays

    scene = sources.load_field_source(scene="torus")
    o, d = (jax.numpy.asarray(a) for a in _rays(407))
    one = render_rays(scene.field, scene.params, o, d, Tracer("medial"))
    two = jax.jit(render_rays, static_argnames=("tracer", "mesh"))(scene.field, scene.params, o, d, Tracer("medial"),
                                                                    mesh=ray_mesh(jax.devices()[:2]))
    assert two.depth.shape == (407,)
    np.testing.assert_array_equal(np.asarray(one.hit), np.asarray(two.hit))
    np.testing.assert_array_equal(np.asarray(one.iterations), np.asarray(two.iterations))


def test_model_fields_on_all_devices_match_one(tmp_path):
    """`dmf fields MODEL --all-devices`: the points of each chunk split over the two devices give one device's
    fields (the same network evaluated on blocks of rows)."""
    from dmf.geometry.mesh import Normalization
    from dmf.model import model_io

    params = network.init(jax.random.PRNGKey(0), training.preset("quick").network)
    norm = Normalization(center=np.array([0.5, -1.0, 2.0]), scale=3.0)
    model_io.save_model(tmp_path / "m", params, {"normalization": norm.as_dict(), "preset": "quick"})
    points = np.random.default_rng(0).uniform(-2, 2, (999, 3))
    np.save(tmp_path / "p.npy", points)
    assert main(["fields", str(tmp_path / "m"), "--points", str(tmp_path / "p.npy"), "--out", str(tmp_path / "one.npz")]) == 0
    assert main(["fields", str(tmp_path / "m"), "--points", str(tmp_path / "p.npy"), "--out", str(tmp_path / "two.npz"),
                 "--all-devices"]) == 0
    one, two = np.load(tmp_path / "one.npz"), np.load(tmp_path / "two.npz")
    assert set(one.files) == set(two.files) and len(two["sdf"]) == 999
    for k in one.files:
        np.testing.assert_allclose(one[k], two[k], rtol=1e-6, atol=1e-6, err_msg=k)
    assert main(["fields", "torus", "--points", str(tmp_path / "p.npy"), "--out", str(tmp_path / "x.npz"),
                 "--all-devices"]) == 2
    assert not (tmp_path / "x.npz").exists()
