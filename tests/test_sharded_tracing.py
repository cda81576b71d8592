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
        np.testing.assert_allclose(one.normal[one.hit], two.normal[one.hit], atol=1e-5)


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
