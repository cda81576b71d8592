"""The renderer: camera rays → tracer → images, jit-able and differentiable from user code.

    images = render(field, params, camera, tracer=Tracer("medial"))
    jax.jit(render)(field, params, camera, Tracer("backface"))     # Field and Tracer are static pytrees
    jax.grad(lambda p: render(field, p, camera).shading.sum())(params)

Memory is bounded by the lane pool and the chunk, not by the image: rays march through the tracer's lane
pool, and the final step (Newton step and normal, hits only) runs over groups of at most ``chunk_size`` rays
with ``lax.map``. Shadow rays skip the final step (`trace_hits`): only whether they hit is used.
`trace_in_chunks` instead loops over jitted fixed-size chunk calls of `render_rays` on the host, so that a
progress bar can show the work and compile and run times can be measured apart (the CLI's path).

Over several devices, rays are split with ``shard_map``: every device traces its own block of rays through
its own lane pool, the params replicated, with no communication (rays are independent):

    images = render(field, params, camera, mesh=ray_mesh())          # all devices, every process's
    with jax.set_mesh(ray_mesh()):
        images = jax.jit(render)(field, params, camera)              # the mesh in context does the same
"""
from __future__ import annotations

import functools
import sys
import time
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm import tqdm

from dmf.distributed import host_arrays
from dmf.fields import Field, unit
from dmf.render.camera import Camera, camera_rays
from dmf.render.tracers import Tracer, as_tracer, trace_chunked, trace_hits

AMBIENT = 0.2
ALBEDO = (0.82, 0.8, 0.78)
# Rays without a camera have no "above the viewer" to light them from, so they are lit from +y.
OVERHEAD_LIGHT = (0.0, 1.0, 0.0)


class RayOutputs(NamedTuple):
    """Per-ray outputs (N, ...) of `render_rays`; the shadow fields are None unless shadows were traced."""
    depth: Any  # (N,) t along the ray, inf on a miss
    position: Any  # (N, 3) the hit (the point at t_max on a miss)
    normal: Any  # (N, 3) unit normal, 0 on a miss
    hit: Any  # (N,) bool
    iterations: Any  # (N,) int32 field evaluations
    shading: Any  # (N,) Lambert + ambient, 0 on a miss
    shadow: Optional[Any] = None  # (N,) bool: a hit whose shadow ray hit something
    shadow_iterations: Optional[Any] = None  # (N,) int32, 0 on a miss


class Images(NamedTuple):
    """`RayOutputs` as (H, W[, 3]) images, plus the albedo-tinted rgb and the alpha coverage."""
    depth: Any
    position: Any
    normal: Any
    hit: Any
    iterations: Any
    shading: Any
    rgb: Any  # (H, W, 3) shading × ALBEDO
    alpha: Any  # (H, W) float32 hit
    shadow: Optional[Any] = None
    shadow_iterations: Optional[Any] = None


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


def _ray_split_mesh(mesh):
    """The mesh whose devices share the rays: the one given, else the one set by jax.set_mesh, else None
    (one device, or a mesh of one)."""
    mesh = jax.sharding.get_abstract_mesh() if mesh is None else mesh
    return None if mesh.empty or mesh.size == 1 else mesh


def render_rays(field: Field, params: Any, origins: jax.Array, directions: jax.Array,
                tracer: "Tracer | str" = "sphere", light: jax.Array | None = None, shadows: bool = False,
                chunk_size: int = 16384, mesh: Mesh | None = None) -> RayOutputs:
    """Per-ray outputs (N, ...) for given rays; `render` reshapes them into images. `light` is the unit
    direction towards the light (default OVERHEAD_LIGHT). With ``mesh`` (or one set by jax.set_mesh) of
    several devices, the rays are split into one block per device (padded to a multiple of the device
    count) and each block is traced where it lies; the outputs are sharded the same way."""
    split = _ray_split_mesh(mesh)
    if split is not None:
        return _render_rays_split(field, params, origins, directions, tracer, light, shadows, chunk_size, split)
    return _render_rays_here(field, params, origins, directions, tracer, light, shadows, chunk_size)


