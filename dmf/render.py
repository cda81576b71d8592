"""The renderer: camera rays → tracer → images, jit-able and differentiable from user code.

    images = render(field, params, camera, tracer=Tracer("medial"))
    jax.jit(render)(field, params, camera, Tracer("backface"))     # Field and Tracer are static pytrees
    jax.grad(lambda p: render(field, p, camera)["shading"].sum())(params)

Rays are traced in chunks with ``lax.map`` so memory is bounded by the chunk, not by the image. The CLI
instead loops over jitted chunk calls (`render_rays`) to show progress.
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from dmf.camera import Camera, camera_rays
from dmf.fields import Field, unit
from dmf.tracers import Tracer, as_tracer, trace_chunked

AMBIENT = 0.2
ALBEDO = (0.82, 0.8, 0.78)


def default_light(camera: Camera) -> jax.Array:
    """A key light above, to the right of and behind the camera (towards the light, unit)."""
    right, up, forward = camera.rotation[0], camera.rotation[1], camera.rotation[2]
    return unit(0.5 * right + 0.8 * up - 0.6 * forward)


def shade(normal: jax.Array, hit: jax.Array, light: jax.Array, lit: jax.Array | None = None) -> jax.Array:
    """Lambert with an ambient term; 0 on background pixels."""
    diffuse = jnp.clip(normal @ light, 0.0, 1.0)
    if lit is not None:
        diffuse = diffuse * lit.astype(diffuse.dtype)
    return jnp.where(hit, AMBIENT + (1.0 - AMBIENT) * diffuse, 0.0)


def render_rays(field: Field, params: Any, origins: jax.Array, directions: jax.Array,
                tracer: "Tracer | str" = "sphere", light: jax.Array | None = None, shadows: bool = False,
                chunk_size: int = 16384) -> dict[str, jax.Array]:
    """Per-ray outputs (N, ...) for given rays; `render` reshapes them into images."""
    tr = as_tracer(tracer)
    res = trace_chunked(field, params, origins, directions, tr, chunk_size=chunk_size)
    light = jnp.asarray([0.0, 1.0, 0.0], jnp.float32) if light is None else light
    out = {"depth": res.t, "position": res.position, "normal": res.normal, "hit": res.hit,
           "iterations": res.iterations}
    lit = None
    if shadows:
        # Leave the surface along the normal by a few ε so the shadow ray does not re-hit its own start.
        offset = 8.0 * tr.epsilon
        start = jax.lax.stop_gradient(res.position + res.normal * offset)
        dirs = jnp.broadcast_to(light, start.shape)
        sres = trace_chunked(field, params, start, dirs, tr.replace(refine=False), chunk_size=chunk_size)
        shadowed = res.hit & sres.hit
        lit = ~shadowed
        out["shadow"] = shadowed
        out["shadow_iterations"] = jnp.where(res.hit, sres.iterations, 0)
    out["shading"] = shade(res.normal, res.hit, light, lit)
    return out


def render(field: Field, params: Any, camera: Camera, tracer: "Tracer | str" = "sphere",
           light: jax.Array | None = None, shadows: bool = False, chunk_size: int = 16384) -> dict[str, jax.Array]:
    """Images (H, W[, 3]): depth (inf on background), position, normal, hit, iterations, shading, rgb,
    alpha, and with shadows also shadow and shadow_iterations. `light` is the unit direction towards
    the light (default: `default_light(camera)`)."""
    light = default_light(camera) if light is None else jnp.asarray(light, jnp.float32)
    origins, directions = camera_rays(camera)
    out = render_rays(field, params, origins, directions, tracer, light, shadows, chunk_size)
    h, w = camera.height, camera.width
    images = {k: v.reshape((h, w) + v.shape[1:]) for k, v in out.items()}
    images["rgb"] = images["shading"][..., None] * jnp.asarray(ALBEDO, jnp.float32)[None, None, :]
    images["alpha"] = images["hit"].astype(jnp.float32)
    return images


def iteration_stats(iterations, hit) -> dict[str, float]:
    """Mean/min/max iterations over hit pixels and over all pixels, and the hit fraction."""
    import numpy as np

    it = np.asarray(iterations, np.float64).reshape(-1)
    h = np.asarray(hit, bool).reshape(-1)
    hit_it = it[h]
    return {
        "iterations_hit": {"mean": float(hit_it.mean()) if h.any() else None,
                           "min": float(hit_it.min()) if h.any() else None,
                           "max": float(hit_it.max()) if h.any() else None},
        "iterations_all": {"mean": float(it.mean()), "min": float(it.min()), "max": float(it.max())},
        "hit_fraction": float(h.mean()),
        "pixels": int(h.size),
    }
