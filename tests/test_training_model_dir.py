"""dmf.model.training.model_dir: what a trained model directory holds, in which order it is written, its
train config read back, and the run a directory already holds."""
import dataclasses
import json

import numpy as np
import pytest

from dmf.errors import DmfInputError
from dmf.geometry.mesh import Normalization
from dmf.model import model_io, network, training


class _Geometry:
    dim = 3
    normalization = Normalization(center=np.zeros(3), scale=1.0)

    def bounds(self, pad=0.0):
        return np.array([-0.5, -0.25, -0.125]) - pad, np.array([0.5, 0.25, 0.125]) + pad


def _model(tmp_path, key, **kw):
    config = training.preset("quick")
    params = network.init(key, config.network)
    source = tmp_path / "src.ply"
    source.write_bytes(b"a mesh file stands in here: model_config reads its bytes, not its mesh")
    config_dict = training.model_config(params, config, preset="quick", source=source,
                                        geometry=_Geometry(), seed=3, **kw)
    return params, config, config_dict


def test_model_config_records_provenance_in_order(tmp_path, key):
    _, config, d = _model(tmp_path, key)
    assert list(d) == ["network", "preset", "source", "source_sha256", "kind", "dim", "normalization", "bounds",
                       "seed", "train"]
    assert d["bounds"] == {"lo": [-0.5, -0.25, -0.125], "hi": [0.5, 0.25, 0.125]}
    assert d["kind"] == "mesh" and d["seed"] == 3 and d["train"] == config.as_dict()
    assert d["source_sha256"] == training.file_sha256(tmp_path / "src.ply")
    _, _, d = _model(tmp_path, key, source_sha256="ab" * 32)
    assert list(d)[:4] == ["network", "preset", "source", "source_sha256"] and d["source_sha256"] == "ab" * 32
    # A scene is named, not hashed, and its name is not made a path.
    params = network.init(key, config.network)
    d = training.model_config(params, config, preset="quick", source="torus", geometry=_Geometry(), seed=0)
    assert d["source"] == "torus" and d["scene"] == "torus" and "source_sha256" not in d


def test_model_config_records_the_network_that_trained_not_the_shapes_default(tmp_path, key):
    # The params' shapes cannot tell fourier_sigma: config.json recorded NetworkConfig's 16.0 for a 2.0 run.
    config = training.preset("quick")
    assert config.network.fourier_sigma == 2.0
    _, _, d = _model(tmp_path, key)
    assert d["network"] == config.network.as_dict()
    other = dataclasses.replace(config, network=dataclasses.replace(config.network, width=8))
    with pytest.raises(ValueError, match="not those of the train config's network"):
        training.model_config(network.init(key, config.network), other, preset="quick", source="torus",
                              geometry=_Geometry(), seed=0)


def test_model_config_accepts_constants_that_float32_rounds(key):
    # The paper preset's Fourier amplitude 1e-3 is 0.0010000000474974513 in float32: `dmf train --preset paper`
    # failed at its end on that before the constants were compared as the params store them.
    config = training.preset("paper")
    params = network.init(key, config.network)
    assert network.config_from_params(params).fourier_amplitude == 1e-3
    d = training.model_config(params, config, preset="paper", source="torus", geometry=_Geometry(), seed=0)
    assert d["network"]["fourier_amplitude"] == 1e-3
    odd = dataclasses.replace(config.network, fourier_amplitude=0.1, exterior_cap=2.7)
    assert network.config_from_params(network.init(key, odd)) == dataclasses.replace(odd, fourier_sigma=16.0)


