"""Tracing whole camera views at the numpy edge, as the experiments and benchmarks do it.

- `framed_views`: orbit cameras around a shape's bounds, at the distance that frames them;
- `bounding_sphere_start`: rays moved forward to where they enter a bounding sphere;
- `rays_toward_bounds`: random rays from a sphere around a shape's bounds towards its box, the tracer probes' rays;
- `rays_from_sphere`: rays from uniform points of a sphere around a shape's box to uniform points of the box;
- `render_rays_np`: `dmf.render.render_rays`, jitted once, numpy in and out;
- `images_of`: its per-ray outputs as (H, W) images, as `dmf.render.render` gives them.

Outputs here are dicts of numpy arrays keyed by the `dmf.render.RayOutputs` / `Images` field names (the
traced ones only: no shadow keys without shadows), the form the EXR writers and the metrics take.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dmf.render.camera import framing_distance, orbit_views
from dmf.render.renderer import OVERHEAD_LIGHT, RayOutputs, images_from_rays, render_rays


def framed_views(bounds, n: int, width: int, elevation: float = 20.0, fov: float = 40.0, margin: float = 1.1):
    """n orbit cameras evenly spaced in azimuth around the bounds, at the distance that frames them;
    (cameras, centre, distance)."""
    centre, distance = framing_distance(bounds, fov, margin)
    cams = orbit_views(n, elevation, first_azimuth_degrees=30.0, distance=distance, target=tuple(centre.tolist()),
                       fov_degrees=fov, width=width, height=width)
    return cams, centre, distance


def bounding_sphere_start(origins: np.ndarray, directions: np.ndarray, centre, radius: float):
    """Move ray origins forward to where they enter the bounding sphere; (origins, entered, t_offset).

    Tracing from the bounding sphere (as renderers do with a bounding volume) keeps the iteration counts
    about the shape rather than the camera distance; rays that miss the sphere need no field evaluation."""
    oc = origins - np.asarray(centre, np.float64)[None]
    b = np.sum(oc * directions, axis=1)
    c = np.sum(oc * oc, axis=1) - radius * radius
    disc = b * b - c
    entered = disc > 0
    t0 = np.maximum(-b - np.sqrt(np.maximum(disc, 0.0)), 0.0)
    return origins + t0[:, None] * directions, entered, t0


def rays_toward_bounds(bounds, n: int, seed: int, start: float = 1.6, spread: float = 0.6, reach: float = 3.5):
    """(origins, unit directions, t_max), float32: n rays from a sphere of `start` × the bounds' bounding radius
    towards uniform points of the central `spread` fraction of the box, and t_max = `reach` × that radius.

    Aimed at the box rather than along camera rays, so that every ray meets the shape's neighbourhood and the
    iteration counts are about the shape (tests/test_medial_backface_tracer.py, benchmarks.tracer_steps)."""
    lo, hi = (np.asarray(b, np.float64) for b in bounds)
    centre, radius = (lo + hi) / 2, float(np.linalg.norm(hi - lo)) / 2
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    origins = centre + start * radius * u
    targets = centre + spread * (hi - lo) / 2 * rng.uniform(-1, 1, (n, 3))
    d = targets - origins
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return jnp.asarray(origins, jnp.float32), jnp.asarray(d, jnp.float32), reach * radius


def rays_from_sphere(bounds, n: int, seed: int, radius_factor: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
    """(origins, unit directions), float64 (n, 3): origins uniform on the sphere of `radius_factor` × the box's
    half-diagonal about its centre, each aimed at its own uniform point of the whole box.

    Rays from every direction, so that a comparison of tracers is not about a few camera views; with a factor
    above 1 every origin is outside the box and every ray crosses it."""
    lo, hi = (np.asarray(b, np.float64) for b in bounds)
    centre, half_diagonal = (lo + hi) / 2, float(np.linalg.norm(hi - lo)) / 2
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))  # an isotropic normal, normalised: uniform on the sphere
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    origins = centre + radius_factor * half_diagonal * u
    d = lo + (hi - lo) * rng.uniform(size=(n, 3)) - origins
    return origins, d / np.linalg.norm(d, axis=1, keepdims=True)


# Field and tracer are static pytrees: one compile per (field, tracer, shadows, ray count), shared by all callers.
_render_rays_jit = jax.jit(render_rays, static_argnames=("shadows", "chunk_size"))


def render_rays_np(field, params, origins: np.ndarray, directions: np.ndarray, tracer, light=None,
                   shadows: bool = False) -> dict[str, np.ndarray]:
    """`dmf.render.render_rays`, jitted, with numpy in and out (light default: straight up)."""
    light = jnp.asarray(OVERHEAD_LIGHT if light is None else light, jnp.float32)
    out = _render_rays_jit(field, params, jnp.asarray(origins, jnp.float32), jnp.asarray(directions, jnp.float32),
                           tracer, light, shadows=shadows, chunk_size=min(16384, len(origins)))
    return numpy_outputs(out)


def numpy_outputs(rays: RayOutputs) -> dict[str, np.ndarray]:
    """`render_rays`' outputs on the host as {field name: numpy array}, without the untraced (None) fields."""
    return {k: np.asarray(v) for k, v in jax.device_get(rays)._asdict().items() if v is not None}


def images_of(out: dict[str, np.ndarray], camera) -> dict[str, np.ndarray]:
    """`render_rays_np`'s per-ray outputs → (H, W) images with rgb and alpha (`dmf.render.images_from_rays`)."""
    images = images_from_rays(RayOutputs(**out), camera.height, camera.width)
    return {k: v for k, v in images._asdict().items() if v is not None}


__all__ = ["framed_views", "bounding_sphere_start", "rays_toward_bounds", "rays_from_sphere", "render_rays_np",
           "numpy_outputs", "images_of"]
