"""One field interface for every tracer: analytic scenes, trained networks and discrete grids (whose adapter,
`field_from_grid`, lives with the grids in `dmf.fields.grids`).

A `Field` is a frozen, hashable description made of pure functions of ``(params, x)`` with x of shape
(..., 3). It is a pytree with no leaves, so it can be passed straight through ``jax.jit`` (it becomes
static aux data); the arrays it needs travel separately as ``params`` and are traced. Tracers call only
what they need per step:

- ``sdf(params, x) -> Φ``                                       sphere, relaxed and enhanced tracing
- ``medial(params, x) -> (Φ, g, M)``                             medial tracing; g is a direction whose
  normalisation points along ∇Φ (a gradient head or the autodiff gradient), M ≥ 0 may be inf
- ``bdf(params, x) -> b``                                        backface tracing
- ``medial_backface(params, x) -> (Φ, g, M, b)``                optional: both in one evaluation, for the
  combined tracer (`medial_and_bdf` calls ``medial`` and ``bdf`` where it is absent)
- ``normal(params, x)``                                          autodiff of ``sdf``, once per hit at the end
- ``medial_outside(params, x) -> (Φ, g, M⁺, features)`` and      optional, together: the medial step split by
  ``medial_inside(params, features, Φ) -> M⁻``                   side, so that the lane pool evaluates M⁻ only
  when a lane needs it (a ray that started inside and is inside); their values must equal ``medial``'s

All functions must be pointwise (each output depends only on its own input point), which is what makes
``normal`` a gradient of a sum.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from dmf.errors import DmfInputError
from dmf.model import network

Params = Any


@jax.tree_util.register_static
@dataclasses.dataclass(frozen=True)
class Field:
    name: str
    sdf: Callable[[Params, jax.Array], jax.Array]
    medial: Optional[Callable[[Params, jax.Array], tuple[jax.Array, jax.Array, jax.Array]]] = None
    bdf: Optional[Callable[[Params, jax.Array], jax.Array]] = None
    medial_outside: Optional[Callable[[Params, jax.Array], tuple]] = None
    medial_inside: Optional[Callable[[Params, Any, jax.Array], jax.Array]] = None
    medial_backface: Optional[Callable[[Params, jax.Array], tuple]] = None

    def medial_and_bdf(self, params: Params, x: jax.Array) -> tuple:
        """(Φ, g, M, b) at x: `medial_backface` where the field has it (one pass), else `medial` and `bdf`."""
        if self.medial_backface is not None:
            return self.medial_backface(params, x)
        return (*self.medial(params, x), self.bdf(params, x))

    def sdf_and_grad(self, params: Params, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        value, vjp = jax.vjp(lambda p: self.sdf(params, p), x)
        (grad,) = vjp(jnp.ones_like(value))
        return value, grad

    def normal(self, params: Params, x: jax.Array) -> jax.Array:
        """Unit outward normal from the SDF (never from the BDF: outside, ∇b is not the surface normal)."""
        _, grad = self.sdf_and_grad(params, x)
        return unit(grad)

    def require(self, what: str) -> None:
        if getattr(self, what) is None:
            hint = " (a model trained with `dmf train --bdf` has one)" if self.name.startswith("network") and what == "bdf" else ""
            raise DmfInputError(f"field '{self.name}' provides no {what}{hint}; choose another tracer")


def unit(v: jax.Array) -> jax.Array:
    """v/‖v‖, and 0 (not NaN) where v is 0; safe under autodiff."""
    sq = jnp.sum(v * v, axis=-1, keepdims=True)
    safe = jnp.where(sq > 1e-30, sq, 1.0)
    return jnp.where(sq > 1e-30, v * jax.lax.rsqrt(safe), 0.0)


def _autodiff_medial(sdf_fn: Callable, medial_fn: Callable) -> Callable:
    """(Φ, ∇Φ, M) for fields whose medial function returns only M."""

    def medial(params, x):
        value, vjp = jax.vjp(lambda p: sdf_fn(params, p), x)
        (grad,) = vjp(jnp.ones_like(value))
        return value, grad, medial_fn(params, x)

    return medial


# ---- adapters ----------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=None)
def field_from_scene(scene) -> Field:
    """An analytic `dmf.geometry.scenes.Scene`. params are unused (pass None or ()); cached so that the same scene
    gives the same (equal, hashable) Field and jit does not retrace."""
    sdf = lambda params, x: scene.sdf(x)  # noqa: E731
    bdf = None if getattr(scene, "bdf", None) is None else (lambda params, x: scene.bdf(x))
    medial = None
    if getattr(scene, "medial", None) is not None:
        medial = _autodiff_medial(sdf, lambda params, x: scene.medial(x))
    return Field(name=f"scene:{scene.name}", sdf=sdf, medial=medial, bdf=bdf)


def field_from_functions(name: str, sdf: Callable, bdf: Callable | None = None,
                         medial: Callable | None = None) -> Field:
    """A field from plain functions of x (params unused). `medial(x)` returns M only; the centre
    direction comes from ∇Φ by autodiff."""
    sdf_p = lambda params, x: sdf(x)  # noqa: E731
    bdf_p = None if bdf is None else (lambda params, x: bdf(x))
    med_p = None if medial is None else _autodiff_medial(sdf_p, lambda params, x: medial(x))
    return Field(name=name, sdf=sdf_p, medial=med_p, bdf=bdf_p)


def _network_sdf(params, x):
    return network.apply(params, x).sdf


def _with_autodiff_gradient(fn):
    """fn(params, x) -> (Φ, aux) as (params, x) -> (Φ, ∇Φ, aux): the gradient by one reverse pass through Φ
    alone, which works on a point or a batch of points (each Φ depends only on its own point).

    The medial sphere's centre lies along ∇Φ, and a direction error α tilts a sphere of excess k into the
    surface by about k(1 − cos α). The gradient head is smoothed across the jumps of ∇Φ near the medial axis:
    on the held-out spot_2k default model, the first crossing step of every lost ray had the head at a median
    48° from the exact spoke and the autodiff ∇Φ at 7° (docs/levers.md L6), so the tracer reads ∇Φ."""
    def with_gradient(params, x):
        phi, vjp, aux = jax.vjp(lambda p: fn(params, p), x, has_aux=True)
        (grad,) = vjp(jnp.ones_like(phi))
        return phi, grad, aux

    return with_gradient


@_with_autodiff_gradient
def _network_medial(params, x):
    out = network.apply(params, x)
    return out.sdf, network.signed_medial(out)


@_with_autodiff_gradient
def _network_outside_parts(params, x):
    sdf, _, medial_outer, features = network.apply_medial_outside(params, x)
    return sdf, (medial_outer, features)


def _network_medial_outside(params, x):
    phi, grad, (medial_outer, features) = _network_outside_parts(params, x)
    return phi, grad, medial_outer, features


NETWORK_FIELD = Field(name="network", sdf=_network_sdf, medial=_network_medial,
                      # The lane pool's medial step: Φ, ∇Φ and M⁺ first, M⁻ only when some lane needs it
                      # (camera rays start outside, so it never does): 3 of the 4 heads per step.
                      medial_outside=_network_medial_outside, medial_inside=network.medial_inner_from_features)


@_with_autodiff_gradient
def _network_sdf_medial_backface(params, x):
    out = network.apply(params, x)
    return out.sdf, (network.signed_medial(out), out.backface)


def _network_medial_backface(params, x):
    # One evaluation gives Φ, ∇Φ, M and b: a combined step costs one iteration.
    phi, grad, (m, b) = _network_sdf_medial_backface(params, x)
    return phi, grad, m, b


# A network trained with `dmf train --bdf` also has the backface head, for the backface and combined tracers.
NETWORK_BACKFACE_FIELD = dataclasses.replace(NETWORK_FIELD, name="network+backface", bdf=network.backface,
                                             medial_backface=_network_medial_backface)


def field_from_network(params=None, sample_box=None) -> Field:
    """A trained `dmf.model.network` model; params are the network params. Coordinates are normalised (the
    largest extent of the shape is 1, centred at the median vertex). Given the params of a network with a
    backface head, the field has a ``bdf`` too.

    `sample_box` (lo, hi): the box the training samples were drawn from (`dmf.model.model_io.sample_box` reads
    it from a model's config.json). Outside it the field's M is |Φ|, the distance ball, so medial steps there
    are sphere steps: the network was never shown a point out there, and its Φ, ∇Φ and M are extrapolations.
    On the held-out spot_2k default model every first crossing step of a lost ray started outside this box
    (docs/levers.md L6)."""
    base = NETWORK_BACKFACE_FIELD if params is not None and network.has_backface_head(params) else NETWORK_FIELD
    if sample_box is None:
        return base
    lo, hi = (tuple(float(v) for v in np.asarray(b, np.float64).reshape(-1)) for b in sample_box)
    return _inside_sample_box(base, lo, hi)


@functools.lru_cache(maxsize=None)
def _inside_sample_box(base: Field, lo: tuple, hi: tuple) -> Field:
    """`base` with M = |Φ| outside [lo, hi] (cached: equal boxes give an equal Field, so jit does not retrace)."""
    def known(x, phi, m):
        shape = (1,) * (x.ndim - 1) + (len(lo),)  # explicit broadcasting (tests run with rank promotion "raise")
        low, high = jnp.asarray(lo, x.dtype).reshape(shape), jnp.asarray(hi, x.dtype).reshape(shape)
        inside = jnp.all((x >= low) & (x <= high), axis=-1)
        return jnp.where(inside, m, jnp.abs(phi))

    def medial(params, x):
        phi, g, m = base.medial(params, x)
        return phi, g, known(x, phi, m)

    def medial_outside(params, x):
        phi, g, m, features = base.medial_outside(params, x)
        return phi, g, known(x, phi, m), features

    # medial_inside needs no box: it is read only at points inside the solid, which lie inside the box.
    extra = {}
    if base.medial_backface is not None:
        def medial_backface(params, x):
            phi, g, m, b = base.medial_backface(params, x)
            return phi, g, known(x, phi, m), b

        extra["medial_backface"] = medial_backface
    return dataclasses.replace(base, name=f"{base.name}[{lo}..{hi}]", medial=medial, medial_outside=medial_outside,
                               **extra)
