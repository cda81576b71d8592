"""dmf.geometry.scenes.bounds: the point validation every scene field goes through."""
import jax.numpy as jnp
import pytest

from dmf.errors import DmfInputError
from dmf.geometry import scenes


def test_points_of_the_wrong_shape_raise_input_error():
    with pytest.raises(DmfInputError):
        scenes.sphere().sdf(jnp.zeros((4, 2)))
