"""A trained model on disk: DIR/params.npz (flat "a/b/c" keys, loads with allow_pickle=False) and
DIR/config.json (network config, preset, source, normalisation and anything else the trainer records).

    params, config = load_model(dir)
    out = dmf.model.network.apply(params, normalization.to_normalized(x_mesh))   # x in normalised units
"""
from __future__ import annotations

import dataclasses
import functools
import json
import math
import pathlib
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from dmf import atomic, inputs
from dmf.chunking import map_chunked
from dmf.errors import DmfInputError
from dmf.geometry.mesh import Normalization
from dmf.model import network

PARAMS = "params.npz"
CONFIG = "config.json"
# Bounds on a config.json's network beyond which it is corrupt, not a model: checking the params builds the
# network's shapes, and a flipped digit must not make that check trace a million layers.
MAX_LAYERS = 64
MAX_WIDTH = 1 << 16
# The network divides by these (softplus β, the smooth max's k) or takes a logit against the cap.
POSITIVE = ("softplus_beta", "exterior_cap", "medial_sharpness", "backface_extent")
FLOAT32_MAX = float(np.finfo(np.float32).max)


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
    # params.npz carries the checksum of its arrays and of the config.json written beside it, so that a damaged
    # file, or a params.npz and a config.json of two different models, is refused on loading.
    atomic.save_npz(d / PARAMS, inputs.with_checksum(flatten_params(params), config_dict))
    atomic.save_json(d / CONFIG, config_dict)


def load_config(directory) -> dict:
    """DIR/config.json as a dict; raises DmfInputError if DIR is not a model directory or the file is not a
    JSON object."""
    d = pathlib.Path(directory)
    if not is_model_directory(d):
        raise DmfInputError(f"{directory}: not a model directory (needs {PARAMS} and {CONFIG})")
    try:
        config = json.loads((d / CONFIG).read_text())
    except (OSError, ValueError, RecursionError) as e:
        raise DmfInputError(f"{directory}: cannot read the model ({d / CONFIG}: {str(e)[:200]})") from None
    if not isinstance(config, dict):
        raise DmfInputError(f"{directory}: cannot read the model ({d / CONFIG} is not a JSON object)")
    return config


Bounds = tuple[tuple[float, ...], tuple[float, ...]]


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """A model's config.json, typed: what its readers take from it. What an older dmf did not record is None.
    The train config stays its JSON (dmf.model.training.load_train_config reads it as a TrainConfig)."""

    dim: int
    network: network.NetworkConfig | None
    preset: str | None
    source: str | None  # the path (resolved) of a file, or a scene's name
    source_sha256: str | None  # a file's content hash
    scene: str | None  # a scene's name
    kind: str | None  # "mesh" or "silhouette"
    normalization: Normalization | None  # the source's units to the normalised frame of the field
    bounds: Bounds | None  # the solid's box in the normalised frame
    seed: int | None
    train: dict | None

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        """config.json's dict as read (load_config, load_model); DmfInputError if a recorded part is malformed."""
        net = network.NetworkConfig.from_dict(d["network"]) if isinstance(d.get("network"), dict) else None
        try:
            norm = Normalization.from_dict(d["normalization"]) if d.get("normalization") else None
            bounds = model_bounds(d, None)
        except (KeyError, TypeError, ValueError) as e:
            raise DmfInputError(f"{CONFIG}: its normalization or bounds cannot be read ({type(e).__name__}: "
                                f"{str(e)[:100]})") from None
        dim = d.get("dim")
        if dim is None:
            dim = net.dim if net is not None else (int(np.asarray(norm.center).size) if norm is not None else 3)
        return cls(dim=int(dim), network=net, preset=d.get("preset"), source=d.get("source"),
                   source_sha256=d.get("source_sha256"), scene=d.get("scene"), kind=d.get("kind"),
                   normalization=norm, bounds=bounds, seed=d.get("seed"),
                   train=d["train"] if isinstance(d.get("train"), dict) else None)

    def run_record(self) -> dict | None:
        """The run record (dmf.model.training.run_record) of the run that trained the params; None if
        config.json records none (an older dmf wrote it)."""
        if self.source_sha256 is not None:
            source = {"sha256": self.source_sha256}
        elif self.scene is not None:
            source = {"scene": self.scene}
        else:
            return None
        if self.train is None or self.seed is None:
            return None
        return {"source": source, "train": self.train, "seed": self.seed}


