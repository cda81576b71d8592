"""EXR round trips by channel name, metadata, atomic writes, and the PNG preview."""
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmf.errors import DmfInputError
from dmf.render.exr import RENDER_CHANNELS, read_exr, render_channels, write_exr, write_preview_png, write_render_exr


def test_round_trip_by_channel_name(tmp_path, key):
    # Distinct random planes per channel, written in a deliberately non-alphabetical order with inf and
    # negative values: a positional reader would scramble them.
    names = list(RENDER_CHANNELS) + ["ao"]
    planes = jax.random.normal(key, (len(names), 6, 9))
    channels = {n: np.array(planes[i]) for i, n in enumerate(names[::-1])}
    channels["Z"][2, 3] = np.inf
    path = tmp_path / "r.exr"
    write_exr(path, channels, {"camera": {"eye": [1.0, 2.0, 3.0], "fov_degrees": 40.0}, "tracer": "medial"})
    back, meta = read_exr(path)
    assert set(back) == set(channels)
    for n in channels:
        assert back[n].dtype == np.float32
        np.testing.assert_array_equal(back[n], channels[n].astype(np.float32))
    assert meta["tracer"] == "medial" and meta["camera"]["eye"] == [1.0, 2.0, 3.0]
    assert meta["version"]


def test_render_channels_from_images(tmp_path):
    from dmf.fields import field_from_functions
    from dmf.render import render
    from dmf.render.camera import look_at

    field = field_from_functions("sphere", lambda x: jnp.linalg.norm(x, axis=-1) - 0.5)
    im = render(field, None, look_at((0.0, 0.0, 2.0), width=8), "sphere")
    path = tmp_path / "img.exr"
    write_render_exr(path, im, {"field": field.name})
    back, meta = read_exr(path)
    assert set(back) == set(RENDER_CHANNELS)
    np.testing.assert_array_equal(back["trace.hit"], np.asarray(im.hit, np.float32))
    np.testing.assert_array_equal(back["Z"], np.asarray(im.depth, np.float32))
    np.testing.assert_array_equal(back["trace.iterations"], np.asarray(im.iterations, np.float32))
    np.testing.assert_array_equal(back["N.Z"], np.asarray(im.normal)[..., 2])
    assert meta["field"] == "sphere"
    hit = back["trace.hit"] > 0
    # World positions of hit pixels lie on the sphere.
    p = np.stack([back["P.X"], back["P.Y"], back["P.Z"]], -1)[hit]
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), 0.5, atol=1e-3)


def test_failed_write_leaves_nothing(tmp_path):
    with pytest.raises(DmfInputError):
        write_exr(tmp_path / "bad.exr", {"R": np.zeros((2, 2)), "G": np.zeros((3, 3))})
    assert os.listdir(tmp_path) == []
    with pytest.raises(DmfInputError):
        read_exr(tmp_path / "missing.exr")


def test_preview_png(tmp_path):
    import OpenImageIO as oiio

    rgb = np.linspace(0, 3, 4 * 5 * 3).reshape(4, 5, 3)
    path = tmp_path / "p.png"
    write_preview_png(path, rgb, alpha=np.ones((4, 5)))
    img = oiio.ImageBuf(str(path))
    assert img.spec().width == 5 and img.spec().height == 4 and img.spec().nchannels == 4
    px = img.get_pixels(oiio.UINT8)
    assert px[..., :3].min() == 0 and px[..., :3].max() < 255  # tone-mapped, not clipped at 1
    assert np.all(np.diff(px[..., 0].reshape(-1).astype(int)) >= 0)  # monotone


def test_render_channels_adds_ao():
    im = {"rgb": np.zeros((2, 2, 3)), "position": np.zeros((2, 2, 3)), "normal": np.zeros((2, 2, 3)),
          "hit": np.ones((2, 2), bool), "depth": np.ones((2, 2)), "iterations": np.ones((2, 2), np.int32)}
    assert "ao" in render_channels(im, ao=np.ones((2, 2)))
