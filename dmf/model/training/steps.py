"""The jitted solver steps of one shape (`train`) and of a group of shapes (`train_shapes`), in one place.

Every step is module-level, with the config (and the device mesh) static and the pools, constants and keys
arguments, so that every run of one config, pool size and layout reuses one compilation (in a process, and
across processes through a persistent compilation cache); pools closed over would be baked into each program
as constants and compiled again for every shape.

A group's step advances K shapes stacked on a leading axis, which is sharded over a one-axis device mesh.
Two ways to batch the shapes on each device give the same numbers up to float reordering:

- ``"vmap"``: one batched program. On a GPU the K shapes' matmuls become one wider kernel.
- ``"map"``: `shard_map` over the shape axis, then `lax.map` over each device's own shapes, so that every
  shape runs the single-shape program, one after another. On XLA:CPU this is what pays: the vmapped program
  ran 4× slower than the unbatched one at K = 1 and 2.2× slower per shape at K = 8 (benchmarks.scaling,
  BUILD_NOTES issue 14), where one core has no spare width for the batch to fill.

``"auto"`` picks ``"map"`` on CPU devices and ``"vmap"`` elsewhere.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from dmf.errors import DmfInputError
from dmf.model.training.config import TrainConfig
from dmf.model.training.solvers import make_lbfgs, make_pool_objective, make_solver

BATCHINGS = ("auto", "vmap", "map")


def progress_fraction(config: TrainConfig, step):
    """Training progress in [0, 1] at `step`, the argument of the losses' schedules."""
    return jnp.asarray(step, jnp.float32) / jnp.float32(max(config.steps + config.lbfgs_steps, 1))


def batch_sharding(mesh: Mesh | None):
    """Data parallelism over `mesh`'s first axis: every batch array split along its first dimension."""
    return None if mesh is None else NamedSharding(mesh, PartitionSpec(mesh.axis_names[0]))


def sgd_solver(config: TrainConfig, constants, mesh: Mesh | None = None):
    """The main phase's jaxopt solver over fun(trainable, key, progress, pools)."""
    return make_solver(config, make_pool_objective(config, constants, batch_sharding=batch_sharding(mesh)))


def lbfgs_solver(config: TrainConfig, constants, mesh: Mesh | None = None):
    """The final phase's jaxopt.LBFGS over fun(trainable, key, progress, pools), on batches `lbfgs_batch_scale`
    times larger."""
    return make_lbfgs(make_pool_objective(config, constants, scale=config.lbfgs_batch_scale,
                                          batch_sharding=batch_sharding(mesh)),
                      config.lbfgs_linesearch, config.lbfgs_linesearch_init)


# ---- one shape; `mesh` (static) is the data-parallel mesh or None ---------------------------------------

@functools.partial(jax.jit, static_argnames=("config", "mesh"))
def sgd_init(config, mesh, trainable, constants, pools, k_data):
    return sgd_solver(config, constants, mesh).init_state(trainable, jax.random.fold_in(k_data, 0),
                                                          progress_fraction(config, 0), pools)


@functools.partial(jax.jit, static_argnames=("config", "mesh"))
def sgd_update(config, mesh, trainable, state, constants, pools, k_data, step):
    return sgd_solver(config, constants, mesh).update(trainable, state, jax.random.fold_in(k_data, step),
                                                      progress_fraction(config, step), pools)


@functools.partial(jax.jit, static_argnames=("config", "mesh"))
def lbfgs_init(config, mesh, trainable, constants, pools, batch_key):
    return lbfgs_solver(config, constants, mesh).init_state(trainable, batch_key, jnp.float32(1.0), pools)


@functools.partial(jax.jit, static_argnames=("config", "mesh"))
def lbfgs_update(config, mesh, trainable, state, constants, pools, batch_key):
    return lbfgs_solver(config, constants, mesh).update(trainable, state, batch_key, jnp.float32(1.0), pools)


# ---- a group; `mesh` (static) is the one-axis shape mesh -------------------------------------------------

def resolve_batching(batching: str, mesh: Mesh) -> str:
    """"vmap" or "map" for `batching` ("auto": "map" on CPU devices, "vmap" elsewhere)."""
    if batching not in BATCHINGS:
        raise DmfInputError(f"unknown batching {batching!r} (expected one of {', '.join(BATCHINGS)})")
    if batching != "auto":
        return batching
    return "map" if mesh.devices.flat[0].platform == "cpu" else "vmap"


def _over_shapes(mesh: Mesh, batching: str, per_shape, stacked, shared):
    """per_shape(*stacked_i, *shared) for every shape i of the stacked pytrees (leading shape axis); the
    results stacked the same way. `shared` (constants, keys, the step) is the same for every shape."""
    if batching == "vmap":
        return jax.vmap(lambda *xs: per_shape(*xs, *shared))(*stacked)
    along, replicated = PartitionSpec(mesh.axis_names[0]), PartitionSpec()

    def block(stacked_block, shared_block):
        return jax.lax.map(lambda xs: per_shape(*xs, *shared_block), stacked_block)

    # jaxopt's solvers mix per-shape and shared values in their conds and loops, which the varying-axes check
    # rejects; nothing here communicates across devices, so the check has nothing to protect.
    return jax.shard_map(block, mesh=mesh, in_specs=(along, replicated), out_specs=along,
                         check_vma=False)(tuple(stacked), tuple(shared))


@functools.partial(jax.jit, static_argnames=("config", "mesh", "batching"))
def group_sgd_init(config, mesh, batching, trainable, constants, pools, k_data):
    def one(tr, p, constants, k_data):
        return sgd_solver(config, constants).init_state(tr, jax.random.fold_in(k_data, 0),
                                                        progress_fraction(config, 0), p)
    return _over_shapes(mesh, batching, one, (trainable, pools), (constants, k_data))


@functools.partial(jax.jit, static_argnames=("config", "mesh", "batching"))
def group_sgd_update(config, mesh, batching, trainable, state, constants, pools, k_data, step):
    def one(tr, st, p, constants, k_data, step):
        return sgd_solver(config, constants).update(tr, st, jax.random.fold_in(k_data, step),
                                                    progress_fraction(config, step), p)
    return _over_shapes(mesh, batching, one, (trainable, state, pools), (constants, k_data, step))


@functools.partial(jax.jit, static_argnames=("config", "mesh", "batching"))
def group_lbfgs_init(config, mesh, batching, trainable, constants, pools, batch_key):
    def one(tr, p, constants, batch_key):
        return lbfgs_solver(config, constants).init_state(tr, batch_key, jnp.float32(1.0), p)
    return _over_shapes(mesh, batching, one, (trainable, pools), (constants, batch_key))


@functools.partial(jax.jit, static_argnames=("config", "mesh", "batching"))
def group_lbfgs_update(config, mesh, batching, trainable, state, constants, pools, batch_key):
    def one(tr, st, p, constants, batch_key):
        return lbfgs_solver(config, constants).update(tr, st, batch_key, jnp.float32(1.0), p)
    return _over_shapes(mesh, batching, one, (trainable, state, pools), (constants, batch_key))
