"""Training of the deep medial field with jaxopt: presets, fixed sample pools, jitted steps, checkpoints.

Data. All ground truth is computed once, at the numpy edge, into fixed pools (``build_pools``): surface
points with normals; volume points (surface + Gaussian noise at a few scales, plus uniform box points)
with their exact Φ; medial points with the exact medial field (capped). Each step indexes the pools with
``fold_in(key, step)``, so the data order is a pure function of (seed, step) — which is what makes a
killed-and-resumed run bitwise equal to an uninterrupted one.

Solvers (jaxopt only). The main phase uses a stochastic jaxopt solver (ArmijoSGD by default); an optional
final phase runs jaxopt.LBFGS on one fixed large batch. Checkpoints (``checkpoint.npz``, written atomically,
loaded with allow_pickle=False) hold the params, the solver state's leaves, the step and the key.
"""
from __future__ import annotations

import csv
import dataclasses
import io
import pathlib
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from dmf import atomic, losses, network, samplers
from dmf.errors import DmfInputError
from dmf.losses import LossWeights
from dmf.network import NetworkConfig


# ---- configuration and presets -----------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class TrainConfig:
    network: NetworkConfig
    weights: LossWeights
    steps: int = 1000  # main-phase steps
    lbfgs_steps: int = 0  # final jaxopt.LBFGS iterations on one fixed batch
    solver: str = "armijo"  # armijo | polyak | gd
    learning_rate: float = 1e-2  # max_stepsize (armijo, polyak) or stepsize (gd)
    momentum: float = 0.9
    surface_batch: int = 2048
    volume_batch: int = 2048
    medial_batch: int = 1024
    curvature_batch: int = 0  # 0: the curvature term is skipped
    lbfgs_batch_scale: int = 4  # the LBFGS batch is this many times the step batch
    lbfgs_rotate: int = 100  # LBFGS iterations per fixed batch; then a new batch and a fresh LBFGS state
    pool_surface: int = 200_000
    pool_volume: int = 200_000
    pool_medial: int = 50_000
    noise_sigmas: tuple[float, ...] = (0.5,)  # volume samples: surface + N(0, σ²), σ cycling over these
    uniform_fraction: float = 0.0  # share of the volume pool drawn uniformly in the padded box
    medial_sigmas: tuple[float, ...] = (0.02, 0.1)
    medial_uniform_fraction: float = 0.2
    box_pad: float = 0.1
    # Exterior M targets above this are trained as this value (None: the network's exterior cap). The
    # unbounded spokes sit at the cap, and a smaller jump between finite and capped targets costs the
    # network less smoothing error on the finite side (bunny_20k measurements in BUILD_NOTES).
    outer_target_clip: float | None = None
    checkpoint_every: int = 200
    log_every: int = 10
    time_budget_s: float | None = None  # wall seconds for the loop (pools and compile included); None: no limit

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["network"] = self.network.as_dict()
        d["weights"] = self.weights.as_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrainConfig":
        d = dict(d)
        d["network"] = NetworkConfig.from_dict(d["network"])
        d["weights"] = LossWeights.from_dict(d["weights"])
        for k in ("noise_sigmas", "medial_sigmas"):
            d[k] = tuple(d[k])
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


