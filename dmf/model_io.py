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


def fields_at(params, config_dict: dict, points, chunk: int = 16384) -> dict[str, np.ndarray]:
    """The trained field at points in *mesh* coordinates, in mesh units (for `dmf fields MODEL_DIR`).

    Keys: sdf, grad (autodiff ∇Φ, unit-free), grad_head (the g head), medial (M), medial_inner,
    medial_outer (M⁻, M⁺, capped outside by construction), medial_center (proj_M, mesh coordinates)."""
    import jax
    import jax.numpy as jnp

    from dmf import network

    norm = load_normalization(config_dict)
    x = norm.to_normalized(np.asarray(points, np.float64)).astype(np.float32)

    @jax.jit
    def fn(p):
        out = network.apply(params, p)
        phi, grad = network.sdf_and_gradient(params, p)
        m = jnp.where(out.sdf < 0, out.medial_inner, out.medial_outer)
        return {"sdf": phi, "grad": grad, "grad_head": out.grad, "medial": m, "medial_inner": out.medial_inner,
                "medial_outer": out.medial_outer, "medial_center": network.medial_center_from(p, phi, grad, m)}

    from dmf.evaluate import chunked

    out = chunked(fn, x, chunk) if x.shape[0] else {}
    for k in ("sdf", "medial", "medial_inner", "medial_outer"):
        out[k] = norm.length_to_mesh(out[k].astype(np.float64))
    out["medial_center"] = norm.to_mesh(out["medial_center"].astype(np.float64))
    return out
