"""A trained model on disk: DIR/params.npz (flat "a/b/c" keys, loads with allow_pickle=False) and
DIR/config.json (network config, preset, source, normalisation and anything else the trainer records).

    params, config = load_model(dir)
    out = dmf.network.apply(params, normalization.to_normalized(x_mesh))   # x in normalised units
"""
from __future__ import annotations

import json
import pathlib

import numpy as np

from dmf import atomic
from dmf.errors import DmfInputError

PARAMS = "params.npz"
CONFIG = "config.json"


def _flatten(tree, prefix=""):
    out = {}
    for k, v in tree.items():
        if "/" in k:
            raise ValueError(f"parameter name {k!r} contains '/'")
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}/"))
        else:
            out[f"{prefix}{k}"] = np.asarray(v)
    return out


def _unflatten(flat):
    import jax.numpy as jnp

    root: dict = {}
    for name, value in flat.items():
        node = root
        *parents, leaf = name.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = jnp.asarray(value)
    return root


def save_model(directory, params, config_dict: dict) -> None:
    d = pathlib.Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    atomic.save_npz(d / PARAMS, _flatten(params))
    atomic.save_json(d / CONFIG, config_dict)


def load_model(directory):
    """(params, config_dict); raises DmfInputError if DIR is not a model directory."""
    d = pathlib.Path(directory)
    if not (d / PARAMS).is_file() or not (d / CONFIG).is_file():
        raise DmfInputError(f"{directory}: not a model directory (needs {PARAMS} and {CONFIG})")
    try:
        flat = atomic.load_npz(d / PARAMS)
        config = json.loads((d / CONFIG).read_text())
    except (OSError, ValueError) as e:
        raise DmfInputError(f"{directory}: cannot read the model ({e})") from None
    return _unflatten(flat), config


def load_normalization(config_dict: dict):
    from dmf.mesh import Normalization

    return Normalization.from_dict(config_dict["normalization"])
