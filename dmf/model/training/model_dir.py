"""The trained-model directory that training writes: train_log.csv, checkpoint.npz while it trains, then
metrics.json, params.npz and config.json (dmf.model.model_io's model); its train config read back, and the
run (checkpoints.run_record) that a directory already holds."""
from __future__ import annotations

import contextlib
import dataclasses
import pathlib
from typing import NamedTuple

from dmf import atomic
from dmf.errors import DmfInputError
from dmf.model import model_io, network
from dmf.model.training.checkpoints import CHECKPOINT, checkpoint_info, run_differences, source_identity
from dmf.model.training.config import TrainConfig
from dmf.model.training.loop import LOG, write_log

METRICS = "metrics.json"
EVAL = "eval.json"  # dmf eval's measurements of the model beside them


def model_config(params, config: TrainConfig, *, preset: str, source, geometry, seed: int,
                 source_sha256: str | None = None) -> dict:
    """config.json of a trained model: the architecture, where it came from and the train config.

    The source is recorded as its sha256 for a file and as ``scene`` for a scene name, so that config.json
    holds the run record (model_run) of the run that trained the params."""
    # The params cannot tell fourier_sigma (B is a draw scaled by it, not a shape), so the network recorded is
    # the one that trained them; the rest of it must agree with their shapes and constants.
    trained = dataclasses.replace(config.network, dim=geometry.dim)
    recovered = network.config_from_params(params)
    if network.float32_constants(dataclasses.replace(trained, fourier_sigma=recovered.fourier_sigma)) != recovered:
        raise ValueError(f"the params are not those of the train config's network ({recovered} vs {trained})")
    identity = source_identity(source)
    lo, hi = geometry.bounds(0.0)
    d = {
        "network": trained.as_dict(),
        "preset": preset,
        "source": str(pathlib.Path(source).resolve()) if "sha256" in identity else str(source),
    }
    if "sha256" in identity:
        d["source_sha256"] = identity["sha256"] if source_sha256 is None else source_sha256
    else:
        d["scene"] = identity["scene"]
    d.update({
        "kind": "mesh" if geometry.dim == 3 else "silhouette",
        "dim": geometry.dim,
        "normalization": geometry.normalization.as_dict(),
        # The solid's box in the normalised frame, so that a render of the model frames the shape exactly as a
        # render of its mesh does (the normalised cube would centre and size the view differently).
        "bounds": {"lo": [float(v) for v in lo], "hi": [float(v) for v in hi]},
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
    train = model_io.load_model_config(directory).train
    if train is None:
        raise DmfInputError(f"{directory}: config.json records no train config")
    return TrainConfig.from_dict(train)


def model_run(config_dict: dict) -> dict | None:
    """The run record of a model's config.json (None if it records none: an older dmf wrote it)."""
    return model_io.ModelConfig.from_dict(config_dict).run_record()


class ExistingRun(NamedTuple):
    holds: str  # "nothing", "a checkpoint" or "a finished model"
    step: int  # the checkpoint's step (0 without one)
    differences: tuple[str, ...]  # how its run differs from the one asked for (run_differences); () if the same


def existing_run(directory, run: dict) -> ExistingRun:
    """What a model directory already holds, compared with `run`: a finished model counts before a
    checkpoint (the last checkpoint of a finished run stays beside its model). DmfInputError if its
    config.json or checkpoint cannot be read."""
    d = pathlib.Path(directory)
    checkpoint = d / CHECKPOINT
    if model_io.is_model_directory(d):
        step = checkpoint_info(checkpoint)[0] if checkpoint.is_file() else 0
        return ExistingRun("a finished model", step,
                           tuple(run_differences(model_io.load_model_config(d).run_record(), run)))
    if checkpoint.is_file():
        step, recorded = checkpoint_info(checkpoint)
        return ExistingRun("a checkpoint", step, tuple(run_differences(recorded, run)))
    return ExistingRun("nothing", 0, ())


def discard_model(directory) -> None:
    """Remove a model's files (params.npz first: without it the directory no longer counts as a model), so
    that a retrained directory never shows the old model under the new run. The checkpoint and the log are
    the new run's own by then."""
    d = pathlib.Path(directory)
    for name in (model_io.PARAMS, model_io.CONFIG, METRICS, EVAL):
        with contextlib.suppress(FileNotFoundError):
            (d / name).unlink()