def load_model_config(directory) -> ModelConfig:
    """DIR/config.json as a ModelConfig (DmfInputError as load_config, or for a malformed part)."""
    config = load_config(directory)
    try:
        return ModelConfig.from_dict(config)
    except DmfInputError as e:
        raise DmfInputError(f"{directory}: {e}") from None


def load_model(directory):
    """(params, config_dict); raises DmfInputError naming the file if DIR is not a model directory, a file is
    corrupt, or params.npz does not hold the network config.json describes (its names, shapes, float dtypes,
    constants), or holds NaN or inf, or its checksum shows that it was changed or belongs to another config.json.
    A params.npz without a checksum (an older dmf wrote it) is checked for all the rest, with a warning."""
    config = load_config(directory)
    path = pathlib.Path(directory) / PARAMS
    try:
        flat = atomic.load_npz(path)
    except DmfInputError as e:
        raise DmfInputError(f"{directory}: cannot read the model ({e})") from None
    except (OSError, ValueError) as e:
        raise DmfInputError(f"{directory}: cannot read the model ({path}: {str(e)[:200]})") from None
    flat, config_checksum, checked = inputs.verified_arrays(flat, path)
    if not checked:
        warnings.warn(f"{path} has no checksum (an older dmf wrote it): its arrays are checked, not verified")
    net = _network_config(config, flat, pathlib.Path(directory))
    flat = checked_params(flat, net, path)
    if "normalization" in config:
        _check_normalization(config["normalization"], net.dim, pathlib.Path(directory) / CONFIG)
    if "bounds" in config:
        _check_bounds(config["bounds"], net.dim, pathlib.Path(directory) / CONFIG)
    # Last, so that a config.json edited by hand is reported by what no longer fits, where something does not.
    inputs.check_config_checksum(config_checksum, config, path, CONFIG)
    return unflatten_params(flat), config


def checked_params(flat: dict, net: network.NetworkConfig, path) -> dict[str, np.ndarray]:
    """The flat params as the network of `net` expects them (float32, finite); DmfInputError naming `path`
    and the first thing that differs otherwise."""
    try:
        expected = _expected_params(net)
    except (ValueError, TypeError, ArithmeticError) as e:  # init's own checks (e.g. the cap's logit) refuse it
        raise DmfInputError(f"{path}: the network of {CONFIG} cannot be built ({str(e)[:100]})") from None
    missing, extra = sorted(set(expected) - set(flat)), sorted(set(flat) - set(expected))
    if missing or extra:
        parts = ([f"missing {', '.join(missing[:3])}{' ...' if len(missing) > 3 else ''}"] if missing else []) + \
                ([f"unexpected {', '.join(extra[:3])}{' ...' if len(extra) > 3 else ''}"] if extra else [])
        raise DmfInputError(f"{path} does not match the network of {CONFIG}: {'; '.join(parts)}")
    out = {}
    for name, (shape, dtype) in expected.items():
        value = flat[name]
        if value.shape != shape:
            raise DmfInputError(f"{path}: {name} has shape {value.shape}, the network of {CONFIG} needs {shape}")
        if not np.issubdtype(value.dtype, np.floating):
            raise DmfInputError(f"{path}: {name} has dtype {value.dtype}, expected {dtype}")
        value = value.astype(dtype)
        if not np.all(np.isfinite(value)):
            raise DmfInputError(f"{path}: {name} holds NaN or inf")
        out[name] = value
    # The constants are what the network computes with; a config.json that disagrees describes another model.
    for field in ("softplus_beta", "exterior_cap", "fourier_amplitude", "medial_sharpness"):
        stored, described = float(out[f"constants/{field}"]), float(np.float32(getattr(net, field)))
        if not math.isclose(stored, described, rel_tol=1e-6, abs_tol=0.0):
            raise DmfInputError(f"{path}: constants/{field} is {stored:g} but {CONFIG} says {described:g}")
    return out