def test_existing_run_compares_the_model_or_the_checkpoint_with_the_run(tmp_path, key):
    params, config, config_dict = _model(tmp_path, key)
    run = training.run_record(tmp_path / "src.ply", config, 3)
    d = tmp_path / "m"
    assert training.existing_run(d, run) == training.ExistingRun("nothing", 0, ())
    d.mkdir()
    training.save_checkpoint(d / training.CHECKPOINT, params, (), 7, np.zeros(2, np.uint32), "sgd", run)
    assert training.existing_run(d, run) == training.ExistingRun("a checkpoint", 7, ())
    assert training.existing_run(d, {**run, "seed": 4}).differences == ("seed (3, this run 4)",)
    training.save_trained_model(d, params, config_dict, [], {})
    assert training.model_run(model_io.load_config(d)) == run
    assert training.existing_run(d, run) == training.ExistingRun("a finished model", 7, ())
    scene_run = training.run_record("torus", config, 3)
    assert training.existing_run(d, scene_run).differences[0].startswith("source (sha256 ")
    old = {k: v for k, v in config_dict.items() if k != "source_sha256"}
    model_io.save_model(d, params, old)
    assert training.existing_run(d, run).differences == (training.NO_RUN_RECORD,)
    (d / training.EVAL).write_text("{}")
    training.discard_model(d)
    assert sorted(p.name for p in d.iterdir()) == [training.CHECKPOINT, training.LOG]
    training.discard_model(d)  # idempotent: --overwrite calls it after every checkpoint


def test_save_trained_model_writes_the_model_last(tmp_path, key, monkeypatch):
    params, config, config_dict = _model(tmp_path, key)
    log = [{"step": 10, "loss": 2.0, "seconds": 0.1}]
    metrics = {"steps": 100, "final": log[-1]}
    training.save_trained_model(tmp_path / "m", params, config_dict, log, metrics)
    assert model_io.is_model_directory(tmp_path / "m")
    assert json.loads((tmp_path / "m" / training.METRICS).read_text()) == metrics
    assert training.read_log(tmp_path / "m" / training.LOG) == log
    assert model_io.load_config(tmp_path / "m") == json.loads(json.dumps(config_dict))
    assert training.load_train_config(tmp_path / "m") == config

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(model_io, "save_model", interrupted)
    with pytest.raises(KeyboardInterrupt):
        training.save_trained_model(tmp_path / "n", params, config_dict, log, metrics)
    assert (tmp_path / "n" / training.METRICS).is_file() and not model_io.is_model_directory(tmp_path / "n")


def test_load_train_config_rejects_unknown_keys_and_a_missing_config(tmp_path, key):
    params, _, config_dict = _model(tmp_path, key)
    config_dict["train"]["weights"]["volume_sdff"] = 1.0
    model_io.save_model(tmp_path / "m", params, config_dict)
    with pytest.raises(DmfInputError, match="loss weights: unknown keys 'volume_sdff'"):
        training.load_train_config(tmp_path / "m")
    model_io.save_model(tmp_path / "n", params, {"preset": "quick"})
    with pytest.raises(DmfInputError, match="records no train config"):
        training.load_train_config(tmp_path / "n")


def test_model_config_reads_config_json_as_its_fields(tmp_path, key):
    _, config, config_dict = _model(tmp_path, key)
    model_io.save_model(tmp_path / "m", network.init(key, config.network), config_dict)
    typed = model_io.load_model_config(tmp_path / "m")
    assert (typed.dim, typed.kind, typed.preset, typed.seed, typed.scene) == (3, "mesh", "quick", 3, None)
    assert typed.source == config_dict["source"] and typed.source_sha256 == training.file_sha256(tmp_path / "src.ply")
    assert typed.network == config.network and training.TrainConfig.from_dict(typed.train) == config
    assert np.array_equal(typed.normalization.center, np.zeros(3)) and typed.normalization.scale == 1.0
    assert typed.bounds == ((-0.5, -0.25, -0.125), (0.5, 0.25, 0.125))
    assert typed.run_record() == training.run_record(tmp_path / "src.ply", config, 3)
    # What an older dmf wrote: the network alone, so no run record, no frame and the network's dimension.
    older = model_io.ModelConfig.from_dict({"network": dataclasses.replace(config.network, dim=2).as_dict()})
    assert (older.dim, older.normalization, older.bounds, older.train, older.run_record()) == (2, None, None, None, None)
    with pytest.raises(DmfInputError, match="normalization or bounds cannot be read"):
        model_io.ModelConfig.from_dict({**config_dict, "bounds": {"lo": 1}})
