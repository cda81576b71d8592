"""The deep medial field network as pure functions over a pytree of arrays.

Architecture (docs/algorithms.md §1, after the official release): optional learnable Fourier features, an MLP
backbone with softplus(βz)/β, and four heads (Φ, predicted gradient g, M⁻, M⁺), plus an optional fifth, the
backface distance b (``backface_head``; docs/algorithms.md §3).

Medial heads. The true M satisfies M ≥ |Φ| and is constant along each spoke, so each medial head predicts
a spoke-constant radius h and the network returns a smooth max of h and |Φ|:

    M⁻ = |Φ| + softplus(k (h⁻ − |Φ|)) / k,   h⁻ = softplus(z⁻)          (inside: always finite)
    M⁺ = |Φ| + softplus(k (h⁺ − |Φ|)) / k,   h⁺ = cap · sigmoid(z⁺)     (outside: the true M⁺ is ∞ on many spokes)

so maximality (M ≥ |Φ|) holds by construction, M ≈ max(h, |Φ|) (within ln2/k), and M⁺ ≤ |Φ| + cap stays
finite, which keeps a medial sphere tracer safe where the exterior spoke never meets the medial axis.
``cap`` is a few times the scene size (normalised units, largest extent 1) and k (``medial_sharpness``) is
large; both are stored in the params as constants. (A first version predicted the excess M − |Φ|
directly; that target is linear along the spokes rather than constant, and after training ∇M stayed
almost parallel to ∇Φ — orthogonality RMS 0.997 on bunny_20k.)

Backface head (optional). The true backface distance is b = Φ inside and b ≥ Φ outside, so the head predicts
a ratio ρ = softplus(z_b) ≥ 0 and the network returns

    b = Φ + max(Φ, 0) · ρ

which is b = Φ inside and b ≥ Φ ≥ 0 outside by construction, with the zero set and the sign of Φ. Outside the
cube [−e, e]^d that holds the training samples (``backface_extent``) ρ is set to 0, b = Φ: there ρ is an
extrapolation (measured: b = 2–3.6 Φ at a camera 2–3 sizes away, which steps through the whole shape), and
Φ ≤ b* is the safe step. Near the
surface b → Φ whatever ρ is: the true b jumps there (just outside a convex patch the nearest backface is on
the far side), and a continuous b that overshot the jump would step through the surface; this form can only
approach it from below as Φ → 0, so backface tracing slows to sphere tracing's steps at a grazing approach.

``apply(params, x)`` infers every shape from ``params``; the constants (softplus β, exterior cap,
Fourier amplitude) live in ``params["constants"]`` as arrays and are wrapped in ``stop_gradient``, so a
trained model is usable from its params alone.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dmf.errors import DmfInputError, reject_unknown_keys

Params = dict[str, Any]


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    dim: int = 3
    fourier_features: int = 64  # 0 disables the encoding
    fourier_sigma: float = 16.0  # B ~ 2π·σ·N(0, 1)
    fourier_amplitude: float = 1e-3  # sin/cos features are scaled by amplitude/‖B_j‖ (release: 1/1000)
    width: int = 256
    depth: int = 6
    head_width: int = 64
    head_depth: int = 2
    softplus_beta: float = 100.0
    exterior_cap: float = 3.0  # M⁺ ≤ |Φ| + cap, normalised units
    medial_sharpness: float = 200.0  # k of the smooth max(h, |Φ|)
    backface_head: bool = False  # the optional fifth head, b ≥ Φ (supervised by `dmf train --bdf`)
    backface_extent: float = 1.0  # with the head: b = Φ outside the cube [−extent, extent]^d it was trained in

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NetworkConfig:
        """The inverse of as_dict; missing keys take their defaults, unknown keys are a DmfInputError. The
        keys of the removed feature-grid encoding are dropped where they say "no grid" (`RETIRED_GRID_KEYS`)."""
        d = _without_retired_grid_keys(d)
        reject_unknown_keys("network config", d, [f.name for f in dataclasses.fields(cls)])
        return cls(**d)


# The optional feature-grid encoding was removed in issue 23 (docs/levers.md). The config.json files written
# while it existed hold these keys, with grid_levels 0 for every model without a grid: such a config loads as
# before, and one whose model has a grid is refused.
RETIRED_GRID_KEYS = ("grid_levels", "grid_base", "grid_features", "grid_extent")


def _without_retired_grid_keys(d: dict[str, Any]) -> dict[str, Any]:
    if not any(k in d for k in RETIRED_GRID_KEYS):
        return d
    levels = d.get("grid_levels", 0)
    if type(levels) is not int or levels != 0:
        raise DmfInputError(f"network config: grid_levels is {levels!r}, a model with feature grids; the "
                            f"feature-grid encoding was removed in issue 23 (docs/levers.md), so it cannot be loaded")
    return {k: v for k, v in d.items() if k not in RETIRED_GRID_KEYS}


class NetworkOutput(NamedTuple):
    sdf: jax.Array  # (...,)
    grad: jax.Array  # (..., d): the gradient head g, not the autodiff gradient
    medial_inner: jax.Array  # (...,) M⁻
    medial_outer: jax.Array  # (...,) M⁺
    backface: jax.Array | None = None  # (...,) b, with the backface head only


HEADS = ("sdf", "grad", "medial_inner", "medial_outer")
BACKFACE_HEAD = "backface"
INITIAL_BACKFACE_RATIO = 0.1  # b = 1.1 Φ outside at the start: a little past sphere tracing's step
INITIAL_INNER_RADIUS = 0.1
INITIAL_INNER_LOGIT = math.log(math.expm1(INITIAL_INNER_RADIUS))  # softplus⁻¹
INITIAL_OUTER_RADIUS = 0.3


def _dense_init(key, fan_in: int, fan_out: int, std: float) -> dict[str, jax.Array]:
    return {
        "w": std * jax.random.normal(key, (fan_in, fan_out), jnp.float32),
        "b": jnp.zeros((fan_out,), jnp.float32),
    }


def _mlp_init(key, sizes: list[int], std_fn: Callable[[int, int], float]) -> dict[str, Any]:
    keys = jax.random.split(key, len(sizes) - 1)
    return {
        f"layer_{i}": _dense_init(keys[i], sizes[i], sizes[i + 1], std_fn(sizes[i], sizes[i + 1]))
        for i in range(len(sizes) - 1)
    }


def init(key: jax.Array, config: NetworkConfig) -> Params:
    """Initial parameters. Kernels ~ N(0, 2/fan_in) (He), zero biases; the Φ head's output layer is scaled
    down so that the initial Φ is small and smooth."""
    k_fourier, k_backbone, k_heads = jax.random.split(key, 3)
    d = config.dim
    params: Params = {}
    in_dim = d
    if config.fourier_features > 0:
        params["fourier"] = {
            "B": 2.0 * jnp.pi * config.fourier_sigma
            * jax.random.normal(k_fourier, (d, config.fourier_features), jnp.float32)
        }
        in_dim = d + 2 * config.fourier_features
    he = lambda fi, fo: (2.0 / fi) ** 0.5
    params["backbone"] = _mlp_init(k_backbone, [in_dim] + [config.width] * config.depth, he)
    outs = {"sdf": 1, "grad": d, "medial_inner": 1, "medial_outer": 1, BACKFACE_HEAD: 1}
    head_keys = jax.random.split(k_heads, len(HEADS))
    names = HEADS
    if config.backface_head:
        # Its own key, folded from the others', so that the four heads start as they do without it.
        head_keys = jnp.concatenate([head_keys, jax.random.fold_in(k_heads, len(HEADS))[None]])
        names = HEADS + (BACKFACE_HEAD,)
    heads = {}
    for hk, name in zip(head_keys, names):
        sizes = [config.width] + [config.head_width] * config.head_depth + [outs[name]]
        head = _mlp_init(hk, sizes, he)
        last = f"layer_{len(sizes) - 2}"
        head[last]["w"] = head[last]["w"] * 0.1
        heads[name] = head
    # Start the medial radii at typical values of a shape of size 1 (a thickness of 0.1 inside, 0.3
    # outside) rather than softplus(0) ≈ 0.69 and cap/2: short runs (the quick preset's 100 steps) never
    # recovered from the larger start.
    heads["medial_inner"][f"layer_{config.head_depth}"]["b"] = jnp.full((1,), INITIAL_INNER_LOGIT, jnp.float32)
    outer_logit = math.log(INITIAL_OUTER_RADIUS / (config.exterior_cap - INITIAL_OUTER_RADIUS))  # sigmoid⁻¹
    heads["medial_outer"][f"layer_{config.head_depth}"]["b"] = jnp.full((1,), outer_logit, jnp.float32)
    if config.backface_head:
        heads[BACKFACE_HEAD][f"layer_{config.head_depth}"]["b"] = jnp.full(
            (1,), math.log(math.expm1(INITIAL_BACKFACE_RATIO)), jnp.float32)
    params["heads"] = heads
    params["constants"] = {
        "softplus_beta": jnp.asarray(config.softplus_beta, jnp.float32),
        "exterior_cap": jnp.asarray(config.exterior_cap, jnp.float32),
        "fourier_amplitude": jnp.asarray(config.fourier_amplitude, jnp.float32),
        "medial_sharpness": jnp.asarray(config.medial_sharpness, jnp.float32),
    }
    if config.backface_head:  # only with the head, so that models without one keep their exact param set
        params["constants"]["backface_extent"] = jnp.asarray(config.backface_extent, jnp.float32)
    return params


# The config fields that the params carry as float32 scalars in params["constants"].
_FLOAT32_CONSTANTS = ("softplus_beta", "exterior_cap", "fourier_amplitude", "medial_sharpness", "backface_extent")


def _float32_value(x) -> float:
    """A float32 constant as the shortest decimal that rounds to it: 0.001, not 0.0010000000474974513, so that
    the recovered config equals the one the params were made from."""
    return float(np.format_float_positional(np.float32(x), unique=True, trim="0"))


def float32_constants(config: NetworkConfig) -> NetworkConfig:
    """The config with its float constants rounded as the params store them (float32); two configs that
    agree after this describe the same params."""
    return dataclasses.replace(config, **{f: _float32_value(getattr(config, f)) for f in _FLOAT32_CONSTANTS})


def config_from_params(params: Params) -> NetworkConfig:
    """Recover the architecture from the param shapes (used by model loading and checks). DmfInputError for
    params with feature grids (an encoding removed in issue 23)."""
    if "grid" in params:
        raise DmfInputError("the params hold feature grids (params[\"grid\"]); the feature-grid encoding was "
                            "removed in issue 23 (docs/levers.md), so this model cannot be loaded")
    backbone = params["backbone"]
    n = len(backbone)
    first = backbone["layer_0"]["w"]
    fourier = params.get("fourier")
    dim = int(fourier["B"].shape[0]) if fourier is not None else int(first.shape[0])
    head = params["heads"]["sdf"]
    c = params["constants"]
    return NetworkConfig(
        dim=dim,
        fourier_features=int(fourier["B"].shape[1]) if fourier is not None else 0,
        width=int(first.shape[1]),
        depth=n,
        head_width=int(head["layer_0"]["w"].shape[1]),
        head_depth=len(head) - 1,
        softplus_beta=_float32_value(c["softplus_beta"]),
        exterior_cap=_float32_value(c["exterior_cap"]),
        fourier_amplitude=_float32_value(c["fourier_amplitude"]),
        medial_sharpness=_float32_value(c["medial_sharpness"]),
        **_backface_config_from_params(params),
    )


def _backface_config_from_params(params: Params) -> dict[str, Any]:
    if BACKFACE_HEAD not in params["heads"]:
        return {}
    return {"backface_head": True, "backface_extent": _float32_value(params["constants"]["backface_extent"])}


@jax.custom_jvp
def softplus_shared_exp(z: jax.Array, beta: jax.Array) -> jax.Array:
    """softplus(βz)/β = relu(z) + log1p(e)/β with e = exp(−β|z|), whose derivative sigmoid(βz) reuses e:
    one exp and one log1p per unit for the value and its derivative (jax.nn.softplus's derivative takes
    another exp). Equal to softplus(βz)/β to float32 rounding, first and second derivatives included (the
    jvp rule is itself differentiable). The network's one activation (issue 13: benchmarks.train_step measured
    value 1.30x and value-and-gradient 1.08x faster than jax.nn.softplus; docs/levers.md)."""
    e = jnp.exp(-beta * jnp.abs(z))
    return jax.nn.relu(z) + jnp.log1p(e) / beta


@softplus_shared_exp.defjvp
def _softplus_shared_exp_jvp(primals, tangents):
    z, beta = primals
    dz, _ = tangents  # β is a constant under stop_gradient in the network
    e = jnp.exp(-beta * jnp.abs(z))
    value = jax.nn.relu(z) + jnp.log1p(e) / beta
    inv = 1.0 / (1.0 + e)
    slope = jnp.where(z > 0, inv, e * inv)  # sigmoid(βz) from e
    return value, slope * dz


def _lead(v: jax.Array, like: jax.Array) -> jax.Array:
    """v with leading unit axes to match like's rank (rank promotion is explicit in this codebase)."""
    return v.reshape((1,) * (like.ndim - v.ndim) + v.shape)


