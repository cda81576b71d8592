"""Checkpoints of a training run: ``checkpoint.npz`` (written atomically, loaded with allow_pickle=False)
holds the params, the solver state's leaves, the step, the data key and the phase (sgd or lbfgs)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dmf import atomic
from dmf.errors import DmfInputError
from dmf.model.model_io import flatten_params, unflatten_params


def save_checkpoint(path, params, state, step: int, key_data: np.ndarray, phase: str) -> None:
    arrays = {f"params/{k}": v for k, v in flatten_params(params).items()}
    for i, leaf in enumerate(jax.tree_util.tree_leaves(state)):
        arrays[f"state/{i:04d}"] = np.asarray(leaf)
    arrays["step"] = np.asarray(step, np.int64)
    arrays["key"] = np.asarray(key_data)
    arrays["phase"] = np.asarray(phase)
    atomic.save_npz(path, arrays)


def checkpoint_phase(path) -> str:
    """The phase a checkpoint was written in: its solver state's structure depends on it."""
    return str(atomic.load_npz(path)["phase"])


def load_checkpoint(path, state_template):
    """(params, state, step, key_data, phase) from a checkpoint; the state's structure comes from the template."""
    data = atomic.load_npz(path)
    params = unflatten_params({k[len("params/"):]: v for k, v in data.items() if k.startswith("params/")})
    leaves = [data[k] for k in sorted(k for k in data if k.startswith("state/"))]
    template_leaves, treedef = jax.tree_util.tree_flatten(state_template)
    if len(leaves) != len(template_leaves):
        raise DmfInputError(f"{path}: checkpoint does not match this configuration's solver state")
    state = jax.tree_util.tree_unflatten(
        treedef, [jnp.asarray(a, dtype=t.dtype) for a, t in zip(leaves, template_leaves)]
    )
    return params, state, int(data["step"]), data["key"], str(data["phase"])