def preset(name: str, dim: int = 3) -> TrainConfig:
    """The named preset for a d-dimensional source.

    quick: a tiny net for tests and demos (a few thousand params).
    default: the CPU quality preset — exact volume-SDF supervision and direct M supervision from the exact
      medial field, pools precomputed once, ArmijoSGD with momentum then LBFGS.
    paper: the release's architecture and loss weights (self-supervised medial terms, no M supervision).
    """
    if name == "quick":
        return TrainConfig(
            network=NetworkConfig(dim=dim, fourier_features=8, fourier_sigma=2.0, fourier_amplitude=1.0,
                                  width=32, depth=2, head_width=16, head_depth=1),
            weights=LossWeights(volume_sdf=1000.0, medial_inner=100.0, medial_outer=10.0,
                                inscription=50.0, curvature=0.0),
            # ArmijoSGD: PolyakSGD compiles in a third of the time but diverged on a sphere (seed 3, loss 55 → 276
            # in 200 steps, near-surface SDF error 0.24), ArmijoSGD reached 0.027 there.
            solver="armijo", learning_rate=1e-2,
            steps=100, surface_batch=256, volume_batch=256, medial_batch=128,
            pool_surface=4096, pool_volume=4096, pool_medial=1024,
            noise_sigmas=(0.01, 0.05), uniform_fraction=0.2, outer_target_clip=1.0, checkpoint_every=25,
        )
    if name == "default":
        # Exact-geometry supervision (volume SDF from the exact SDF, M from the exact medial field), pools
        # precomputed once, and jaxopt.LBFGS on fixed batches that rotate every 50 iterations: per
        # iteration and per second it beat ArmijoSGD by ~3x in volume-SDF error on bunny_20k (BUILD_NOTES).
        # M⁺ is supervised in log space with its targets clipped at 1, and the SDF batches are half the
        # medial one: of the variants measured on bunny_20k in 240 s (BUILD_NOTES), this gave the lowest
        # SDF and exterior errors. The wall-time budget keeps the command under 10 minutes; lbfgs_steps
        # is only a ceiling.
        return TrainConfig(
            network=NetworkConfig(dim=dim, fourier_features=32, fourier_sigma=2.0, fourier_amplitude=1.0,
                                  width=128, depth=4, head_width=64, head_depth=1),
            weights=LossWeights(zero_set_sdf=10000.0, zero_set_gradient=10.0, volume_sdf=3000.0,
                                eikonal=1.0, gradient_head=1.0, surface_regulariser=0.0, curvature=0.0,
                                maximality=100.0, inscription=0.0, orthogonality=0.0,
                                medial_inner=1000.0, medial_outer=100.0, outer_relative_scale=0.3),
            steps=0, lbfgs_steps=8000, lbfgs_batch_scale=2, lbfgs_rotate=50,
            surface_batch=1024, volume_batch=1024, medial_batch=2048,
            pool_surface=200_000, pool_volume=200_000, pool_medial=40_000,
            noise_sigmas=(0.005, 0.02, 0.08), uniform_fraction=0.2, outer_target_clip=1.0,
            checkpoint_every=100, time_budget_s=560.0,
        )
    if name == "paper":
        return TrainConfig(
            network=NetworkConfig(dim=dim),
            weights=LossWeights(),
            steps=2000, solver="armijo", learning_rate=1e-2, momentum=0.9,
            surface_batch=8192, volume_batch=8192, medial_batch=8192, curvature_batch=2048,
            pool_surface=1_000_000, pool_volume=1, pool_medial=1,
            noise_sigmas=(0.5,), uniform_fraction=0.0, checkpoint_every=250,
        )
    raise DmfInputError(f"unknown preset {name!r} (expected quick, default or paper)")


PRESETS = ("quick", "default", "paper")


# ---- pools ---------------------------------------------------------------------------------------------

def _noisy(surface: np.ndarray, n: int, sigmas, rng) -> np.ndarray:
    base = surface[rng.integers(0, surface.shape[0], n)]
    sig = np.asarray(sigmas, np.float64)[np.arange(n) % len(sigmas)]
    return base + sig[:, None] * rng.standard_normal(base.shape)


def _mixed_points(geometry, surface, n, sigmas, uniform_fraction, pad, rng):
    n_uniform = int(round(n * uniform_fraction))
    lo, hi = geometry.bounds(pad)
    uniform = rng.uniform(lo, hi, (n_uniform, geometry.dim))
    return np.concatenate([_noisy(surface, n - n_uniform, sigmas, rng), uniform])


def needs_exact_sdf(config: TrainConfig) -> bool:
    return bool(config.weights.volume_sdf)


def needs_exact_medial(config: TrainConfig) -> bool:
    return bool(config.weights.medial_inner or config.weights.medial_outer)