def _mlp(layers: dict[str, Any], h: jax.Array, beta: jax.Array, final_linear: bool) -> jax.Array:
    n = len(layers)
    for i in range(n):
        layer = layers[f"layer_{i}"]
        h = h @ layer["w"]
        h = h + _lead(layer["b"], h)
        if not (final_linear and i == n - 1):
            h = softplus_shared_exp(h, beta)
    return h


def encode(params: Params, x: jax.Array) -> jax.Array:
    """[x, Fourier features] (x alone without the encoding): the backbone's input."""
    fourier = params.get("fourier")
    if fourier is None:
        return x
    B = fourier["B"]
    amplitude = jax.lax.stop_gradient(params["constants"]["fourier_amplitude"])
    # The 1/‖B_j‖ scaling keeps the initial input gradient O(amplitude) whatever σ is (docs/findings.md F4: without
    # it the initial ‖∇Φ‖ is ~46 and jaxopt's line-search solvers diverge).
    scale = amplitude / jnp.linalg.norm(B, axis=0)
    z = x @ B
    scale = _lead(scale, z)
    return jnp.concatenate([x, jnp.sin(z) * scale, jnp.cos(z) * scale], axis=-1)


def apply_with_radii(params: Params, x: jax.Array) -> tuple[NetworkOutput, jax.Array, jax.Array]:
    """The four heads and the medial heads' raw radii (h⁻, h⁺), before the smooth max with |Φ|.

    Training supervises the radii: ∂M/∂h = sigmoid(k (h − |Φ|)) vanishes wherever h < |Φ|, so a loss on M
    alone cannot lift a head radius that has fallen below |Φ| (the trap that kept M⁺ ≈ |Φ| far out)."""
    consts = jax.lax.stop_gradient(params["constants"])
    beta = consts["softplus_beta"]
    h = _mlp(params["backbone"], encode(params, x), beta, final_linear=False)
    heads = params["heads"]
    sdf = _mlp(heads["sdf"], h, beta, final_linear=True)[..., 0]
    grad = _mlp(heads["grad"], h, beta, final_linear=True)
    radius_inner = jax.nn.softplus(_mlp(heads["medial_inner"], h, beta, final_linear=True)[..., 0])
    radius_outer = consts["exterior_cap"] * jax.nn.sigmoid(
        _mlp(heads["medial_outer"], h, beta, final_linear=True)[..., 0]
    )
    abs_sdf = jnp.abs(sdf)
    k = consts["medial_sharpness"]

    def at_least_abs_sdf(radius):
        return abs_sdf + jax.nn.softplus(k * (radius - abs_sdf)) / k

    backface = None
    if BACKFACE_HEAD in heads:
        backface = _backface_from_ratio(_mlp(heads[BACKFACE_HEAD], h, beta, final_linear=True)[..., 0],
                                        sdf, x, consts["backface_extent"])
    out = NetworkOutput(sdf, grad, at_least_abs_sdf(radius_inner), at_least_abs_sdf(radius_outer), backface)
    return out, radius_inner, radius_outer


