"""Checkpoints of a training run: ``checkpoint.npz`` (written atomically, loaded with allow_pickle=False)
holds the params, the solver state's leaves, the step, the data key, the phase (sgd or lbfgs) and the run
it belongs to.

A run is named by its run record, ``{"source": ..., "train": ..., "seed": ...}``: the source's identity
(``{"sha256": ...}`` of a file, ``{"scene": name}`` of an analytic scene), the full train config as JSON and
the seed. A checkpoint continues only the run of the same record; anything else would leave one source's
weights under another's config.
"""
from __future__ import annotations

import hashlib
import json
import pathlib
import zipfile

import jax
import jax.numpy as jnp
import numpy as np

from dmf import atomic, inputs
from dmf.errors import DmfInputError
from dmf.model.model_io import flatten_params, unflatten_params
from dmf.model.network import RETIRED_GRID_KEYS
from dmf.model.training.config import TrainConfig

CHECKPOINT = "checkpoint.npz"
NO_RUN_RECORD = "no run record (an older dmf wrote it, so it cannot tell whether it is this run)"
# What a damaged or foreign .npz raises on the way in, besides our own DmfInputError.
_READ_ERRORS = (DmfInputError, OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile)


def file_sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def config_hash(config_dict: dict) -> str:
    """A hash of a JSON-able dict that its key order does not change: the names of cached models and pools."""
    return hashlib.sha256(json.dumps(config_dict, sort_keys=True, default=str).encode()).hexdigest()


def source_identity(source) -> dict:
    """A file by its content (a path can be reused for another mesh, and x/mesh.ply and y/mesh.ply share a
    name), an analytic scene by its name (its geometry is code)."""
    p = pathlib.Path(str(source))
    if p.is_file():
        return {"sha256": file_sha256(p)}
    return {"scene": str(source)}


def run_record(source, config: TrainConfig, seed: int) -> dict:
    """The run record of training `config` on `source` with `seed`, in its JSON form (tuples as lists), so
    that it compares equal to one read back from a file."""
    return json.loads(json.dumps({"source": source_identity(source), "train": config.as_dict(), "seed": int(seed)}))


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _short_source(source: dict) -> str:
    if "sha256" in source:
        return f"sha256 {str(source['sha256'])[:12]}"
    return f"scene {source.get('scene')!r}" if "scene" in source else "unknown"


def run_differences(recorded: dict | None, wanted: dict) -> list[str]:
    """How the recorded run differs from the wanted one, one phrase per part (empty: the same run)."""
    if recorded is None:
        return [NO_RUN_RECORD]
    out = []
    if recorded.get("source") != wanted["source"]:
        out.append(f"source ({_short_source(recorded.get('source') or {})}, this run {_short_source(wanted['source'])})")
    a, b = _flat(recorded.get("train") or {}), _flat(wanted["train"])
    # A run recorded before issue 23 names the removed feature-grid keys; where they say "no grid" it is the
    # same run as one recorded after (a gridded one still differs, in grid_levels).
    if a.get("network.grid_levels", 0) == 0:
        a = {k: v for k, v in a.items() if k.removeprefix("network.") not in RETIRED_GRID_KEYS}
    keys = sorted(k for k in set(a) | set(b) if a.get(k, ...) != b.get(k, ...))
    if keys:
        shown = "; ".join(f"{k} {a.get(k, 'unset')}, this run {b.get(k, 'unset')}" for k in keys[:4])
        out.append(f"config ({shown}{'; ...' if len(keys) > 4 else ''})")
    if recorded.get("seed") != wanted["seed"]:
        out.append(f"seed ({recorded.get('seed')}, this run {wanted['seed']})")
    return out


def _read(path) -> dict:
    """The checkpoint's arrays, verified against the checksum it carries. A checkpoint without one was written
    by an older dmf; it is refused like any other checkpoint that cannot be trusted (the run starts over with
    --overwrite)."""
    try:
        data, _, checked = inputs.verified_arrays(atomic.load_npz(path), path)
    except _READ_ERRORS as e:
        raise DmfInputError(f"{path}: not a readable checkpoint ({str(e)[:200]})") from None
    if not checked:
        raise DmfInputError(f"{path}: not a readable checkpoint (it has no checksum: an older dmf wrote it)")
    return data


def save_checkpoint(path, params, state, step: int, key_data: np.ndarray, phase: str, run: dict | None = None) -> None:
    arrays = {f"params/{k}": v for k, v in flatten_params(params).items()}
    for i, leaf in enumerate(jax.tree_util.tree_leaves(state)):
        arrays[f"state/{i:04d}"] = np.asarray(leaf)
    arrays["step"] = np.asarray(step, np.int64)
    arrays["key"] = np.asarray(key_data)
    arrays["phase"] = np.asarray(phase)
    if run is not None:
        # A unicode scalar array: it loads without pickles, unlike an object array of a dict.
        arrays["run"] = np.asarray(json.dumps(run, sort_keys=True))
    # The checksum covers the run record too, so the arrays and the run they belong to travel as one. The
    # previous checkpoint stays in place until this one is complete (atomic rename).
    atomic.save_npz(path, inputs.with_checksum(arrays))


def checkpoint_info(path) -> tuple[int, dict | None]:
    """(step, run record or None for a checkpoint written before runs were recorded); DmfInputError if the
    file is not a readable checkpoint."""
    data = _read(path)
    try:
        step = int(data["step"])
        run = json.loads(str(data["run"])) if "run" in data else None
    except (KeyError, TypeError, ValueError) as e:
        raise DmfInputError(f"{path}: not a readable checkpoint ({str(e)[:200]})") from None
    if run is not None and not isinstance(run, dict):
        raise DmfInputError(f"{path}: not a readable checkpoint (its run record is not an object)")
    return step, run


def checkpoint_phase(path) -> str:
    """The phase a checkpoint was written in: its solver state's structure depends on it."""
    data = _read(path)
    if "phase" not in data:
        raise DmfInputError(f"{path}: not a readable checkpoint (no phase)")
    return str(data["phase"])


def load_checkpoint(path, state_template):
    """(params, state, step, key_data, phase) from a checkpoint; the state's structure comes from the template."""
    data = _read(path)
    missing = [k for k in ("step", "key", "phase") if k not in data]
    if missing:
        raise DmfInputError(f"{path}: not a readable checkpoint (no {', '.join(missing)})")
    params = unflatten_params({k[len("params/"):]: v for k, v in data.items() if k.startswith("params/")})
    leaves = [data[k] for k in sorted(k for k in data if k.startswith("state/"))]
    template_leaves, treedef = jax.tree_util.tree_flatten(state_template)
    if len(leaves) != len(template_leaves) or any(np.shape(a) != np.shape(t) for a, t in zip(leaves, template_leaves)):
        raise DmfInputError(f"{path}: checkpoint does not match this configuration's solver state")
    state = jax.tree_util.tree_unflatten(
        treedef, [jnp.asarray(a, dtype=t.dtype) for a, t in zip(leaves, template_leaves)]
    )
    return params, state, int(data["step"]), data["key"], str(data["phase"])
