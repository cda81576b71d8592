"""The trained-model cache: a model per (source file, preset, train config, seed), trained once.

Models live under a cache folder as ``<sha256(source file)[:12]>-<preset>-<sha256(train config)[:8]>``, so a
rerun (or another experiment or benchmark on the same file and preset) loads the model instead of training
it again. A model is trained as `dmf train` trains it (run_dir.train_model_directory), into that folder.
"""
from __future__ import annotations

import json
import pathlib
import sys
from typing import Any, NamedTuple

from dmf.errors import DmfInputError
from dmf.model import model_io
from dmf.model.training.checkpoints import config_hash, file_sha256
from dmf.model.training.config import TrainConfig
from dmf.model.training.model_dir import METRICS, load_train_config
from dmf.model.training.run_dir import RunOptions, train_config, train_model_directory


class TrainedModel(NamedTuple):
    params: Any
    config: dict  # the model's config.json
    directory: pathlib.Path
    cached: bool  # loaded from the cache rather than trained by this call
    train_seconds: float | None  # wall time of the training that made it (from its metrics.json)
    train_config: TrainConfig


def model_key(source, preset: str, config: TrainConfig, seed: int) -> str:
    return f"{file_sha256(source)[:12]}-{preset}-{config_hash({'train': config.as_dict(), 'seed': seed})[:8]}"


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def trained_model(geometry, source, preset: str, models, seed: int = 0,
                  overrides: dict | None = None, show_progress: bool = True) -> TrainedModel:
    """The model of `source` (a mesh or PNG file) for the preset (+ overrides), trained once and cached."""
    options = RunOptions(preset=preset, seed=seed, overrides=dict(overrides or {}), show_progress=show_progress)
    config = train_config(options, [geometry])
    directory = pathlib.Path(models) / model_key(source, preset, config, seed)
    if model_io.is_model_directory(directory):
        params, config_dict = model_io.load_model(directory)
        # The key is a hash of the config; a directory whose config reads back differently was not written
        # by this code for this config (edited, or a hash collision), and its model would be the wrong one.
        if load_train_config(directory) != config:
            raise DmfInputError(f"{directory}: the cached model's train config is not the requested one; "
                                f"delete the directory to retrain")
        seconds = None
        if (directory / METRICS).is_file():
            seconds = json.loads((directory / METRICS).read_text()).get("wall_s")
        _say(f"using the cached model {directory}")
        return TrainedModel(params, config_dict, directory, True, seconds, config)
    _say(f"training {preset} preset on {source} -> {directory}")
    outcome = train_model_directory(source, directory, options, geometry=geometry)
    return TrainedModel(outcome.results[0].params, model_io.load_config(directory), directory, False, outcome.seconds,
                        config)
