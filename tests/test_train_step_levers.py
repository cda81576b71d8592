"""The optional training-step levers of issue 13 (benchmarks.train_step) against the default path, on a tiny network:
forward-mode and analytic ∇Φ (losses.value_radii_and_input_grad_forward, network.apply_with_radii_and_sdf_gradient,
loss_terms(input_gradient="forward" | "analytic")) and the exact
softplus rewrites (network.ACTIVATIONS) give the default's loss value and parameter gradient to float32 tolerance,
and the defaults are the path they were."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmf.model import losses, network

CONFIG = network.NetworkConfig(dim=3, fourier_features=4, fourier_sigma=2.0, fourier_amplitude=1.0,
                               width=16, depth=2, head_width=8, head_depth=1)
# The default preset's kind of terms: those reading ∇Φ (the eikonal's and the normals' second derivatives) and the
# supervised medial ones; curvature (a third derivative, slow to compile) and the self-supervised medial terms keep
# their reverse-mode derivatives in either mode.
WEIGHTS = losses.LossWeights(volume_sdf=10.0, medial_inner=10.0, medial_outer=1.0, curvature=0.0, inscription=0.0,
                             orthogonality=0.0)


def _batch(key, n=24):
    ks = jax.random.split(key, 6)
    normals = jax.random.normal(ks[1], (n, 3))
    return losses.Batch(
        surface=0.5 * jax.random.normal(ks[0], (n, 3)),
        normals=normals / jnp.linalg.norm(normals, axis=-1, keepdims=True),
        volume=0.5 * jax.random.normal(ks[2], (n, 3)),
        volume_sdf=0.1 * jax.random.normal(ks[3], (n,)),
        medial=0.5 * jax.random.normal(ks[4], (n, 3)),
        medial_target=jnp.abs(0.2 * jax.random.normal(ks[5], (n,))),
        medial_inside=jnp.arange(n) % 2 == 0,
        medial_valid=jnp.arange(n) % 3 != 0,
        curvature=0.5 * jax.random.normal(ks[0], (n // 2, 3)),
    )


def _value_and_grad(params, batch, **kw):
    trainable = {k: v for k, v in params.items() if k != "constants"}

    def fun(t):
        return losses.total_loss({**t, "constants": params["constants"]}, batch, WEIGHTS, jnp.float32(0.5), **kw)[0]
    return jax.jit(jax.value_and_grad(fun))(trainable)


def _max_rel(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    scale = max(float(jnp.max(jnp.abs(x))) for x in lb)
    return max(float(jnp.max(jnp.abs(x - y))) for x, y in zip(la, lb)) / scale


@pytest.fixture(scope="module")
def setup():
    params = network.init(jax.random.PRNGKey(0), CONFIG)
    batch = _batch(jax.random.PRNGKey(1))
    return params, batch, _value_and_grad(params, batch)


def test_forward_input_gradient_matches_reverse(setup):
    params, batch, (value, grad) = setup
    x = batch.volume
    ref = jax.jit(losses.value_radii_and_input_grad)(params, x)
    fwd = jax.jit(losses.value_radii_and_input_grad_forward)(params, x)
    np.testing.assert_allclose(fwd[3], ref[3], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(fwd[0].sdf, ref[0].sdf, rtol=1e-6, atol=1e-7)
    v, g = _value_and_grad(params, batch, input_gradient="forward")
    assert abs(float(v - value)) <= 1e-5 * abs(float(value))
    assert _max_rel(g, grad) < 1e-4


def test_analytic_input_gradient_matches_reverse(setup):
    params, batch, (value, grad) = setup
    x = batch.volume
    ref = jax.jit(losses.value_radii_and_input_grad)(params, x)
    ana = jax.jit(network.apply_with_radii_and_sdf_gradient)(params, x)
    np.testing.assert_allclose(ana[3], ref[3], rtol=1e-5, atol=1e-6)
    for a, b in zip(ana[0], ref[0]):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    # Through the whole loss with the shared-exp softplus: its analytic slope in the Φ path and its custom jvp rule in
    # the other heads (one compile for both; the activation's second derivative is checked on its own below).
    v, g = _value_and_grad(params, batch, input_gradient="analytic", activation="softplus_shared_exp")
    assert abs(float(v - value)) <= 1e-5 * abs(float(value))
    assert _max_rel(g, grad) < 1e-4


@pytest.mark.parametrize("activation", ["softplus_shared_exp", "relu_log1p"])
def test_exact_softplus_rewrites_match(activation):
    z = jnp.linspace(-0.3, 0.3, 2001)
    beta = jnp.float32(100.0)
    act = network.activation_fn(activation)
    ref = network.activation_fn("softplus")
    np.testing.assert_allclose(act(z, beta), ref(z, beta), rtol=1e-6, atol=1e-8)
    d1 = jax.vmap(jax.grad(lambda t: act(t, beta)))(z)
    d2 = jax.vmap(jax.grad(jax.grad(lambda t: act(t, beta))))(z)
    np.testing.assert_allclose(d1, jax.vmap(jax.grad(lambda t: ref(t, beta)))(z), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(d2, jax.vmap(jax.grad(jax.grad(lambda t: ref(t, beta))))(z), rtol=1e-4, atol=1e-3)


def test_defaults_are_the_training_path(setup):
    params, batch, _ = setup
    out = jax.jit(network.apply)(params, batch.volume)
    same = jax.jit(lambda p, x: network.apply(p, x, "softplus"))(params, batch.volume)
    assert all(bool(jnp.array_equal(a, b)) for a, b in zip(out, same))
    with pytest.raises(ValueError):
        network.activation_fn("tanh")
    with pytest.raises(ValueError):
        losses.value_radii_and_input_grad(params, batch.volume, mode="sideways")


def test_squareplus_is_smooth_and_positive():
    z = jnp.linspace(-1.0, 1.0, 101)
    beta = jnp.float32(100.0)
    y = network.squareplus(z, beta)
    assert bool(jnp.all(y > 0)) and bool(jnp.all(jnp.diff(y) > 0))
    np.testing.assert_allclose(float(network.squareplus(jnp.float32(0.0), beta)), np.log(2.0) / 100.0, rtol=1e-5)
