"""dmf.model.training.cache: a model is trained once per (source, preset, config, seed), then loaded."""
import json

import numpy as np
import pytest
from training_testing import icosphere_ply

from dmf import atomic
from dmf.errors import DmfInputError
from dmf.geometry import load_geometry
from dmf.model import model_io, training


@pytest.mark.slow
def test_trained_once_then_loaded(tmp_path):
    source = icosphere_ply(tmp_path)
    geometry = load_geometry(source)
    overrides = {"steps": 5, "lbfgs_steps": 0, "pool_surface": 512, "pool_volume": 512, "pool_medial": 256}
    models = tmp_path / "models"
    first = training.trained_model(geometry, source, "quick", models, seed=1, overrides=overrides, show_progress=False)
    assert not first.cached and first.train_seconds > 0
    config = training.preset("quick")
    assert first.train_config.steps == 5 and first.train_config.network == config.network
    assert first.directory == models / training.model_key(source, "quick", first.train_config, 1)
    assert first.directory.name.startswith(training.file_sha256(source)[:12] + "-quick-")
    for name in (model_io.PARAMS, model_io.CONFIG, training.LOG, training.METRICS, "checkpoint.npz"):
        assert (first.directory / name).is_file(), name
    assert first.config["source_sha256"] == training.file_sha256(source)
    metrics = json.loads((first.directory / training.METRICS).read_text())
    # The metrics of `dmf train` (the cache trains with its library function).
    assert list(metrics) == ["steps", "steps_done", "param_count", "wall_s", "pool_s", "final"]
    assert metrics["final"]["step"] == 5 and metrics["steps_done"] == 5

    again = training.trained_model(geometry, source, "quick", models, seed=1, overrides=overrides)
    assert again.cached and again.directory == first.directory and again.train_config == first.train_config
    assert again.train_seconds == metrics["wall_s"] and again.config == json.loads(json.dumps(first.config))
    flat = model_io.flatten_params(again.params)
    for name, value in model_io.flatten_params(first.params).items():
        np.testing.assert_array_equal(flat[name], value)
    # another seed is another model
    assert training.model_key(source, "quick", first.train_config, 2) != first.directory.name

    # a cached directory whose config does not read back as the requested one is refused
    cfg = json.loads((first.directory / model_io.CONFIG).read_text())
    cfg["train"]["log_every"] = 7
    (first.directory / model_io.CONFIG).write_text(json.dumps(cfg))
    # params.npz records the checksum of the config.json it was saved with
    with pytest.raises(DmfInputError, match="was not saved with this config.json"):
        training.trained_model(geometry, source, "quick", models, seed=1, overrides=overrides)
    # A model an older dmf wrote has no checksum: the cache's own comparison still refuses it.
    arrays = atomic.load_npz(first.directory / model_io.PARAMS)
    atomic.save_npz(first.directory / model_io.PARAMS, {k: v for k, v in arrays.items() if not k.startswith("__")})
    with pytest.warns(UserWarning, match="no checksum"), pytest.raises(DmfInputError, match="not the requested one"):
        training.trained_model(geometry, source, "quick", models, seed=1, overrides=overrides)
    cfg["train"]["log_evry"] = 7
    (first.directory / model_io.CONFIG).write_text(json.dumps(cfg))
    with pytest.warns(UserWarning, match="no checksum"), pytest.raises(DmfInputError, match="unknown keys 'log_evry'"):
        training.trained_model(geometry, source, "quick", models, seed=1, overrides=overrides)


def test_config_hash_ignores_key_order():
    assert training.config_hash({"a": 1, "b": [1, 2]}) == training.config_hash({"b": [1, 2], "a": 1})
    assert training.config_hash({"a": 1}) != training.config_hash({"a": 2})
