"""Training of the deep medial field with jaxopt: presets, fixed sample pools, jitted steps, checkpoints,
the trained-model directory and the trained-model cache.

    config = training.preset("quick", geometry.dim)
    result = training.train(geometry, config, seed=0, checkpoint_path=out / "checkpoint.npz")

Modules: config (TrainConfig, presets), pools (exact ground truth pools, per-step batches), solvers (the
objective, jaxopt solvers), checkpoints, loop (train, the log), model_dir (what a trained model directory
holds), run_dir (a source or a group trained into model directories: `dmf train`'s library half), cache
(train once per source, preset, config and seed).
"""
from dmf.model.training.cache import TrainedModel, model_key, trained_model
from dmf.model.training.checkpoints import (CHECKPOINT, NO_RUN_RECORD, checkpoint_info, checkpoint_phase, config_hash,
                                            file_sha256, load_checkpoint, run_differences, run_record, save_checkpoint,
                                            source_identity)
from dmf.model.training.config import DEFAULT_BACKFACE_WEIGHT, PRESETS, TrainConfig, preset, with_backface_head
from dmf.model.training.loop import LOG, LOG_COLUMNS, TrainResult, data_parallel_mesh, read_log, train, write_log
from dmf.model.training.model_dir import (EVAL, METRICS, ExistingRun, discard_model, existing_run, load_train_config,
                                          model_config, model_run, save_trained_model)
from dmf.model.training.pools import Pools, build_pools, needs_exact_medial, needs_exact_sdf, sample_batch
from dmf.model.training.run_dir import RunInterrupted, RunOptions, RunOutcome, train_config, train_model_directory
from dmf.model.training.solvers import make_lbfgs, make_objective, make_solver, split_constants

__all__ = [
    "CHECKPOINT", "DEFAULT_BACKFACE_WEIGHT", "EVAL", "LOG", "LOG_COLUMNS", "METRICS", "NO_RUN_RECORD", "PRESETS", "ExistingRun", "Pools",
    "RunInterrupted", "RunOptions", "RunOutcome", "TrainConfig", "TrainResult", "TrainedModel", "build_pools", "checkpoint_info", "checkpoint_phase",
    "config_hash", "data_parallel_mesh", "discard_model", "existing_run", "file_sha256", "load_checkpoint", "load_train_config",
    "make_lbfgs", "make_objective", "make_solver", "model_config", "model_key", "model_run", "needs_exact_medial",
    "needs_exact_sdf", "preset", "read_log", "run_differences", "run_record", "sample_batch", "save_checkpoint",
    "save_trained_model", "source_identity", "split_constants", "train", "train_config",
    "train_model_directory", "trained_model", "with_backface_head", "write_log",
]
