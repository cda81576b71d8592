"""dmf.model.training.checkpoints: a checkpoint round trip, a checkpoint that does not fit the solver state,
run records and what a damaged checkpoint raises."""
import dataclasses
import json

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


def test_checkpoint_records_its_run_and_old_ones_record_none(tmp_path, key):
    params = network.init(key, training.preset("quick").network)
    run = training.run_record("torus", training.preset("quick"), 5)
    training.save_checkpoint(tmp_path / "new.npz", params, (), 3, np.asarray(key), "sgd", run)
    assert training.checkpoint_info(tmp_path / "new.npz") == (3, run)
    training.save_checkpoint(tmp_path / "old.npz", params, (), 3, np.asarray(key), "sgd")
    assert training.checkpoint_info(tmp_path / "old.npz") == (3, None)


def test_run_differences_name_source_config_keys_and_seed(tmp_path):
    mesh = tmp_path / "m.ply"
    mesh.write_bytes(b"mesh bytes")
    quick = training.preset("quick")
    run = training.run_record(mesh, quick, 0)
    assert run["source"] == {"sha256": training.file_sha256(mesh)}
    assert run["train"]["noise_sigmas"] == list(quick.noise_sigmas)  # the JSON form, as read back from a file
    assert training.run_differences(run, run) == []
    other = training.run_record("sphere", dataclasses.replace(quick, steps=7), 2)
    diff = training.run_differences(run, other)
    assert diff == [f"source (sha256 {run['source']['sha256'][:12]}, this run scene 'sphere')",
                    f"config (steps {quick.steps}, this run 7)", "seed (0, this run 2)"]
    sigma = dataclasses.replace(quick, network=dataclasses.replace(quick.network, fourier_sigma=3.0))
    assert training.run_differences(run, training.run_record(mesh, sigma, 0)) == [
        "config (network.fourier_sigma 2.0, this run 3.0)"]
    assert training.run_differences(None, run) == [training.NO_RUN_RECORD]


@pytest.mark.parametrize("content", [b"", b"garbage", b"PK\x03\x04truncated zip"])
def test_a_damaged_checkpoint_is_an_input_error(tmp_path, content):
    path = tmp_path / "ck.npz"
    path.write_bytes(content)
    for read in (training.checkpoint_info, training.checkpoint_phase, lambda p: training.load_checkpoint(p, ())):
        with pytest.raises(DmfInputError, match="not a readable checkpoint"):
            read(path)


def test_a_run_recorded_with_the_retired_grid_keys_is_the_same_run():
    """Runs recorded before issue 23 name the removed feature-grid keys (grid_levels 0 for every real run): such
    a checkpoint or model directory resumes as before, and a gridded record still differs."""
    from dmf.model import training
    from dmf.model.training.checkpoints import run_differences

    wanted = training.run_record("torus", training.preset("quick", 3), 0)
    old = json.loads(json.dumps(wanted))
    old["train"]["network"].update(grid_levels=0, grid_base=16, grid_features=4, grid_extent=0.75)
    assert run_differences(old, wanted) == []
    old["train"]["network"]["grid_levels"] = 2
    assert run_differences(old, wanted) and "grid_levels" in run_differences(old, wanted)[0]
