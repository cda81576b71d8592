"""A trained model on disk: DIR/params.npz (flat "a/b/c" keys, loads with allow_pickle=False) and
DIR/config.json (network config, preset, source, normalisation and anything else the trainer records).

    params, config = load_model(dir)
    out = dmf.model.network.apply(params, normalization.to_normalized(x_mesh))   # x in normalised units
"""
from __future__ import annotations

import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from dmf import atomic
from dmf.chunking import map_chunked
from dmf.errors import DmfInputError
from dmf.geometry.mesh import Normalization
from dmf.model import network

PARAMS = "params.npz"
CONFIG = "config.json"


def flatten_params(tree, prefix: str = "") -> dict[str, np.ndarray]:
    """A nested dict of arrays as one flat dict with "a/b/c" keys (what an npz holds)."""
    out = {}
    for k, v in tree.items():
        if "/" in k:
            raise ValueError(f"parameter name {k!r} contains '/'")
        if isinstance(v, dict):
            out.update(flatten_params(v, f"{prefix}{k}/"))
        else:
            out[f"{prefix}{k}"] = np.asarray(v)
    return out


def unflatten_params(flat) -> dict:
    """The inverse of flatten_params, with jax arrays at the leaves."""
    root: dict = {}
    for name, value in flat.items():
        node = root
        *parents, leaf = name.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = jnp.asarray(value)
    return root


def is_model_directory(directory) -> bool:
    """Whether DIR holds a complete model (its writers put params.npz and config.json last)."""
    d = pathlib.Path(directory)
    return (d / PARAMS).is_file() and (d / CONFIG).is_file()


def save_model(directory, params, config_dict: dict) -> None:
    d = pathlib.Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    atomic.save_npz(d / PARAMS, flatten_params(params))
    atomic.save_json(d / CONFIG, config_dict)


def load_config(directory) -> dict:
    """DIR/config.json; raises DmfInputError if DIR is not a model directory."""
    d = pathlib.Path(directory)
    if not is_model_directory(d):
        raise DmfInputError(f"{directory}: not a model directory (needs {PARAMS} and {CONFIG})")
    try:
        return json.loads((d / CONFIG).read_text())
    except (OSError, ValueError) as e:
        raise DmfInputError(f"{directory}: cannot read the model ({e})") from None


def load_model(directory):
    """(params, config_dict); raises DmfInputError if DIR is not a model directory."""
    config = load_config(directory)
    try:
        flat = atomic.load_npz(pathlib.Path(directory) / PARAMS)
    except (OSError, ValueError) as e:
        raise DmfInputError(f"{directory}: cannot read the model ({e})") from None
    return unflatten_params(flat), config


def load_normalization(config_dict: dict) -> Normalization:
    return Normalization.from_dict(config_dict["normalization"])


def fields_at(params, config_dict: dict, points, chunk: int = 16384) -> dict[str, np.ndarray]:
    """The trained field at points in *mesh* coordinates, in mesh units (for `dmf fields MODEL_DIR`).

    Keys: sdf, grad (autodiff ∇Φ, unit-free), grad_head (the g head), medial (M), medial_inner,
    medial_outer (M⁻, M⁺, capped outside by construction), medial_center (proj_M, mesh coordinates)."""
    norm = load_normalization(config_dict)
    x = norm.to_normalized(np.asarray(points, np.float64)).astype(np.float32)

    @jax.jit
    def fn(p):
        out = network.apply(params, p)
        phi, grad = network.sdf_and_gradient(params, p)
        m = network.signed_medial(out)
        return {"sdf": phi, "grad": grad, "grad_head": out.grad, "medial": m, "medial_inner": out.medial_inner,
                "medial_outer": out.medial_outer, "medial_center": network.medial_center_from(p, phi, grad, m)}

    out = map_chunked(fn, x, chunk) if x.shape[0] else {}
    for k in ("sdf", "medial", "medial_inner", "medial_outer"):
        out[k] = norm.length_to_mesh(out[k].astype(np.float64))
    out["medial_center"] = norm.to_mesh(out["medial_center"].astype(np.float64))
    return out
