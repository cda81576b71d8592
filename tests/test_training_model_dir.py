"""dmf.model.training.model_dir: what a trained model directory holds, in which order it is written, and its
train config read back."""
import json

import numpy as np
import pytest

from dmf.errors import DmfInputError
from dmf.geometry.mesh import Normalization
from dmf.model import model_io, network, training


class _Geometry:
    dim = 3
    normalization = Normalization(center=np.zeros(3), scale=1.0)


def _model(tmp_path, key, **kw):
    config = training.preset("quick")
    params = network.init(key, config.network)
    config_dict = training.model_config(params, config, preset="quick", source=tmp_path / "src.ply",
                                        geometry=_Geometry(), seed=3, **kw)
    return params, config, config_dict


def test_model_config_records_provenance_in_order(tmp_path, key):
    _, config, d = _model(tmp_path, key)
    assert list(d) == ["network", "preset", "source", "kind", "dim", "normalization", "seed", "train"]
    assert d["kind"] == "mesh" and d["seed"] == 3 and d["train"] == config.as_dict()
    _, _, d = _model(tmp_path, key, source_sha256="ab" * 32)
    assert list(d)[:4] == ["network", "preset", "source", "source_sha256"]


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