def _render_rays_split(field, params, origins, directions, tracer, light, shadows, chunk_size, mesh) -> RayOutputs:
    n, devices = origins.shape[0], mesh.size
    total = -(-n // devices) * devices
    if total > n:  # edge rows: real rays that trace like their neighbours, then dropped
        origins = jnp.concatenate([origins, jnp.broadcast_to(origins[-1:], (total - n, 3))])
        directions = jnp.concatenate([directions, jnp.broadcast_to(directions[-1:], (total - n, 3))])
    rays = PartitionSpec(tuple(mesh.axis_names))
    light = jnp.asarray(OVERHEAD_LIGHT, jnp.float32) if light is None else jnp.asarray(light, jnp.float32)

    def block(params, light, o, d):
        return _render_rays_here(field, params, o, d, tracer, light, shadows, min(chunk_size, total // devices))
    # check_vma off: the tracers' loops carry per-ray state that the replication checker cannot type.
    out = jax.shard_map(block, mesh=mesh, in_specs=(PartitionSpec(), PartitionSpec(), rays, rays), out_specs=rays,
                        check_vma=False)(params, light, origins, directions)
    return jax.tree_util.tree_map(lambda a: a[:n], out) if total > n else out


def _render_rays_here(field: Field, params: Any, origins: jax.Array, directions: jax.Array,
                      tracer: "Tracer | str" = "sphere", light: jax.Array | None = None, shadows: bool = False,
                      chunk_size: int = 16384) -> RayOutputs:
    tr = as_tracer(tracer)
    res = trace_chunked(field, params, origins, directions, tr, chunk_size=chunk_size)
    light = jnp.asarray(OVERHEAD_LIGHT, jnp.float32) if light is None else light
    lit = shadow = shadow_iterations = None
    if shadows:
        # Leave the surface along the normal by a few ε so the shadow ray does not re-hit its own start.
        offset = 8.0 * tr.epsilon
        start = jax.lax.stop_gradient(res.position + res.normal * offset)
        dirs = jnp.broadcast_to(light, start.shape)
        s_hit, s_iterations = trace_hits(field, params, start, dirs, tr, chunk_size=chunk_size)
        shadow = res.hit & s_hit
        lit = ~shadow
        shadow_iterations = jnp.where(res.hit, s_iterations, 0)
    return RayOutputs(depth=res.t, position=res.position, normal=res.normal, hit=res.hit, iterations=res.iterations,
                      shading=shade(res.normal, res.hit, light, lit), shadow=shadow,
                      shadow_iterations=shadow_iterations)


def images_from_rays(rays: RayOutputs, height: int, width: int) -> Images:
    """Row-major per-ray outputs as (height, width) images; numpy stays numpy and JAX stays JAX (jit, grad)."""
    pixels = jax.tree_util.tree_map(lambda v: v.reshape((height, width) + v.shape[1:]), rays)
    albedo = np.asarray(ALBEDO, np.float32)[None, None, :]
    return Images(**pixels._asdict(), rgb=pixels.shading[..., None] * albedo, alpha=pixels.hit.astype(np.float32))


def render(field: Field, params: Any, camera: Camera, tracer: "Tracer | str" = "sphere",
           light: jax.Array | None = None, shadows: bool = False, chunk_size: int = 16384,
           mesh: Mesh | None = None) -> Images:
    """Images (H, W[, 3]): depth (inf on background), position, normal, hit, iterations, shading, rgb,
    alpha, and with shadows also shadow and shadow_iterations. `light` is the unit direction towards
    the light (default: `default_light(camera)`). ``mesh`` (or a mesh set by jax.set_mesh) splits the
    rays over its devices (`render_rays`)."""
    light = default_light(camera) if light is None else jnp.asarray(light, jnp.float32)
    origins, directions = camera_rays(camera)
    rays = render_rays(field, params, origins, directions, tracer, light, shadows, chunk_size, mesh)
    return images_from_rays(rays, camera.height, camera.width)


def ray_mesh(devices=None) -> Mesh:
    """A one-axis ("rays") mesh over the devices (default all) for `trace_in_chunks(..., mesh=...)`."""
    return Mesh(np.asarray(list(jax.devices() if devices is None else devices)), ("rays",))


def trace_in_chunks(field: Field, params: Any, tracer: Tracer, origins: np.ndarray, directions: np.ndarray,
                    chunk: int, light=None, shadows: bool = False,
                    desc: str = "tracing", mesh: Mesh | None = None) -> tuple[RayOutputs, dict[str, float]]:
    """`render_rays` over host-side chunks of exactly `chunk` rays (the last one padded), so one compile
    serves any number of rays and memory stays bounded; numpy (outputs, {"compile_s", "run_s"}), with a
    progress bar on stderr. `light` defaults to OVERHEAD_LIGHT.

    With ``mesh`` (`ray_mesh()`), each chunk's rays are split over its devices (`render_rays`' shard_map) and
    the field's params are replicated. The chunk is rounded up to a multiple of the device count. A mesh that
    spans several processes (jax.distributed) gives every process the whole outputs: each traces its
    devices' blocks, and the blocks are gathered."""
    n = len(origins)
    chunk = int(min(chunk, max(n, 1)))
    light = jnp.asarray(OVERHEAD_LIGHT if light is None else light, jnp.float32)
    put = jnp.asarray
    if mesh is not None:
        devices = mesh.devices.size
        chunk = -(-chunk // devices) * devices
        rays = NamedSharding(mesh, PartitionSpec(mesh.axis_names))
        # Everything else on every device: a compiled call takes no array committed to one device only. The
        # same host values on every process, so that a mesh of several processes takes them as they are.
        field, params, light = jax.device_put((field, params, light), NamedSharding(mesh, PartitionSpec()))

        def put(a, dtype=jnp.float32):
            return jax.device_put(np.asarray(a, dtype), rays)
    fn = jax.jit(functools.partial(render_rays, mesh=mesh), static_argnames=("shadows", "chunk_size"))
    example = (put(np.zeros((chunk, 3), np.float32)), put(np.tile(np.asarray([[0.0, 0.0, 1.0]], np.float32), (chunk, 1))))
    t0 = time.perf_counter()
    compiled = fn.lower(field, params, *example, tracer, light, shadows=shadows, chunk_size=chunk).compile()
    compile_s = time.perf_counter() - t0
    outputs = jax.tree_util.tree_map(lambda s: np.empty((n,) + s.shape[1:], s.dtype), compiled.out_info)
    t0 = time.perf_counter()
    with tqdm(total=n, desc=desc, unit="ray", unit_scale=True, file=sys.stderr, leave=False,
              disable=jax.process_index() != 0) as bar:  # one bar for a run of several processes
        for s in range(0, n, chunk):
            o = origins[s:s + chunk]
            d = directions[s:s + chunk]
            pad = chunk - len(o)
            if pad:
                o = np.concatenate([o, np.broadcast_to(o[:1], (pad, 3))])
                d = np.concatenate([d, np.broadcast_to(d[:1], (pad, 3))])
            out = host_arrays(compiled(field, params, put(o, jnp.float32), put(d, jnp.float32), tracer, light))
            for name, values in out._asdict().items():
                if values is not None:
                    getattr(outputs, name)[s:s + chunk - pad] = values[:chunk - pad]
            bar.update(chunk - pad)
    run_s = time.perf_counter() - t0
    return outputs, {"compile_s": compile_s, "run_s": run_s}


def iteration_stats(iterations, hit) -> dict[str, float]:
    """Mean/min/max iterations over hit pixels and over all pixels, and the hit fraction."""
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