def apply(params: Params, x: jax.Array) -> NetworkOutput:
    """All four heads at points x of shape (..., d)."""
    return apply_with_radii(params, x)[0]


def make_network(config: NetworkConfig) -> tuple[Callable, Callable]:
    """jax-md style factory: (init_fn(key) -> params, apply_fn(params, x) -> NetworkOutput)."""
    return (lambda key: init(key, config)), apply


# ---- derived quantities (each per point, vectorised over leading axes by vmap) -------------------------

def _per_point(fn: Callable, x: jax.Array):
    """Apply a single-point function over all leading axes of x."""
    lead = x.shape[:-1]
    flat = x.reshape((-1, x.shape[-1]))
    out = jax.vmap(fn)(flat)
    return jax.tree_util.tree_map(lambda a: a.reshape(lead + a.shape[1:]), out)


def sdf(params: Params, x: jax.Array) -> jax.Array:
    return apply(params, x).sdf


def sdf_and_gradient(params: Params, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Φ and its autodiff gradient ∇Φ."""
    fn = jax.value_and_grad(lambda p: apply(params, p).sdf)
    return _per_point(fn, x)


def backface(params: Params, x: jax.Array) -> jax.Array:
    """The backface head's b at x, with only the backbone, the Φ head and the backface head evaluated (a
    backface tracing step costs one sphere tracing step and a small head). The operations are those of
    `apply`, so the value is apply(params, x).backface. ValueError for a network without the head."""
    if BACKFACE_HEAD not in params["heads"]:
        raise ValueError("this network has no backface head (train it with `dmf train --bdf`)")
    consts = jax.lax.stop_gradient(params["constants"])
    beta = consts["softplus_beta"]
    h = _mlp(params["backbone"], encode(params, x), beta, final_linear=False)
    heads = params["heads"]
    sdf = _mlp(heads["sdf"], h, beta, final_linear=True)[..., 0]
    return _backface_from_ratio(_mlp(heads[BACKFACE_HEAD], h, beta, final_linear=True)[..., 0], sdf, x,
                                consts["backface_extent"])


def _backface_from_ratio(logit, sdf, x, extent):
    """b = Φ + max(Φ, 0)·ρ with ρ = softplus(logit) inside the training cube, 0 outside it (module docstring)."""
    trained = jnp.max(jnp.abs(x), axis=-1) <= extent
    return sdf + jax.nn.relu(sdf) * jnp.where(trained, jax.nn.softplus(logit), 0.0)


def has_backface_head(params: Params) -> bool:
    return BACKFACE_HEAD in params["heads"]


def signed_medial(out: NetworkOutput) -> jax.Array:
    """M = where(Φ < 0, M⁻, M⁺): the network's medial field, each head on its own side of the surface."""
    return jnp.where(out.sdf < 0, out.medial_inner, out.medial_outer)


