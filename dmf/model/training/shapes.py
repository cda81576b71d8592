"""Many shapes in one program: K shapes trained together, each exactly as it would be trained alone.

    results = train_shapes(geometries, config, seed=0, checkpoint_path=out / GROUP_CHECKPOINT)

The K shapes' parameters and solver states are stacked on a leading shape axis and advanced by one jitted
step (`dmf.model.training.steps`: vmapped, or mapped shape by shape on CPU); the shape axis is sharded over a
`jax.sharding.Mesh` of the devices (``shape_mesh``), padded to a multiple of the device count by repeating
the last shape (its copies are dropped). Every shape starts from
the same initial parameters and draws the same batch indices at each step as a run of `train` with the same
seed, so shape k of a group and a run of shape k alone differ only by float reordering.

A group writes one checkpoint (the K shapes' stacked state, the group's run record), so that a killed
group resumes all its shapes from one consistent step, bitwise; the per-shape model directories that
`dmf train MESH ... --out DIR` writes at the end have the format of a single-shape run.
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import os
import pathlib
import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from dmf import atomic, inputs
from dmf.errors import DmfInputError
from dmf.model import network
from dmf.model.training.checkpoints import (checkpoint_info, checkpoint_phase, config_hash, load_checkpoint,
                                            save_checkpoint)
from dmf.model.training.config import TrainConfig
from dmf.model.training.loop import LOG, TrainResult, LoopProgram, run_loop, write_log
from dmf.model.training.pools import POOL_ARRAYS, Pools, build_pools
from dmf.model.training import steps
from dmf.model.training.solvers import split_constants, state_loss_and_terms

SHAPE_AXIS = "shape"
GROUP_CHECKPOINT = "group-checkpoint.npz"


def shape_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A one-axis mesh (SHAPE_AXIS) over the devices (default: all of them, every process's)."""
    return Mesh(np.asarray(list(jax.devices() if devices is None else devices)), (SHAPE_AXIS,))


def padded_count(k: int, mesh: Mesh) -> int:
    """K rounded up to a multiple of the mesh's devices: the shape axis must split evenly."""
    n = mesh.devices.size
    return -(-k // n) * n


def group_run_record(runs: Sequence[dict], names: Sequence[str]) -> dict:
    """The run record of a group: each shape's run record (checkpoints.run_record) under its name, in order."""
    return json.loads(json.dumps({"group": [{"name": n, **r} for n, r in zip(names, runs)]}))


def group_differences(recorded: dict | None, wanted: dict) -> list[str]:
    """How a checkpoint's group record differs from the wanted one, one phrase per shape (empty: the same)."""
    if not isinstance(recorded, dict) or not isinstance(recorded.get("group"), list):
        return ["it is not a group's checkpoint"]
    a, b = recorded["group"], wanted["group"]
    if len(a) != len(b):
        return [f"{len(a)} shapes, this run {len(b)}"]
    out = []
    for i, (x, y) in enumerate(zip(a, b)):
        if x != y:
            parts = [k for k in ("name", "source", "train", "seed") if x.get(k) != y.get(k)]
            out.append(f"shape {i} ({y.get('name')}): {', '.join(parts)}")
    return out


def _stacked(trees: Sequence, pad_to: int):
    """The trees stacked on a new leading axis, the last one repeated up to pad_to entries."""
    trees = list(trees) + [trees[-1]] * (pad_to - len(trees))
    return jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *trees)


def _pool_cache_path(cache_dir: pathlib.Path, source_id: dict, config: TrainConfig, seed: int) -> pathlib.Path:
    return cache_dir / f"{config_hash({'source': source_id, 'train': config.as_dict(), 'seed': seed})[:16]}.npz"


def _load_cached_pools(path: pathlib.Path) -> Pools | None:
    """The cached pools, or None when the file is missing or cannot be trusted (then they are rebuilt)."""
    if not path.is_file():
        return None
    try:
        data, _, checked = inputs.verified_arrays(atomic.load_npz(path), path)
        if not checked or set(data) != set(POOL_ARRAYS):
            return None
        return Pools(*(data[f] for f in POOL_ARRAYS))
    except (DmfInputError, OSError, ValueError, EOFError, KeyError):
        return None


