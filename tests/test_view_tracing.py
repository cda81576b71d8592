"""Whole-view tracing helpers: bounding-sphere ray starts, framed orbit cameras, numpy renders as images."""
import jax.numpy as jnp
import numpy as np

from dmf.fields import field_from_scene
from dmf.geometry import scenes
from dmf.render import ALBEDO, render_rays
from dmf.render.camera import camera_rays
from dmf.render.tracers import Tracer
from dmf.render.views import bounding_sphere_start, framed_views, images_of, render_rays_np


def test_bounding_sphere_start():
    o = np.array([[0.0, 0.0, -5.0], [0.0, 3.0, -5.0], [0.0, 0.0, 0.5]])
    d = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    start, entered, t0 = bounding_sphere_start(o, d, np.zeros(3), 1.0)
    assert entered.tolist() == [True, False, True]
    np.testing.assert_allclose(start[0], [0, 0, -1.0])
    assert t0[2] == 0.0  # already inside: start where it is


def test_numpy_render_of_framed_views_matches_render_rays():
    scene = scenes.get_scene("spheres")
    field = field_from_scene(scene)
    cams, centre, distance = framed_views(scene.bounds, 2, 12)
    assert len(cams) == 2 and cams[0].width == cams[0].height == 12
    for cam in cams:
        # Every camera looks at the centre from the framing distance.
        np.testing.assert_allclose(np.linalg.norm(np.asarray(cam.eye) - centre), distance, rtol=1e-5)
    o, d = (np.asarray(a) for a in camera_rays(cams[0]))
    tracer = Tracer("sphere", t_max=2 * distance)
    light = np.asarray([0.0, 1.0, 0.0], np.float32)
    out = render_rays_np(field, None, o, d, tracer, light=light)
    assert {"depth", "hit", "iterations", "shading"} <= set(out) and "shadow" not in out
    expected = render_rays(field, None, jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32), tracer,
                           jnp.asarray(light))
    np.testing.assert_array_equal(out["hit"], np.asarray(expected.hit))
    np.testing.assert_allclose(out["shading"], np.asarray(expected.shading), atol=1e-6)
    images = images_of(out, cams[0])
    assert images["hit"].shape == (12, 12) and images["rgb"].shape == (12, 12, 3) and images["hit"].any()
    np.testing.assert_array_equal(images["hit"], out["hit"].reshape(12, 12))
    np.testing.assert_allclose(images["rgb"], out["shading"].reshape(12, 12, 1) * np.asarray(ALBEDO, np.float32))
    np.testing.assert_array_equal(images["alpha"], images["hit"].astype(np.float32))
