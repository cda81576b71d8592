"""Fixed sample pools with exact ground truth, and the per-step batches drawn from them.

All ground truth is computed once, at the numpy edge, into fixed pools (``build_pools``): surface points
with normals; volume points (surface + Gaussian noise at a few scales, plus uniform box points) with their
exact Φ; medial points with the exact medial field (capped). Each step indexes the pools with a key
derived from (seed, step), so the data order is a pure function of them — which is what makes a
killed-and-resumed run bitwise equal to an uninterrupted one.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import numpy as np

from dmf.errors import DmfInputError
from dmf.model import samplers
from dmf.model.losses import Batch
from dmf.model.training.config import TrainConfig


class Pools(NamedTuple):
    """The fixed sample pools (float32 or bool arrays, numpy from build_pools; jax arrays in the loop)."""

    surface: np.ndarray | jax.Array  # (P_s, d)
    normals: np.ndarray | jax.Array  # (P_s, d)
    volume: np.ndarray | jax.Array  # (P_v, d)
    volume_sdf: np.ndarray | jax.Array  # (P_v,) exact Φ; zeros when volume_sdf is unweighted
    medial: np.ndarray | jax.Array  # (P_m, d)
    medial_target: np.ndarray | jax.Array  # (P_m,) exact M, capped (and clipped outside); zeros when unused
    medial_inside: np.ndarray | jax.Array  # (P_m,) bool
    medial_valid: np.ndarray | jax.Array  # (P_m,) bool: the exact M is finite and below the cap
    volume_bdf: np.ndarray | jax.Array  # (P_v,) exact backface distance (inf: no backface); zeros when unused


# The arrays of a Pools, in order: the names under which a pool cache file (shapes.build_pools_parallel) holds them.
POOL_ARRAYS: tuple[str, ...] = Pools._fields


def _noisy(surface: np.ndarray, n: int, sigmas, rng) -> np.ndarray:
    base = surface[rng.integers(0, surface.shape[0], n)]
    sig = np.asarray(sigmas, np.float64)[np.arange(n) % len(sigmas)]
    return base + sig[:, None] * rng.standard_normal(base.shape)


def _mixed_points(geometry, surface, n, sigmas, uniform_fraction, pad, rng):
    n_uniform = int(round(n * uniform_fraction))
    lo, hi = geometry.bounds(pad)
    uniform = rng.uniform(lo, hi, (n_uniform, geometry.dim))
    return np.concatenate([_noisy(surface, n - n_uniform, sigmas, rng), uniform])


def needs_exact_bdf(config: TrainConfig) -> bool:
    return bool(config.weights.backface)


def needs_exact_sdf(config: TrainConfig) -> bool:
    return bool(config.weights.volume_sdf) or needs_exact_bdf(config)


def needs_exact_medial(config: TrainConfig) -> bool:
    return bool(config.weights.medial_inner or config.weights.medial_outer)


def _float32(a: np.ndarray) -> np.ndarray:
    return a.astype(np.float32) if a.dtype.kind == "f" else a


def build_pools(geometry, config: TrainConfig, seed: int, progress: Callable[[str], None] | None = None) -> Pools:
    """Fixed pools of samples and exact ground truth (float32), computed once with the exact geometry."""
    say = progress or (lambda s: None)
    rng = np.random.default_rng(seed)
    cap = config.network.exterior_cap
    say("surface samples")
    surface, normals = geometry.sample_surface(config.pool_surface, seed)
    # The draws from rng must stay in this order (volume points, then medial points): the pools, and so
    # every trained model, are a function of the seed.
    volume = _mixed_points(geometry, surface, config.pool_volume, config.noise_sigmas, config.uniform_fraction,
                           config.box_pad, rng)
    if needs_exact_sdf(config):
        say("exact SDF of the volume pool")
        volume_sdf = geometry.signed_distance(volume)
    else:
        volume_sdf = np.zeros(volume.shape[0])
    if needs_exact_bdf(config):
        if not getattr(geometry, "has_backface", False):
            raise DmfInputError("--bdf needs a source with an exact backface distance (a mesh, or a scene that "
                                "has one)")
        say("exact backface distance of the volume pool")
        volume_bdf = geometry.backface_distance(volume)
    else:
        volume_bdf = np.zeros(volume.shape[0])
    medial_pts = _mixed_points(geometry, surface, config.pool_medial, config.medial_sigmas,
                               config.medial_uniform_fraction, config.box_pad, rng)
    if needs_exact_medial(config):
        say("exact medial field of the medial pool")
        m, inside = geometry.medial_field(medial_pts, cap=np.inf)
        valid = np.isfinite(m) & (m < cap)
        target = np.where(valid, m, cap)
        if config.outer_target_clip is not None:
            target = np.where(inside, target, np.minimum(target, config.outer_target_clip))
        inside = np.asarray(inside, bool)
    else:
        target = np.zeros(medial_pts.shape[0])
        inside = np.zeros(medial_pts.shape[0], bool)
        valid = np.zeros(medial_pts.shape[0], bool)
    return Pools(*map(_float32, (surface, normals, volume, volume_sdf, medial_pts, target, inside, valid,
                                 volume_bdf)))


def sample_batch(pools: Pools, key: jax.Array, config: TrainConfig, scale: int = 1) -> Batch:
    """A fixed-shape batch drawn from the pools with the key (jittable)."""
    k_s, k_v, k_m, k_c = jax.random.split(key, 4)
    i_s = samplers.pool_indices(k_s, pools.surface.shape[0], config.surface_batch * scale)
    i_v = samplers.pool_indices(k_v, pools.volume.shape[0], config.volume_batch * scale)
    i_m = samplers.pool_indices(k_m, pools.medial.shape[0], max(config.medial_batch * scale, 1))
    batch = Batch(
        surface=pools.surface[i_s],
        normals=pools.normals[i_s],
        volume=pools.volume[i_v],
        volume_sdf=pools.volume_sdf[i_v],
        medial=pools.medial[i_m],
        medial_target=pools.medial_target[i_m],
        medial_inside=pools.medial_inside[i_m],
        medial_valid=pools.medial_valid[i_m],
        volume_bdf=pools.volume_bdf[i_v] if needs_exact_bdf(config) else None,
    )
    if not needs_exact_sdf(config):
        # The release's volume samples: fresh Gaussian noise around the surface batch at every step.
        sigma = config.noise_sigmas[0]
        batch = batch._replace(volume=samplers.perturb(k_v, pools.surface[i_v], sigma))
    if not needs_exact_medial(config):
        batch = batch._replace(medial=batch.volume[: batch.medial.shape[0]])
    if config.curvature_batch:
        batch = batch._replace(curvature=batch.volume[: config.curvature_batch * scale])
    return batch
