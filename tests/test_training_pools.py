"""dmf.model.training.pools: the pools against the sphere's closed forms, and the per-step Batch."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from training_testing import RADIUS, icosphere_ply

from dmf.geometry import load_geometry
from dmf.model import losses, training


@pytest.fixture(scope="module")
def sphere(tmp_path_factory):
    return load_geometry(icosphere_ply(tmp_path_factory.mktemp("mesh")))


@pytest.fixture(scope="module")
def pools(sphere):
    return training.build_pools(sphere, training.preset("quick"), seed=0)


def test_pools_match_the_sphere_closed_form(sphere, pools):
    config = training.preset("quick")
    assert isinstance(pools, training.Pools)
    assert all(v.dtype in (np.float32, np.bool_) for v in pools)
    assert pools.surface.shape == (config.pool_surface, 3)
    np.testing.assert_allclose(np.linalg.norm(pools.surface, axis=1), RADIUS, atol=5e-3)
    np.testing.assert_allclose(np.sum(pools.surface * pools.normals, axis=1) / RADIUS, 1.0, atol=2e-2)
    # the icosphere's facets sit up to ~4e-3 inside the sphere
    np.testing.assert_allclose(pools.volume_sdf, np.linalg.norm(pools.volume, axis=1) - RADIUS, atol=6e-3)
    inside = pools.medial_inside
    assert inside.any() and (~inside).any()
    # M⁻ = R; a few points near the centre, where spokes of a faceted sphere are ill-conditioned, are off
    err = np.abs(pools.medial_target[inside] - RADIUS)
    assert np.median(err) < 5e-3 and np.quantile(err, 0.8) < 2e-2
    assert not pools.medial_valid[~inside].any()  # M⁺ = ∞ outside a sphere: stored at the cap, then clipped
    np.testing.assert_allclose(pools.medial_target[~inside], min(config.network.exterior_cap, config.outer_target_clip))


def test_batches_are_a_function_of_the_key(pools):
    config = training.preset("quick")
    jp = training.Pools(*map(jnp.asarray, pools))
    b1 = training.sample_batch(jp, jax.random.PRNGKey(3), config)
    b2 = training.sample_batch(jp, jax.random.PRNGKey(3), config)
    assert isinstance(b1, losses.Batch)
    assert b1.surface.shape == (config.surface_batch, 3) and b1.medial.shape == (config.medial_batch, 3)
    assert b1.curvature is None  # the quick preset has no curvature batch
    for a, b in zip(b1, b2):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    b3 = training.sample_batch(jp, jax.random.PRNGKey(4), config)
    assert not np.array_equal(np.asarray(b1.surface), np.asarray(b3.surface))


def test_batch_without_exact_targets_and_with_curvature(pools):
    """The release's self-supervised setting: fresh noise around the surface, medial points = volume points."""
    config = dataclasses.replace(training.preset("quick"), curvature_batch=16)
    config = dataclasses.replace(config, weights=dataclasses.replace(config.weights, volume_sdf=0.0, medial_inner=0.0,
                                                                     medial_outer=0.0))
    assert not training.needs_exact_sdf(config) and not training.needs_exact_medial(config)
    jp = training.Pools(*map(jnp.asarray, pools))
    batch = jax.jit(lambda k: training.sample_batch(jp, k, config, scale=2))(jax.random.PRNGKey(0))
    assert batch.volume.shape == (2 * config.volume_batch, 3)
    np.testing.assert_array_equal(np.asarray(batch.medial), np.asarray(batch.volume[: 2 * config.medial_batch]))
    np.testing.assert_array_equal(np.asarray(batch.curvature), np.asarray(batch.volume[:32]))
