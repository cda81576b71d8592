"""dmf.model.model_io: a model directory round trip, flat parameter names, and the field at mesh coordinates."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmf import atomic
from dmf.errors import DmfInputError
from dmf.model import model_io, network, training


@pytest.mark.slow  # 11-19 s cold: the fast tier must stay under 6 minutes with the install
def test_model_roundtrip_and_fields_in_mesh_units(tmp_path, key):
    params = network.init(key, training.preset("quick").network)
    assert not model_io.is_model_directory(tmp_path / "m")
    model_io.save_model(tmp_path / "m", params, {"preset": "quick"})
    assert model_io.is_model_directory(tmp_path / "m")
    p2, cfg = model_io.load_model(tmp_path / "m")
    assert cfg == {"preset": "quick"} == model_io.load_config(tmp_path / "m")
    x = jnp.full((2, 3), 0.1, jnp.float32)
    np.testing.assert_array_equal(np.asarray(network.apply(p2, x).sdf), np.asarray(network.apply(params, x).sdf))
    assert set(atomic.load_npz(tmp_path / "m" / "params.npz")) >= {"backbone/layer_0/w", "constants/exterior_cap"}
    # fields at mesh-coordinate points: lengths scaled back by the normalisation
    cfg = {"normalization": {"center": [1.0, 2.0, 3.0], "scale": 2.0}}
    pts = np.array([[1.1, 2.0, 3.0], [0.8, 2.2, 2.9]])
    f = model_io.fields_at(p2, cfg, pts)
    xn = jnp.asarray((pts - np.array([1.0, 2.0, 3.0])) * 2.0, jnp.float32)
    np.testing.assert_allclose(f["sdf"], np.asarray(network.apply(params, xn).sdf) / 2.0, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(f["medial"], np.asarray(network.medial(params, xn)) / 2.0, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(f["medial_center"], np.asarray(network.medial_center(params, xn)) / 2.0 + [1.0, 2.0, 3.0],
                               rtol=1e-5, atol=1e-6)


def test_flatten_params_round_trip(key):
    params = network.init(key, training.preset("quick").network)
    flat = model_io.flatten_params(params)
    assert all(isinstance(v, np.ndarray) for v in flat.values()) and "heads/sdf/layer_0/b" in flat
    back = model_io.unflatten_params(flat)
    assert jax.tree_util.tree_structure(back) == jax.tree_util.tree_structure(params)
    with pytest.raises(ValueError, match="contains '/'"):
        model_io.flatten_params({"a/b": np.zeros(1)})


def test_not_a_model_directory(tmp_path):
    with pytest.raises(DmfInputError, match="not a model directory"):
        model_io.load_model(tmp_path)
    (tmp_path / "params.npz").write_bytes(b"garbage")
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(DmfInputError, match="cannot read the model"):
        model_io.load_model(tmp_path)


def test_a_model_saved_with_the_removed_grid_keys_loads_as_before(tmp_path, key):
    """config.json files written while the feature-grid encoding existed (removed in issue 23) hold its keys;
    without a grid (grid_levels 0) the model loads exactly as before, with a grid it is refused in one line."""
    net = training.preset("quick").network
    params = network.init(key, net)
    old = {**net.as_dict(), "grid_levels": 0, "grid_base": 16, "grid_features": 4, "grid_extent": 0.75}
    model_io.save_model(tmp_path / "old", params, {"network": old, "preset": "quick"})
    loaded, cfg = model_io.load_model(tmp_path / "old")
    assert cfg["network"] == old
    x = jnp.full((2, 3), 0.1, jnp.float32)
    np.testing.assert_array_equal(np.asarray(network.apply(loaded, x).sdf), np.asarray(network.apply(params, x).sdf))
    gridded = {k: np.asarray(v) for k, v in model_io.flatten_params(params).items()}
    gridded["grid/level_0"] = np.zeros((17, 17, 17, 4), np.float32)
    gridded["constants/grid_extent"] = np.float32(0.75)
    model_io.save_model(tmp_path / "grid", model_io.unflatten_params(gridded), {"network": {**old, "grid_levels": 1}})
    with pytest.raises(DmfInputError, match="config.json: network config: grid_levels is 1.*removed in issue 23"):
        model_io.load_model(tmp_path / "grid")
    model_io.save_model(tmp_path / "grid_no_config", model_io.unflatten_params(gridded), {})
    with pytest.raises(DmfInputError, match="params.npz: the params hold feature grids"):
        model_io.load_model(tmp_path / "grid_no_config")
