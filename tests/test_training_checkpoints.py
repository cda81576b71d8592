"""dmf.model.training.checkpoints: a checkpoint round trip, and a checkpoint that does not fit the solver state."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmf.errors import DmfInputError
from dmf.model import network, training


def test_checkpoint_roundtrip(tmp_path, key):
    params = network.init(key, training.preset("quick").network)
    state = (jnp.arange(3.0), {"a": jnp.int32(7)})
    path = tmp_path / "ck.npz"
    training.save_checkpoint(path, params, state, 42, np.asarray(key), "sgd")
    assert training.checkpoint_phase(path) == "sgd"
    loaded, st, step, k, phase = training.load_checkpoint(path, state)
    assert step == 42 and phase == "sgd"
    np.testing.assert_array_equal(k, np.asarray(key))
    for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(loaded)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(st[0]), np.arange(3.0))
    assert st[1]["a"].dtype == jnp.int32


def test_checkpoint_of_another_solver_state_is_an_input_error(tmp_path, key):
    params = network.init(key, training.preset("quick").network)
    path = tmp_path / "ck.npz"
    training.save_checkpoint(path, params, (jnp.arange(3.0),), 1, np.asarray(key), "lbfgs")
    with pytest.raises(DmfInputError, match="does not match"):
        training.load_checkpoint(path, (jnp.arange(3.0), jnp.arange(2.0)))
