"""dmf.model.training.config: the presets, and TrainConfig's dict round trip that rejects unknown keys."""
import dataclasses
import json

import pytest

from dmf.errors import DmfInputError
from dmf.model import training


@pytest.mark.parametrize("name", training.PRESETS)
@pytest.mark.parametrize("dim", [2, 3])
def test_presets_round_trip_through_json(name, dim):
    config = training.preset(name, dim)
    assert config.network.dim == dim
    assert training.TrainConfig.from_dict(json.loads(json.dumps(config.as_dict()))) == config


def test_unknown_preset_is_an_input_error():
    with pytest.raises(DmfInputError, match="unknown preset 'fast'"):
        training.preset("fast")


def test_from_dict_fills_missing_keys_with_their_defaults():
    d = training.preset("quick").as_dict()
    del d["log_every"], d["weights"]["eikonal"], d["network"]["medial_sharpness"]
    config = training.TrainConfig.from_dict(d)
    assert config.log_every == training.TrainConfig.log_every
    assert config.weights.eikonal == type(config.weights).eikonal
    assert config.network.medial_sharpness == type(config.network).medial_sharpness


@pytest.mark.parametrize("where, what", [((), "train config"), (("network",), "network config"),
                                         (("weights",), "loss weights")])
def test_from_dict_rejects_unknown_keys_by_name(where, what):
    d = training.preset("quick").as_dict()
    node = d
    for k in where:
        node = node[k]
    node["learning_rat"] = 1.0
    node["zz_extra"] = 0
    with pytest.raises(DmfInputError, match=f"{what}: unknown keys 'learning_rat', 'zz_extra'"):
        training.TrainConfig.from_dict(d)


def test_replace_keeps_the_config_frozen():
    config = dataclasses.replace(training.preset("quick"), steps=7)
    assert config.steps == 7
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.steps = 8