@functools.lru_cache(maxsize=8)
def _expected_params(net: network.NetworkConfig) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Name -> (shape, dtype) of the params of `net`, from init traced abstractly (no arrays are made)."""
    out = {}

    def walk(tree, prefix):
        for k, v in tree.items():
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}/")
            else:
                out[f"{prefix}{k}"] = (tuple(v.shape), np.dtype(v.dtype))

    walk(jax.eval_shape(lambda: network.init(jax.random.PRNGKey(0), net)), "")
    return out


def _network_config(config: dict, flat: dict, directory: pathlib.Path) -> network.NetworkConfig:
    """The network config.json records, checked; a config without one (older model directories) takes the
    architecture its params imply, so that the params are still checked for consistency."""
    if "network" not in config:
        try:
            net = network.config_from_params(unflatten_params(flat))
        except DmfInputError as e:  # params of a removed option (feature grids)
            raise DmfInputError(f"{directory / PARAMS}: {e}") from None
        except (KeyError, TypeError, ValueError, IndexError, AttributeError) as e:
            raise DmfInputError(f"{directory / PARAMS} does not hold a network's parameters "
                                f"({type(e).__name__}: {str(e)[:100]})") from None
        return _checked_network(net, f"{directory / PARAMS}: the network of its shapes and constants")
    where = f"{directory / CONFIG}: network"
    d = config["network"]
    if not isinstance(d, dict):
        raise DmfInputError(f"{where} must be a JSON object")
    try:
        net = network.NetworkConfig.from_dict(d)
    except DmfInputError as e:
        raise DmfInputError(f"{directory / CONFIG}: {e}") from None
    return _checked_network(net, where)


def _checked_network(net: network.NetworkConfig, where: str) -> network.NetworkConfig:
    for field in dataclasses.fields(net):
        value = getattr(net, field.name)
        if field.type in ("bool", bool):
            if type(value) is not bool:
                raise DmfInputError(f"{where}.{field.name} must be true or false, got {value!r}")
        elif field.type in ("int", int):
            lowest = 0 if field.name == "fourier_features" else 1
            highest = {"depth": MAX_LAYERS, "head_depth": MAX_LAYERS}.get(field.name, MAX_WIDTH)
            if type(value) is not int or not lowest <= value <= highest:
                raise DmfInputError(f"{where}.{field.name} must be an integer in [{lowest}, {highest}], got {value!r}")
        elif type(value) not in (int, float) or not abs(value) <= FLOAT32_MAX:
            # The network computes in float32: a larger value would be inf there.
            raise DmfInputError(f"{where}.{field.name} must be a finite float32 number, got {value!r}")
        elif field.name in POSITIVE and value <= 0:
            raise DmfInputError(f"{where}.{field.name} must be > 0, got {value!r}")
    if net.dim not in (2, 3):
        raise DmfInputError(f"{where}.dim must be 2 or 3, got {net.dim}")
    return net


def _check_normalization(d, dim: int, path: pathlib.Path) -> None:
    center = d.get("center") if isinstance(d, dict) else None
    scale = d.get("scale") if isinstance(d, dict) else None
    if not (isinstance(center, list) and len(center) == dim
            and all(type(c) in (int, float) and math.isfinite(c) for c in center)
            and type(scale) in (int, float) and math.isfinite(scale) and scale > 0):
        raise DmfInputError(f"{path}: normalization must be {{\"center\": {dim} finite numbers, "
                            f"\"scale\": a finite number > 0}}")


def _check_bounds(d, dim: int, path: pathlib.Path) -> None:
    lo = d.get("lo") if isinstance(d, dict) else None
    hi = d.get("hi") if isinstance(d, dict) else None
    if not (isinstance(lo, list) and isinstance(hi, list) and len(lo) == len(hi) == dim
            and all(type(c) in (int, float) and math.isfinite(c) for c in lo + hi)
            and all(a <= b for a, b in zip(lo, hi))):
        raise DmfInputError(f"{path}: bounds must be {{\"lo\": {dim} finite numbers, \"hi\": {dim} finite numbers, "
                            f"each >= lo}}")


def model_bounds(config_dict: dict, default):
    """((lo), (hi)) of the trained solid in the normalised frame, as config.json records it (`default` for a
    model written before it did)."""
    b = config_dict.get("bounds")
    if b is None:
        return default
    return tuple(float(v) for v in b["lo"]), tuple(float(v) for v in b["hi"])


def sample_box(recorded: ModelConfig):
    """(lo, hi) of the box the model's training samples were drawn from, in the normalised frame: the recorded
    solid's box padded by the train config's box_pad (`dmf.fields.field_from_network`'s sample_box); None for a
    model that recorded no bounds or no train config."""
    if recorded.bounds is None or recorded.train is None:
        return None
    pad = float(recorded.train.get("box_pad", 0.1))
    lo, hi = (np.asarray(b, np.float64) for b in recorded.bounds)
    return lo - pad, hi + pad


def load_normalization(config_dict: dict) -> Normalization:
    return Normalization.from_dict(config_dict["normalization"])


def fields_at(params, config_dict: dict, points, chunk: int = 16384, mesh=None) -> dict[str, np.ndarray]:
    """The trained field at points in *mesh* coordinates, in mesh units (for `dmf fields MODEL_DIR`).

    Keys: sdf, grad (autodiff ∇Φ, unit-free), grad_head (the g head), medial (M), medial_inner,
    medial_outer (M⁻, M⁺, capped outside by construction), medial_center (proj_M, mesh coordinates), and for a
    network with the backface head (`dmf train --bdf`) bdf, the learned backface distance.
    With ``mesh`` (a jax.sharding.Mesh of this process's devices), each chunk's points are split over its
    devices (the chunk rounded up to a multiple of them), the params replicated."""
    from dmf.chunking import iter_chunked

    norm = load_normalization(config_dict)
    points = np.asarray(points)
    n = points.shape[0]
    # Memory is bounded by the outputs: the points are normalised slice by slice into one float32 array
    # (the same values as a whole-array pass), and each chunk's outputs are converted to mesh units and stored
    # into preallocated arrays as they come, so no float64 copy of all the points and no list of chunks is held.
    x = np.empty(points.shape, np.float32)
    for s in range(0, n, chunk):
        x[s:s + chunk] = norm.to_normalized(np.asarray(points[s:s + chunk], np.float64))

    def fields(params, p):
        out = network.apply(params, p)
        phi, grad = network.sdf_and_gradient(params, p)
        m = network.signed_medial(out)
        values = {"sdf": phi, "grad": grad, "grad_head": out.grad, "medial": m, "medial_inner": out.medial_inner,
                  "medial_outer": out.medial_outer, "medial_center": network.medial_center_from(p, phi, grad, m)}
        if out.backface is not None:
            values["bdf"] = out.backface
        return values

    if mesh is not None and mesh.size > 1:
        from jax.sharding import PartitionSpec

        chunk = -(-chunk // mesh.size) * mesh.size
        split = PartitionSpec(tuple(mesh.axis_names))
        # Points are independent: each device evaluates its block, with no communication.
        fn = jax.jit(lambda p: jax.shard_map(fields, mesh=mesh, in_specs=(PartitionSpec(), split), out_specs=split)(
            params, p))
    else:
        fn = jax.jit(lambda p: fields(params, p))

    lengths = ("sdf", "medial", "medial_inner", "medial_outer", "bdf")
    to_mesh = {k: norm.length_to_mesh for k in lengths} | {"medial_center": norm.to_mesh}
    if n == 0:
        return {k: (to_mesh[k](v) if k in to_mesh else v) for k, v in map_chunked(fn, x, chunk).items()}
    out: dict[str, np.ndarray] = {}
    for start, part in iter_chunked(fn, x, chunk):
        if not out:
            out = {k: np.empty((n,) + v.shape[1:], np.float64 if k in to_mesh else v.dtype) for k, v in part.items()}
        stop = start + len(part["sdf"])
        for k, v in part.items():
            out[k][start:stop] = to_mesh[k](v.astype(np.float64)) if k in to_mesh else v
    return out
