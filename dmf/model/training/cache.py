"""The trained-model cache: a model per (source file, preset, train config, seed), trained once.

Models live under a cache folder as ``<sha256(source file)[:12]>-<preset>-<sha256(train config)[:8]>``, so a
rerun (or another experiment or benchmark on the same file and preset) loads the model instead of training
it again.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib
import sys
import time
from typing import Any, NamedTuple

from dmf.errors import DmfInputError
from dmf.model import model_io, network
from dmf.model.training.checkpoints import file_sha256, run_record
from dmf.model.training.config import TrainConfig, preset as preset_config
from dmf.model.training.loop import train
from dmf.model.training.model_dir import METRICS, load_train_config, model_config, save_trained_model
from dmf.model.training.pools import build_pools


def config_hash(config_dict: dict) -> str:
    return hashlib.sha256(json.dumps(config_dict, sort_keys=True, default=str).encode()).hexdigest()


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
    config = preset_config(preset, geometry.dim)
    if overrides:
        config = dataclasses.replace(config, **overrides)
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
    directory.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    pools = build_pools(geometry, config, seed)
    result = train(geometry, config, seed=seed, checkpoint_path=directory / "checkpoint.npz",
                   show_progress=show_progress, pools=pools, run=run_record(source, config, seed))
    config_dict = model_config(result.params, config, preset=preset, source=source, geometry=geometry,
                               seed=seed, source_sha256=file_sha256(source))
    wall = time.perf_counter() - t0
    metrics = {"steps": config.steps + config.lbfgs_steps, "param_count": network.param_count(result.params),
               "wall_s": round(wall, 3), "pool_s": round(result.pool_seconds, 3),
               "final": result.log[-1] if result.log else {}}
    save_trained_model(directory, result.params, config_dict, result.log, metrics)
    return TrainedModel(result.params, config_dict, directory, False, wall, config)