def _usable_cores() -> int:
    """The cores this process may run on (taskset, a cgroup's cpuset), not the machine's."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # no sched_getaffinity (macOS)
        return os.cpu_count() or 1


def build_pools_parallel(geometries, config: TrainConfig, seed: int, source_ids: Sequence[dict] | None = None,
                         cache_dir=None, workers: int | None = None,
                         progress: Callable[[str], None] | None = None) -> list[Pools]:
    """Each geometry's pools (build_pools with the same seed), one worker thread per core: the ground truth is
    libigl and numpy, which release the GIL for most of their time. With ``cache_dir`` and ``source_ids``
    (checkpoints.source_identity), pools are cached there under a hash of the source, the config and the seed,
    checksummed; a damaged cache file is rebuilt."""
    say = progress or (lambda s: None)
    cache = pathlib.Path(cache_dir) if cache_dir is not None and source_ids is not None else None

    def one(i):
        path = _pool_cache_path(cache, source_ids[i], config, seed) if cache is not None else None
        if path is not None:
            cached = _load_cached_pools(path)
            if cached is not None:
                say(f"shape {i}: cached pools {path.name}")
                return cached
        pools = build_pools(geometries[i], config, seed)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            atomic.save_npz(path, inputs.with_checksum(pools._asdict()))
        say(f"shape {i}: pools built")
        return pools

    n = len(geometries)
    workers = max(1, min(n, workers or _usable_cores()))
    if workers == 1:
        return [one(i) for i in range(n)]
    with concurrent.futures.ThreadPoolExecutor(workers) as ex:
        return list(ex.map(one, range(n)))


def train_shapes(
    geometries: Sequence,
    config: TrainConfig,
    seed: int = 0,
    checkpoint_path=None,
    resume: bool = True,
    show_progress: bool = True,
    pools: Sequence[Pools] | None = None,
    stop_after: int | None = None,
    logs: list[list[dict]] | None = None,
    time_budget_s: float | None = None,
    run: dict | None = None,
    log_dirs: Sequence | None = None,
    on_checkpoint: Callable[[int], None] | None = None,
    mesh: Mesh | None = None,
    batching: str = "auto",
) -> list[TrainResult]:
    """Train the K geometries together (one vmapped step, the shape axis sharded over ``mesh``, default all
    devices); one TrainResult per geometry, in order.

    The arguments are `train`'s, for the group: ``checkpoint_path`` holds the group's stacked state and
    ``run`` its record (group_run_record; a checkpoint of another group is refused); ``logs`` one log per
    shape, resumed and extended in place; ``log_dirs`` where each shape's train_log.csv is written with every
    checkpoint. The budget and ``stop_after`` stop every shape at the same step. ``batching`` is how each
    device runs its shapes (`dmf.model.training.steps`: "vmap", "map" or "auto", the default)."""
    k = len(geometries)
    if k == 0:
        raise DmfInputError("no shapes to train")
    dims = sorted({g.dim for g in geometries})
    if len(dims) != 1:
        raise DmfInputError(f"the shapes of one group must have one dimension, got {dims}")
    dim = dims[0]
    mesh = shape_mesh() if mesh is None else mesh
    batching = steps.resolve_batching(batching, mesh)
    kp = padded_count(k, mesh)
    along = NamedSharding(mesh, PartitionSpec(SHAPE_AXIS))
    replicated = NamedSharding(mesh, PartitionSpec())

    resuming = checkpoint_path is not None and resume and pathlib.Path(checkpoint_path).exists()
    if resuming and run is not None:
        differences = group_differences(checkpoint_info(checkpoint_path)[1], run)
        if differences:
            raise DmfInputError(f"{checkpoint_path}: a checkpoint of another group: {'; '.join(differences[:3])}")
    t0 = time.perf_counter()
    if pools is None:
        pools = build_pools_parallel(geometries, config, seed)
    if len(pools) != k:
        raise DmfInputError(f"{len(pools)} pools for {k} shapes")
    pool_seconds = time.perf_counter() - t0
    jpools = jax.device_put(Pools(*_stacked(pools, kp)), along)

    key = jax.random.PRNGKey(seed)
    k_init, k_data = jax.random.split(key)
    params0 = network.init(k_init, dataclasses.replace(config.network, dim=dim))
    trainable0, constants = split_constants(params0)
    constants = jax.device_put(constants, replicated)
    total_steps = config.steps + config.lbfgs_steps
    lbfgs_key = jax.random.fold_in(k_data, 2**30)

    def lbfgs_batch_key(step):
        return jax.random.fold_in(lbfgs_key, (step - config.steps) // max(config.lbfgs_rotate, 1))

    def init_state(phase, trainable, step=0):
        if phase == "sgd":
            return steps.group_sgd_init(config, mesh, batching, trainable, constants, jpools, k_data)
        return steps.group_lbfgs_init(config, mesh, batching, trainable, constants, jpools,
                                      lbfgs_batch_key(step))

    def unpadded(tree):
        return jax.tree_util.tree_map(lambda a: np.asarray(a)[:k], tree)

    def padded(tree):
        return jax.device_put(jax.tree_util.tree_map(lambda a: np.concatenate(
            [a, np.repeat(a[-1:], kp - k, axis=0)]) if kp > k else a, tree), along)

    trainable = jax.device_put(jax.tree_util.tree_map(lambda a: np.broadcast_to(a, (kp,) + a.shape), trainable0), along)
    step = 0
    phase = "sgd" if config.steps > 0 else "lbfgs"
    state = init_state(phase, trainable)
    logs = [[] for _ in range(k)] if logs is None else logs
    if len(logs) != k:
        raise DmfInputError(f"{len(logs)} logs for {k} shapes")
    if resuming:
        # The checkpoint holds the K real shapes only, so that it resumes on any number of devices.
        template = unpadded(init_state(checkpoint_phase(checkpoint_path), trainable, config.steps))
        loaded, state, step, _, phase = load_checkpoint(checkpoint_path, template)
        loaded_trainable, _ = split_constants({**loaded, "constants": constants})
        if any(np.shape(a)[:1] != (k,) for a in jax.tree_util.tree_leaves(loaded_trainable)):
            raise DmfInputError(f"{checkpoint_path}: checkpoint does not match this group's shapes")
        trainable, state = padded(loaded_trainable), padded(state)

    def log_rows(step, state, seconds):
        value, terms = jax.device_get(state_loss_and_terms(state))
        rows = []
        for i in range(k):
            row = {"step": step, "loss": float(np.asarray(value)[i]) if value is not None else np.nan}
            row.update({name: float(np.asarray(v)[i]) for name, v in terms.items()})
            row["seconds"] = round(seconds, 3)
            rows.append(row)
        return rows

    def save(trainable, state, step, phase, logs):
        # The logs first, as `train` does: a run killed between the writes has logged past its checkpoint,
        # which the resumed run trims.
        for d, log in zip(log_dirs or (), logs):
            pathlib.Path(d).mkdir(parents=True, exist_ok=True)
            write_log(pathlib.Path(d) / LOG, log)
        stacked_params = {**unpadded(trainable), "constants": constants}
        save_checkpoint(checkpoint_path, stacked_params, unpadded(state), step, np.asarray(k_data), phase, run)

    def sgd_update(tr, st, step):
        return steps.group_sgd_update(config, mesh, batching, tr, st, constants, jpools, k_data,
                                      jnp.asarray(step, jnp.int32))

    def lbfgs_update(tr, st, step):
        return steps.group_lbfgs_update(config, mesh, batching, tr, st, constants, jpools, lbfgs_batch_key(step))

    program = LoopProgram(init_state=init_state, sgd_update=sgd_update, lbfgs_update=lbfgs_update,
                          log_rows=log_rows, save=save if checkpoint_path is not None else None)
    trainable, state, step, steps_done = run_loop(program, config, trainable, state, step, phase, logs, t0,
                                                  total_steps, stop_after, time_budget_s, show_progress, on_checkpoint)
    seconds = time.perf_counter() - t0
    host, host_constants = unpadded(trainable), jax.device_get(constants)
    return [TrainResult(jax.tree_util.tree_map(jnp.asarray, {**jax.tree_util.tree_map(lambda a: a[i], host),
                                                              "constants": host_constants}),
                        logs[i], seconds, pool_seconds, steps_done) for i in range(k)]
