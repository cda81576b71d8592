"""The trained-model directory that training writes: train_log.csv, metrics.json, then params.npz and
config.json (dmf.model.model_io's model), and its train config read back."""
from __future__ import annotations

import pathlib

from dmf import atomic
from dmf.errors import DmfInputError
from dmf.model import model_io, network
from dmf.model.training.config import TrainConfig
from dmf.model.training.loop import LOG, write_log

METRICS = "metrics.json"


def model_config(params, config: TrainConfig, *, preset: str, source, geometry, seed: int,
                 source_sha256: str | None = None) -> dict:
    """config.json of a trained model: the architecture, where it came from and the train config."""
    d = {
        "network": network.config_from_params(params).as_dict(),
        "preset": preset,
        "source": str(pathlib.Path(source).resolve()),
    }
    if source_sha256 is not None:
        d["source_sha256"] = source_sha256
    d.update({
        "kind": "mesh" if geometry.dim == 3 else "silhouette",
        "dim": geometry.dim,
        "normalization": geometry.normalization.as_dict(),
        "seed": seed,
        "train": config.as_dict(),
    })
    return d


def save_trained_model(directory, params, config_dict: dict, log: list[dict], metrics: dict) -> None:
    """Write a trained model directory, each file atomically. params.npz and config.json come last, so a
    directory counts as a model (model_io.is_model_directory) only once every file is there."""
    d = pathlib.Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    write_log(d / LOG, log)
    atomic.save_json(d / METRICS, metrics)
    model_io.save_model(d, params, config_dict)


def load_train_config(directory) -> TrainConfig:
    """The TrainConfig a model directory was trained with (DmfInputError if it records none or an unknown key)."""
    config_dict = model_io.load_config(directory)
    if "train" not in config_dict:
        raise DmfInputError(f"{directory}: config.json records no train config")
    return TrainConfig.from_dict(config_dict["train"])
