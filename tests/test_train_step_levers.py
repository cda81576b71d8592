"""The optional training-step levers of issue 13 (benchmarks.train_step) against the default path, on a tiny network:
forward-mode and analytic ∇Φ (losses.value_radii_and_input_grad_forward, network.apply_with_radii_and_sdf_gradient,
loss_terms(input_gradient="forward" | "analytic")) and the exact
softplus rewrites (network.ACTIVATIONS) give the default's loss value and parameter gradient to float32 tolerance,
and the defaults are the path they were."""
import dataclasses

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
    # (tree leaves: the absent backface head is None, an empty subtree)
    for a, b in zip(jax.tree_util.tree_leaves(ana[0]), jax.tree_util.tree_leaves(ref[0]), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    # Through the whole loss with the shared-exp softplus: its analytic slope in the Φ path and its custom jvp rule in
    # the other heads (one compile for both; the activation's second derivative is checked on its own below).
    v, g = _value_and_grad(params, batch, input_gradient="analytic", activation="softplus_shared_exp")
    assert abs(float(v - value)) <= 1e-5 * abs(float(value))
    assert _max_rel(g, grad) < 1e-4


@pytest.mark.parametrize("activation", ["softplus", "softplus_shared_exp", "relu_log1p"])
def test_exact_softplus_rewrites_match(activation):
    z = jnp.linspace(-0.3, 0.3, 2001)
    beta = jnp.float32(100.0)
    act = network.activation_fn(activation)
    ref = network.activation_fn("softplus_reference")  # jax.nn.softplus(βz)/β
    np.testing.assert_allclose(act(z, beta), ref(z, beta), rtol=1e-6, atol=1e-8)
    d1 = jax.vmap(jax.grad(lambda t: act(t, beta)))(z)
    d2 = jax.vmap(jax.grad(jax.grad(lambda t: act(t, beta))))(z)
    np.testing.assert_allclose(d1, jax.vmap(jax.grad(lambda t: ref(t, beta)))(z), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(d2, jax.vmap(jax.grad(jax.grad(lambda t: ref(t, beta))))(z), rtol=1e-4, atol=1e-3)


def test_defaults_are_the_training_path(setup):
    params, batch, _ = setup
    out = jax.jit(network.apply)(params, batch.volume)
    same = jax.jit(lambda p, x: network.apply(p, x, "softplus"))(params, batch.volume)
    assert all(bool(jnp.array_equal(a, b)) for a, b in zip(jax.tree_util.tree_leaves(out), jax.tree_util.tree_leaves(same),
                                                            strict=True))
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


# ---- the feature-grid encoding (NetworkConfig.grid_levels) -------------------------------------------------

GRID_CONFIG = network.NetworkConfig(dim=3, fourier_features=4, fourier_sigma=2.0, fourier_amplitude=1.0,
                                    width=16, depth=2, head_width=8, head_depth=1,
                                    grid_levels=2, grid_base=4, grid_features=2)


@pytest.fixture(scope="module")
def grid_params():
    params = network.init(jax.random.PRNGKey(3), GRID_CONFIG)
    # The grid starts at ±1e-4, too small to matter; scaled up so that these checks test the grid's part.
    params["grid"] = jax.tree_util.tree_map(lambda a: a * 3e3, params["grid"])
    return params


def test_grid_input_gradient_matches_finite_differences(grid_params):
    x = jax.random.uniform(jax.random.PRNGKey(4), (32, 3), minval=-0.9, maxval=0.9)
    _, grad = network.sdf_and_gradient(grid_params, x)
    h = 1e-3
    fd = np.stack([(np.asarray(network.sdf(grid_params, x + h * e[None])) - np.asarray(network.sdf(grid_params, x - h * e[None])))
                   / (2 * h) for e in np.eye(3, dtype=np.float32)], axis=-1)
    assert np.max(np.abs(fd - np.asarray(grad))) < 2e-3 * max(1.0, float(np.max(np.abs(fd))))
    assert float(np.max(np.abs(grad))) > 1e-2  # the grid does move Φ here


def test_grid_gradient_is_continuous_across_cell_faces(grid_params):
    """Smoothstep weights: ∇Φ has no jump where a point crosses a cell face (trilinear weights would jump)."""
    extent, r = GRID_CONFIG.grid_extent, GRID_CONFIG.grid_base
    face = -extent + 2 * extent / r * 2  # a face of level 0 (and of level 1)
    x = jnp.array([[face - 1e-5, 0.13, -0.21], [face + 1e-5, 0.13, -0.21]])
    _, g = network.sdf_and_gradient(grid_params, x)
    assert float(jnp.max(jnp.abs(g[0] - g[1]))) < 1e-3


def test_grid_config_round_trips_through_the_params(grid_params):
    recovered = network.config_from_params(grid_params)
    assert recovered == dataclasses.replace(GRID_CONFIG, fourier_sigma=recovered.fourier_sigma)
    assert "grid_extent" not in network.init(jax.random.PRNGKey(0), CONFIG)["constants"]  # old models unchanged


def test_grid_loss_gradient_reaches_the_grid(grid_params):
    batch = _batch(jax.random.PRNGKey(5))
    value, grad = _value_and_grad(grid_params, batch)
    assert np.isfinite(float(value))
    for level in grad["grid"].values():
        assert np.all(np.isfinite(np.asarray(level))) and float(jnp.max(jnp.abs(level))) > 0


def test_grid_model_saves_loads_and_is_refused_under_another_config(tmp_path, grid_params):
    from dmf.errors import DmfInputError
    from dmf.model import model_io

    flat = model_io.flatten_params(jax.tree_util.tree_map(np.asarray, grid_params))
    checked = model_io.checked_params(flat, GRID_CONFIG, tmp_path / "params.npz")
    assert set(checked) == set(flat)
    with pytest.raises(DmfInputError, match="unexpected .*grid/level_0"):
        model_io.checked_params(flat, CONFIG, tmp_path / "params.npz")
    with pytest.raises(DmfInputError, match="grid_extent"):
        model_io.checked_params(flat, dataclasses.replace(GRID_CONFIG, grid_extent=0.5), tmp_path / "params.npz")
    # A config.json asking for grids of more than 1 GiB is refused before init would allocate them.
    huge = dataclasses.replace(GRID_CONFIG, grid_levels=6, grid_base=256)
    model_io.save_model(tmp_path / "model", jax.tree_util.tree_map(np.asarray, grid_params), {"network": huge.as_dict()})
    with pytest.raises(DmfInputError, match="feature grids would hold"):
        model_io.load_model(tmp_path / "model")


def test_lbfgs_objective_executions_per_iteration_are_pinned():
    """The training LBFGS (solvers.make_lbfgs with TrainConfig's line-search defaults) runs the objective
    2.5–3.5 times per iteration on this problem (3.03 measured, zoom from an increased step); counted inside the
    compiled update by a callback, and equal to jaxopt's own count. A change that makes the line search
    costlier (or silently skips it) fails here. benchmarks.train_step measures the same on a real scene."""
    from dmf.model.training import TrainConfig, solvers

    params = network.init(jax.random.PRNGKey(0), CONFIG)
    trainable, constants = solvers.split_constants(params)
    batch = _batch(jax.random.PRNGKey(1), 64)
    calls = []

    def fun(t, key, progress):
        jax.debug.callback(lambda: calls.append(1))
        return losses.total_loss({**t, "constants": constants}, batch, WEIGHTS, progress)

    defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
    solver = solvers.make_lbfgs(fun, defaults["lbfgs_linesearch"], defaults["lbfgs_linesearch_init"])
    state = jax.jit(lambda t: solver.init_state(t, None, 0.0))(trainable)
    update = jax.jit(lambda t, s: solver.update(t, s, None, 0.0))
    calls.clear()
    iterations = 30
    for _ in range(iterations):
        trainable, state = update(trainable, state)
    jax.block_until_ready(trainable)
    jax.effects_barrier()
    per_iteration = len(calls) / iterations
    assert 2.5 <= per_iteration <= 3.5
    assert abs(int(state.num_grad_eval) - (len(calls) + 1)) <= 1  # + the init's evaluation
    assert float(state.value) < float(losses.total_loss(params, batch, WEIGHTS, 0.0)[0])
