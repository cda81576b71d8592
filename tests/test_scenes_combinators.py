"""dmf.geometry.scenes.combinators: argument checks, and the exact b of a disjoint union against the tangent lengths."""
import numpy as np
import pytest
from scenes_testing import f32, points_around

from dmf.errors import DmfInputError
from dmf.geometry import scenes


@pytest.mark.parametrize(
    "call",
    [
        lambda: scenes.transform(scenes.sphere(), rotation=np.ones((3, 3))),
        lambda: scenes.transform(scenes.sphere(), scale=0.0),
        lambda: scenes.union(),
    ],
)
def test_bad_arguments_raise_input_error(call):
    with pytest.raises(DmfInputError):
        call()


def test_disjoint_union_of_spheres_bdf_is_exact():
    a = scenes.transform(scenes.sphere(0.5), translation=(-0.7, 0.0, 0.1))
    c = scenes.transform(scenes.sphere(0.3), translation=(0.6, 0.4, -0.2))
    both = scenes.union(a, c, disjoint=True)
    assert both.bdf_exact and not scenes.union(a, c).bdf_exact
    x = f32(points_around(both, 500, 6))
    phi = np.asarray(both.sdf(x))
    np.testing.assert_allclose(phi, np.minimum(np.asarray(a.sdf(x)), np.asarray(c.sdf(x))), atol=1e-6)
    centres = np.array([[-0.7, 0.0, 0.1], [0.6, 0.4, -0.2]])
    radii = np.array([0.5, 0.3])
    D = np.linalg.norm(np.asarray(x, np.float64)[:, None, :] - centres[None], axis=-1)
    tangent = np.sqrt(np.maximum(D**2 - radii**2, 0)).min(axis=1)
    out = phi > 0
    np.testing.assert_allclose(np.asarray(both.bdf(x))[out], tangent[out], rtol=1e-5, atol=1e-5)
