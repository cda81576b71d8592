"""dmf.model.network: shapes, architecture recovery and its dict round trip, autodiff gradient vs finite differences,
medial identities."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmf.errors import DmfInputError
from dmf.model import network
from dmf.model.network import NetworkConfig

SMALL = NetworkConfig(dim=3, fourier_features=4, fourier_sigma=1.0, fourier_amplitude=1.0, width=16, depth=2,
                      head_width=8, head_depth=1, softplus_beta=4.0, exterior_cap=2.0)


@pytest.mark.parametrize("dim", [pytest.param(2, marks=pytest.mark.slow), 3])  # 2D: the slow tier (silhouettes)
def test_apply_shapes_and_leading_axes(key, dim):
    cfg = dataclasses.replace(SMALL, dim=dim)
    params = network.init(key, cfg)
    x = jax.random.uniform(jax.random.PRNGKey(1), (5, 7, dim), minval=-0.5, maxval=0.5)
    apply = jax.jit(network.apply)
    out = apply(params, x)
    assert out.sdf.shape == (5, 7) and out.grad.shape == (5, 7, dim)
    assert out.medial_inner.shape == (5, 7) and out.medial_outer.shape == (5, 7)
    flat = apply(params, x.reshape(-1, dim))
    np.testing.assert_allclose(np.asarray(out.sdf).ravel(), np.asarray(flat.sdf), rtol=1e-6, atol=1e-7)
    single = apply(params, x[2, 3])
    np.testing.assert_allclose(float(single.sdf), float(out.sdf[2, 3]), rtol=1e-5, atol=1e-6)


def test_config_recovered_from_params(key):
    params = network.init(key, SMALL)
    assert network.config_from_params(params) == dataclasses.replace(SMALL, fourier_sigma=NetworkConfig.fourier_sigma)
    no_ff = dataclasses.replace(SMALL, fourier_features=0, dim=2)
    assert network.config_from_params(network.init(key, no_ff)).fourier_features == 0
    assert NetworkConfig.from_dict(SMALL.as_dict()) == SMALL


def test_config_from_dict_rejects_unknown_keys():
    assert NetworkConfig.from_dict({"width": 8}) == NetworkConfig(width=8)
    with pytest.raises(DmfInputError, match="network config: unknown keys 'depht', 'widht'"):
        NetworkConfig.from_dict({**SMALL.as_dict(), "widht": 8, "depht": 2})


# What config.json held for every model while the feature-grid encoding existed (removed in issue 23).
NO_GRID_KEYS = {"grid_levels": 0, "grid_base": 16, "grid_features": 4, "grid_extent": 0.75}


def test_config_from_dict_drops_the_removed_grid_keys_and_refuses_a_grid():
    assert NetworkConfig.from_dict({**SMALL.as_dict(), **NO_GRID_KEYS}) == SMALL
    assert NetworkConfig.from_dict({"grid_levels": 0}) == NetworkConfig()
    for levels in (2, True, 1.0):
        with pytest.raises(DmfInputError, match="grid_levels is .*feature-grid encoding was removed"):
            NetworkConfig.from_dict({**SMALL.as_dict(), **NO_GRID_KEYS, "grid_levels": levels})
    params = network.init(jax.random.PRNGKey(0), SMALL)
    with pytest.raises(DmfInputError, match="feature grids"):
        network.config_from_params({**params, "grid": {"level_0": jnp.zeros((5, 5, 5, 2))}})


def test_the_activation_is_softplus_to_float32_rounding():
    """softplus_shared_exp (one exp per unit, a custom jvp) against jax.nn.softplus(βz)/β: value, first and
    second derivative (the losses differentiate ∇Φ again)."""
    z = jnp.linspace(-0.3, 0.3, 2001)
    beta = jnp.float32(100.0)
    act = lambda t: network.softplus_shared_exp(t, beta)  # noqa: E731
    ref = lambda t: jax.nn.softplus(beta * t) / beta  # noqa: E731
    np.testing.assert_allclose(act(z), ref(z), rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(jax.vmap(jax.grad(act))(z), jax.vmap(jax.grad(ref))(z), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(jax.vmap(jax.grad(jax.grad(act)))(z), jax.vmap(jax.grad(jax.grad(ref)))(z),
                               rtol=1e-4, atol=1e-3)


def test_signed_medial_takes_each_head_on_its_side():
    out = network.NetworkOutput(sdf=jnp.array([-0.1, 0.0, 0.2]), grad=jnp.zeros((3, 3)),
                                medial_inner=jnp.array([1.0, 2.0, 3.0]), medial_outer=jnp.array([4.0, 5.0, 6.0]))
    np.testing.assert_array_equal(np.asarray(network.signed_medial(out)), [1.0, 5.0, 6.0])


def test_paper_architecture_size(key):
    # shapes only: eval_shape builds no arrays
    params = jax.eval_shape(lambda k: network.init(k, NetworkConfig(dim=3)), key)
    backbone = params["backbone"]
    assert len(backbone) == 6 and backbone["layer_5"]["w"].shape == (256, 256)
    assert backbone["layer_0"]["w"].shape == (3 + 2 * 64, 256)
    for head in network.HEADS:
        assert len(params["heads"][head]) == 3 and params["heads"][head]["layer_0"]["w"].shape == (256, 64)
    # 6x256 backbone + four 2x64 heads, as counted by hand.
    expected = (131 * 256 + 256) + 5 * (256 * 256 + 256) + 3 * 64
    for out in (1, 3, 1, 1):
        expected += (256 * 64 + 64) + (64 * 64 + 64) + (64 * out + out)
    trainable = {k: v for k, v in params.items() if k != "constants"}
    assert sum(int(np.prod(a.shape)) for a in jax.tree_util.tree_leaves(trainable)) == expected
    small = network.init(key, SMALL)
    assert network.param_count(small) == sum(a.size for k, v in small.items() if k != "constants"
                                             for a in jax.tree_util.tree_leaves(v))


def test_autodiff_gradient_matches_finite_differences(key):
    params = network.init(key, SMALL)
    x = jax.random.uniform(jax.random.PRNGKey(2), (16, 3), minval=-0.5, maxval=0.5)
    _, grad = jax.jit(network.sdf_and_gradient)(params, x)
    h = 1e-2
    eye = jnp.eye(3, dtype=jnp.float32)
    sdf = jax.jit(network.sdf)
    fd = jnp.stack([(sdf(params, x + h * eye[k][None]) - sdf(params, x - h * eye[k][None])) / (2 * h)
                    for k in range(3)], axis=-1)
    np.testing.assert_allclose(np.asarray(grad), np.asarray(fd), rtol=2e-2, atol=2e-3)


def test_medial_bounds_by_construction(key):
    params = network.init(key, SMALL)
    x = jax.random.uniform(jax.random.PRNGKey(3), (512, 3), minval=-1.0, maxval=1.0)
    out = jax.jit(network.apply)(params, x)
    m = jax.jit(network.medial)(params, x)
    assert np.all(np.asarray(m) >= np.abs(np.asarray(out.sdf)))
    assert np.all(np.asarray(out.medial_outer) <= np.abs(np.asarray(out.sdf)) + 2.0 + 1e-5)
    np.testing.assert_array_equal(
        np.asarray(m), np.where(np.asarray(out.sdf) < 0, np.asarray(out.medial_inner), np.asarray(out.medial_outer)))


def test_radii_are_the_medial_heads_before_the_smooth_max(key):
    """M = |Φ| + softplus(k(h − |Φ|))/k with the radii apply_with_radii returns, and ∂loss/∂h stays
    non-zero where h < |Φ| (supervising M itself there has a vanishing gradient)."""
    params = network.init(key, SMALL)
    x = jax.random.uniform(jax.random.PRNGKey(5), (256, 3), minval=-1.0, maxval=1.0)
    out, r_in, r_out = jax.jit(network.apply_with_radii)(params, x)
    k = float(params["constants"]["medial_sharpness"])
    a = np.abs(np.asarray(out.sdf, np.float64))
    # initial radii start near the typical thickness of a size-1 shape (last layers are scaled by 0.1)
    assert abs(float(jnp.median(r_in)) - network.INITIAL_INNER_RADIUS) < 0.05
    assert abs(float(jnp.median(r_out)) - network.INITIAL_OUTER_RADIUS) < 0.15
    for radius, m in ((r_in, out.medial_inner), (r_out, out.medial_outer)):
        expected = a + np.logaddexp(0.0, k * (np.asarray(radius, np.float64) - a)) / k
        np.testing.assert_allclose(np.asarray(m), expected, rtol=1e-5, atol=1e-6)
    far = jnp.array([[0.0, 0.0, 0.0]])
    big = jax.tree_util.tree_map(lambda v: v, params)  # a fresh nested dict to edit
    big["heads"]["sdf"]["layer_1"]["b"] = jnp.array([5.0])  # |Φ| ≈ 5 ≫ h ≤ cap
    g_m = jax.grad(lambda p: network.apply(p, far).medial_outer[0])(big)["heads"]["medial_outer"]["layer_1"]["b"]
    g_r = jax.grad(lambda p: network.apply_with_radii(p, far)[2][0])(big)["heads"]["medial_outer"]["layer_1"]["b"]
    assert abs(float(g_m[0])) < 1e-12 < abs(float(g_r[0]))


def test_medial_center_lies_on_the_spoke(key):
    params = network.init(key, SMALL)
    x = jax.random.uniform(jax.random.PRNGKey(4), (64, 3), minval=-1.0, maxval=1.0)
    c = np.asarray(jax.jit(network.medial_center)(params, x))
    phi, grad = (np.asarray(a) for a in jax.jit(network.sdf_and_gradient)(params, x))
    m = np.asarray(jax.jit(network.medial)(params, x))
    unit = grad / np.linalg.norm(grad, axis=-1, keepdims=True)
    expected = np.asarray(x) + (np.sign(phi) * (m - np.abs(phi)))[:, None] * unit
    np.testing.assert_allclose(c, expected, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(c - np.asarray(x), axis=-1), m - np.abs(phi), rtol=1e-4, atol=1e-5)


@pytest.mark.slow  # 11-19 s cold: the fast tier must stay under 6 minutes with the install
def test_medial_gradient_matches_finite_differences_and_transforms(key):
    params = network.init(key, SMALL)
    x = jax.random.uniform(jax.random.PRNGKey(5), (8, 3), minval=-0.5, maxval=0.5)
    m, gm = jax.jit(network.medial_gradient)(params, x)
    h = 1e-2
    eye = jnp.eye(3, dtype=jnp.float32)
    medial = jax.jit(network.medial)
    fd = jnp.stack([(medial(params, x + h * eye[k][None]) - medial(params, x - h * eye[k][None])) / (2 * h)
                    for k in range(3)], axis=-1)
    same_side = np.all(np.abs(np.asarray(network.sdf(params, x)))[:, None] > 2 * h * np.linalg.norm(np.asarray(gm), axis=-1, keepdims=True), axis=-1)
    np.testing.assert_allclose(np.asarray(gm)[same_side], np.asarray(fd)[same_side], rtol=5e-2, atol=5e-3)
    # grad with respect to the params, through the derived quantities, is finite and non-zero
    g = jax.jit(jax.grad(lambda p: jnp.sum(network.medial_center(p, x) ** 2)))(params)
    leaves = jax.tree_util.tree_leaves({k: v for k, v in g.items() if k != "constants"})
    assert all(np.all(np.isfinite(np.asarray(a))) for a in leaves)
    assert sum(float(jnp.sum(jnp.abs(a))) for a in leaves) > 0
    # vmap over several parameter sets
    keys = jax.random.split(key, 3)
    stacked = jax.vmap(lambda k: network.init(k, SMALL))(keys)
    vm = jax.jit(jax.vmap(lambda p: network.medial(p, x)))(stacked)
    assert vm.shape == (3, 8)
    np.testing.assert_allclose(np.asarray(vm[1]), np.asarray(network.medial(network.init(keys[1], SMALL), x)), rtol=1e-5)


def test_make_network_factory(key):
    init_fn, apply_fn = network.make_network(SMALL)
    params = init_fn(key)
    x = jnp.zeros((4, 3), jnp.float32)
    np.testing.assert_array_equal(np.asarray(apply_fn(params, x).sdf), np.asarray(network.apply(network.init(key, SMALL), x).sdf))


def test_the_backface_head_is_phi_inside_and_at_least_phi_outside_by_construction(key):
    with_head = dataclasses.replace(SMALL, backface_head=True)
    params = network.init(key, with_head)
    # Larger head weights, so that the ratio ρ varies a lot over the points, and Φ shifted so that about half
    # of them are outside.
    x = jax.random.uniform(jax.random.PRNGKey(3), (2048, 3), minval=-1.0, maxval=1.0)
    last = f"layer_{SMALL.head_depth}"
    params["heads"]["backface"][last]["w"] = 300.0 * params["heads"]["backface"][last]["w"]
    params["heads"]["sdf"][last]["b"] = params["heads"]["sdf"][last]["b"] - jnp.median(network.apply(params, x).sdf)
    out = jax.jit(network.apply)(params, x)
    sdf, b = np.asarray(out.sdf), np.asarray(out.backface)
    assert (sdf < 0).any() and (sdf > 0).any()
    np.testing.assert_array_equal(b[sdf <= 0], sdf[sdf <= 0])
    assert np.all(b[sdf > 0] >= sdf[sdf > 0]) and np.ptp(b[sdf > 0] / sdf[sdf > 0]) > 0.5
    # The tracer's cheaper path (backbone, Φ head and backface head only) gives the same values.
    np.testing.assert_allclose(np.asarray(jax.jit(network.backface)(params, x)), b, rtol=1e-6, atol=1e-7)
    # The other four heads start as they do without the fifth, and the architecture is recovered.
    fresh = network.init(key, with_head)
    plain = network.apply(network.init(key, SMALL), x)
    for name in ("sdf", "grad", "medial_inner", "medial_outer"):
        np.testing.assert_array_equal(np.asarray(getattr(plain, name)), np.asarray(getattr(network.apply(fresh, x), name)))
    assert plain.backface is None
    assert network.config_from_params(params).backface_head and network.has_backface_head(params)
    with pytest.raises(ValueError, match="no backface head"):
        network.backface(network.init(key, SMALL), x)