def build_pools(geometry, config: TrainConfig, seed: int, progress: Callable[[str], None] | None = None) -> dict[str, np.ndarray]:
    """Fixed pools of samples and exact ground truth (float32), computed once with the exact geometry."""
    say = progress or (lambda s: None)
    rng = np.random.default_rng(seed)
    cap = config.network.exterior_cap
    say("surface samples")
    surface, normals = geometry.sample_surface(config.pool_surface, seed)
    pools: dict[str, np.ndarray] = {"surface": surface, "normals": normals}
    volume = _mixed_points(geometry, surface, config.pool_volume, config.noise_sigmas, config.uniform_fraction,
                           config.box_pad, rng)
    pools["volume"] = volume
    if needs_exact_sdf(config):
        say("exact SDF of the volume pool")
        pools["volume_sdf"] = geometry.signed_distance(volume)
    else:
        pools["volume_sdf"] = np.zeros(volume.shape[0])
    medial_pts = _mixed_points(geometry, surface, config.pool_medial, config.medial_sigmas,
                               config.medial_uniform_fraction, config.box_pad, rng)
    if needs_exact_medial(config):
        say("exact medial field of the medial pool")
        m, inside = geometry.medial_field(medial_pts, cap=np.inf)
        valid = np.isfinite(m) & (m < cap)
        target = np.where(valid, m, cap)
        if config.outer_target_clip is not None:
            target = np.where(inside, target, np.minimum(target, config.outer_target_clip))
        pools["medial_target"] = target
        pools["medial_inside"] = np.asarray(inside, bool)
        pools["medial_valid"] = valid
    else:
        pools["medial_target"] = np.zeros(medial_pts.shape[0])
        pools["medial_inside"] = np.zeros(medial_pts.shape[0], bool)
        pools["medial_valid"] = np.zeros(medial_pts.shape[0], bool)
    pools["medial"] = medial_pts
    return {k: (v.astype(np.float32) if v.dtype.kind == "f" else v) for k, v in pools.items()}


def sample_batch(pools: dict[str, jax.Array], key: jax.Array, config: TrainConfig, scale: int = 1) -> dict[str, jax.Array]:
    """A fixed-shape batch drawn from the pools with the key (jittable)."""
    k_s, k_v, k_m, k_c = jax.random.split(key, 4)
    i_s = samplers.pool_indices(k_s, pools["surface"].shape[0], config.surface_batch * scale)
    i_v = samplers.pool_indices(k_v, pools["volume"].shape[0], config.volume_batch * scale)
    i_m = samplers.pool_indices(k_m, pools["medial"].shape[0], max(config.medial_batch * scale, 1))
    batch = {
        "surface": pools["surface"][i_s],
        "normals": pools["normals"][i_s],
        "volume": pools["volume"][i_v],
        "volume_sdf": pools["volume_sdf"][i_v],
        "medial": pools["medial"][i_m],
        "medial_target": pools["medial_target"][i_m],
        "medial_inside": pools["medial_inside"][i_m],
        "medial_valid": pools["medial_valid"][i_m],
    }
    if not needs_exact_sdf(config):
        # The release's volume samples: fresh Gaussian noise around the surface batch at every step.
        sigma = config.noise_sigmas[0]
        batch["volume"] = samplers.perturb(k_v, pools["surface"][i_v], sigma)
    if not needs_exact_medial(config):
        batch["medial"] = batch["volume"][: batch["medial"].shape[0]]
    if config.curvature_batch:
        batch["curvature"] = batch["volume"][: config.curvature_batch * scale]
    return batch


# ---- solvers -------------------------------------------------------------------------------------------

def _split_constants(params):
    trainable = {k: v for k, v in params.items() if k != "constants"}
    return trainable, params["constants"]


def make_objective(config: TrainConfig, pools, constants, scale: int = 1):
    """fun(trainable, key, progress) -> (total, terms): the objective a jaxopt solver minimises."""
    def fun(trainable, key, progress):
        params = {**trainable, "constants": constants}
        batch = sample_batch(pools, key, config, scale)
        return losses.total_loss(params, batch, config.weights, progress)
    return fun


def make_solver(config: TrainConfig, fun):
    import jaxopt

    if config.solver == "armijo":
        return jaxopt.ArmijoSGD(fun=fun, has_aux=True, momentum=config.momentum,
                                max_stepsize=config.learning_rate, maxls=30)
    if config.solver == "polyak":
        return jaxopt.PolyakSGD(fun=fun, has_aux=True, momentum=config.momentum,
                                max_stepsize=config.learning_rate)
    if config.solver == "gd":
        return jaxopt.GradientDescent(fun=fun, has_aux=True, stepsize=config.learning_rate,
                                      acceleration=False)
    raise DmfInputError(f"unknown solver {config.solver!r} (expected armijo, polyak or gd)")


def make_lbfgs(fun):
    import jaxopt

    return jaxopt.LBFGS(fun=fun, has_aux=True, history_size=20, linesearch="zoom", maxls=20)


