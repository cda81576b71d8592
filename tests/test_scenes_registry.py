"""dmf.geometry.scenes.registry: every named scene is there, hashable, with float bounds that contain the solid."""
import numpy as np
import pytest
from scenes_testing import f32, points_around

from dmf.errors import DmfInputError
from dmf.geometry import scenes


def test_registry_has_the_required_scenes():
    for name in ("sphere", "box", "torus", "capsule", "spheres", "gears", "mountain"):
        scene = scenes.get_scene(name)
        assert scene.name == name and scene is scenes.get_scene(name)
        hash(scene)
        for bound in scene.bounds:
            assert len(bound) == 3 and all(type(v) is float for v in bound)


def test_unknown_scene_raises_input_error():
    with pytest.raises(DmfInputError, match="unknown scene 'teapot'; choose from .*sphere"):
        scenes.get_scene("teapot")


def test_bounds_contain_every_solid():
    for name in scenes.SCENES:
        scene = scenes.get_scene(name)
        lo, hi = np.asarray(scene.bounds[0]), np.asarray(scene.bounds[1])
        x = points_around(scene, 4000, 1, margin=0.5)
        outside_box = np.any((x < lo - 1e-4) | (x > hi + 1e-4), axis=1)
        phi = np.asarray(scene.sdf(f32(x)))
        assert np.all(phi[outside_box] > 0), name
        assert np.any(phi < 0), name