def medial(params: Params, x: jax.Array) -> jax.Array:
    return signed_medial(apply(params, x))


def medial_gradient(params: Params, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """M and ∇M (autodiff)."""
    return _per_point(jax.value_and_grad(lambda p: medial(params, p)), x)


def medial_center_from(x, sdf_value, grad_sdf, m):
    """proj_M(x) = x + sign(Φ)·∇Φ/‖∇Φ‖·(M − |Φ|) (paper eq. 5); M below |Φ| is treated as |Φ|."""
    unit = grad_sdf / jnp.maximum(jnp.linalg.norm(grad_sdf, axis=-1, keepdims=True), 1e-12)
    excess = jnp.maximum(m, jnp.abs(sdf_value)) - jnp.abs(sdf_value)
    return x + (jnp.sign(sdf_value) * excess)[..., None] * unit


def medial_center(params: Params, x: jax.Array) -> jax.Array:
    """The medial centre proj_M(x)."""
    value, grad_sdf = sdf_and_gradient(params, x)
    return medial_center_from(x, value, grad_sdf, medial(params, x))


def param_count(params: Params) -> int:
    trainable = {k: v for k, v in params.items() if k != "constants"}
    return int(sum(a.size for a in jax.tree_util.tree_leaves(trainable)))


# ---- the medial tracer's step, split by side (issue 13 item 6) ------------------------------------------

def apply_medial_outside(params: Params, x: jax.Array):
    """(Φ, g, M⁺, features) without the M⁻ head: a medial tracing step reads M⁻ only on a ray that started
    inside, so the tracer evaluates it (`medial_inner_from_features`) only when some lane needs it. The
    operations are those of `apply`, so the values are the same."""
    consts = jax.lax.stop_gradient(params["constants"])
    beta = consts["softplus_beta"]
    h = _mlp(params["backbone"], encode(params, x), beta, final_linear=False)
    heads = params["heads"]
    sdf = _mlp(heads["sdf"], h, beta, final_linear=True)[..., 0]
    grad = _mlp(heads["grad"], h, beta, final_linear=True)
    radius_outer = consts["exterior_cap"] * jax.nn.sigmoid(_mlp(heads["medial_outer"], h, beta, final_linear=True)[..., 0])
    abs_sdf = jnp.abs(sdf)
    k = consts["medial_sharpness"]
    return sdf, grad, abs_sdf + jax.nn.softplus(k * (radius_outer - abs_sdf)) / k, h


def medial_inner_from_features(params: Params, h: jax.Array, sdf: jax.Array) -> jax.Array:
    """M⁻ from `apply_medial_outside`'s backbone features and Φ, as `apply` computes it."""
    consts = jax.lax.stop_gradient(params["constants"])
    radius_inner = jax.nn.softplus(_mlp(params["heads"]["medial_inner"], h, consts["softplus_beta"], final_linear=True)[..., 0])
    abs_sdf = jnp.abs(sdf)
    k = consts["medial_sharpness"]
    return abs_sdf + jax.nn.softplus(k * (radius_inner - abs_sdf)) / k