# ---- checkpoints ----------------------------------------------------------------------------------------

from dmf.model_io import _flatten as flatten_params, _unflatten as unflatten_params  # noqa: E402


def save_checkpoint(path, params, state, step: int, key_data: np.ndarray, phase: str) -> None:
    arrays = {f"params/{k}": v for k, v in flatten_params(params).items()}
    for i, leaf in enumerate(jax.tree_util.tree_leaves(state)):
        arrays[f"state/{i:04d}"] = np.asarray(leaf)
    arrays["step"] = np.asarray(step, np.int64)
    arrays["key"] = np.asarray(key_data)
    arrays["phase"] = np.asarray(phase)
    atomic.save_npz(path, arrays)


def load_checkpoint(path, state_template):
    """(params, state, step, key_data, phase) from a checkpoint; the state's structure comes from the template."""
    data = atomic.load_npz(path)
    params = unflatten_params({k[len("params/"):]: v for k, v in data.items() if k.startswith("params/")})
    leaves = [data[k] for k in sorted(k for k in data if k.startswith("state/"))]
    template_leaves, treedef = jax.tree_util.tree_flatten(state_template)
    if len(leaves) != len(template_leaves):
        raise DmfInputError(f"{path}: checkpoint does not match this configuration's solver state")
    state = jax.tree_util.tree_unflatten(
        treedef, [jnp.asarray(a, dtype=t.dtype) for a, t in zip(leaves, template_leaves)]
    )
    return params, state, int(data["step"]), data["key"], str(data["phase"])


# ---- the loop ---------------------------------------------------------------------------------------------

@dataclasses.dataclass
class TrainResult:
    params: dict
    log: list[dict]
    seconds: float
    pool_seconds: float
    steps_done: int = 0


def _state_terms(state):
    aux = getattr(state, "aux", None)
    return aux if isinstance(aux, dict) else {}


