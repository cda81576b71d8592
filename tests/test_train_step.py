"""The training step's cost, pinned on a tiny network: the objective executions per LBFGS iteration.

(The issue 13 levers that this file's predecessor, test_train_step_levers.py, compared against the default —
forward-mode and analytic ∇Φ, alternative activations, feature grids — were removed in issue 23; docs/levers.md
keeps their measurements. The default activation's exactness is tested in test_network.py.)"""
import dataclasses

import jax
import jax.numpy as jnp
import pytest

from dmf.model import losses, network

CONFIG = network.NetworkConfig(dim=3, fourier_features=4, fourier_sigma=2.0, fourier_amplitude=1.0,
                               width=16, depth=2, head_width=8, head_depth=1)
# The default preset's kind of terms: those reading ∇Φ (the eikonal's and the normals' second derivatives) and the
# supervised medial ones; curvature (a third derivative, slow to compile) and the self-supervised medial terms off.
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


@pytest.mark.slow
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