def train(
    geometry,
    config: TrainConfig,
    seed: int = 0,
    checkpoint_path=None,
    resume: bool = True,
    show_progress: bool = True,
    pools: dict | None = None,
    stop_after: int | None = None,
    log: list[dict] | None = None,
    time_budget_s: float | None = None,
) -> TrainResult:
    """Train a medial field on the geometry. Resumes from ``checkpoint_path`` if it exists and ``resume``.

    ``stop_after`` ends the run early after that global step (a checkpoint is written there).
    ``time_budget_s`` (default: the config's) ends the run once this call has run that long; the result
    is then not a function of the seed alone, so the resume test uses a preset without one."""
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    if pools is None:
        pools = build_pools(geometry, config, seed)
    pool_seconds = time.perf_counter() - t0
    jpools = {k: jnp.asarray(v) for k, v in pools.items()}

    key = jax.random.PRNGKey(seed)
    k_init, k_data = jax.random.split(key)
    params0 = network.init(k_init, dataclasses.replace(config.network, dim=geometry.dim))
    trainable, constants = _split_constants(params0)
    total_steps = config.steps + config.lbfgs_steps

    fun = make_objective(config, jpools, constants)
    solver = make_solver(config, fun)
    lbfgs_key = jax.random.fold_in(k_data, 2**30)

    def lbfgs_batch_key(step):
        # One fixed batch per block of lbfgs_rotate iterations: LBFGS needs a deterministic objective.
        return jax.random.fold_in(lbfgs_key, (step - config.steps) // max(config.lbfgs_rotate, 1))
    lbfgs = make_lbfgs(make_objective(config, jpools, constants, scale=config.lbfgs_batch_scale)) if config.lbfgs_steps else None

    def progress_of(step):
        return jnp.asarray(step, jnp.float32) / jnp.float32(max(total_steps, 1))

    @jax.jit
    def sgd_update(trainable, state, step):
        return solver.update(trainable, state, jax.random.fold_in(k_data, step), progress_of(step))

    @jax.jit
    def lbfgs_update(trainable, state, batch_key):
        return lbfgs.update(trainable, state, batch_key, jnp.float32(1.0))

    lbfgs_init = jax.jit(lambda trainable, batch_key: lbfgs.init_state(trainable, batch_key, jnp.float32(1.0))) if lbfgs else None

    def init_state(phase, trainable, step=0):
        if phase == "sgd":
            return solver.init_state(trainable, jax.random.fold_in(k_data, 0), progress_of(0))
        return lbfgs_init(trainable, lbfgs_batch_key(step))

    step = 0
    phase = "sgd" if config.steps > 0 else "lbfgs"
    state = init_state(phase, trainable)
    log = [] if log is None else log
    if checkpoint_path is not None and resume and pathlib.Path(checkpoint_path).exists():
        ck_phase = str(atomic.load_npz(checkpoint_path)["phase"])
        template = init_state(ck_phase, trainable, config.steps)
        loaded, state, step, _, phase = load_checkpoint(checkpoint_path, template)
        trainable, _ = _split_constants({**loaded, "constants": constants})
        log[:] = [row for row in log if row["step"] <= step]

    end = total_steps if stop_after is None else min(total_steps, stop_after)
    bar = tqdm(total=total_steps, initial=step, disable=not show_progress, desc="train", unit="step",
               dynamic_ncols=True, file=None)
    t_loop = time.perf_counter()
    steps_done = 0
    last_saved = step
    budget = config.time_budget_s if time_budget_s is None else time_budget_s
    elapsed_before = log[-1]["seconds"] if log else 0.0
    try:
        while step < end:
            if budget is not None and time.perf_counter() - t0 > budget:
                end = step
                break  # out of time (the last state is checkpointed below)
            if phase == "sgd" and step >= config.steps:
                phase = "lbfgs"
                state = init_state(phase, trainable, step)
            elif phase == "lbfgs" and step > config.steps and (step - config.steps) % max(config.lbfgs_rotate, 1) == 0:
                state = init_state(phase, trainable, step)
            if phase == "sgd":
                trainable, state = sgd_update(trainable, state, jnp.asarray(step, jnp.int32))
            else:
                trainable, state = lbfgs_update(trainable, state, lbfgs_batch_key(step))
            step += 1
            steps_done += 1
            bar.update(1)
            if step % config.log_every == 0 or step == end:
                terms = {k: float(v) for k, v in _state_terms(state).items()}
                value = float(state.value) if hasattr(state, "value") else float("nan")
                row = {"step": step, "loss": value, **terms,
                       "seconds": round(elapsed_before + time.perf_counter() - t_loop, 3)}
                log.append(row)
                bar.set_postfix({k: f"{v:.2e}" for k, v in list(terms.items())[:4]}, refresh=False)
                if not np.isfinite(value):
                    raise FloatingPointError(f"loss became {value} at step {step}")
            if checkpoint_path is not None and (step % config.checkpoint_every == 0 or step == end):
                save_checkpoint(checkpoint_path, {**trainable, "constants": constants}, state, step,
                                np.asarray(k_data), phase)
                last_saved = step
                write_log(pathlib.Path(checkpoint_path).parent / "train_log.csv", log)
        if steps_done and (not log or log[-1]["step"] != step):
            terms = {k: float(v) for k, v in _state_terms(state).items()}
            log.append({"step": step, "loss": float(getattr(state, "value", np.nan)), **terms,
                        "seconds": round(elapsed_before + time.perf_counter() - t_loop, 3)})
        if steps_done and checkpoint_path is not None and last_saved != step:
            save_checkpoint(checkpoint_path, {**trainable, "constants": constants}, state, step, np.asarray(k_data), phase)
            write_log(pathlib.Path(checkpoint_path).parent / "train_log.csv", log)
    finally:
        bar.close()
    return TrainResult({**trainable, "constants": constants}, log, time.perf_counter() - t0, pool_seconds, steps_done)


LOG_COLUMNS = ("step", "loss") + losses.TERMS + ("seconds",)


def write_log(path, log: list[dict]) -> None:
    cols = [c for c in LOG_COLUMNS if any(c in row for row in log)] if log else ["step", "loss", "seconds"]
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore")
    writer.writeheader()
    for row in log:
        writer.writerow(row)
    atomic.save_text(path, buf.getvalue())


def read_log(path) -> list[dict]:
    p = pathlib.Path(path)
    if not p.exists():
        return []
    with open(p, newline="") as f:
        rows = list(csv.DictReader(f))
    out = []
    for r in rows:
        row = {k: float(v) for k, v in r.items() if v not in ("", None)}
        row["step"] = int(row["step"])
        out.append(row)
    return out
