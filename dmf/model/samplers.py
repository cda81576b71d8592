"""Point samplers for training and for the proxies.

- JAX samplers that index fixed, precomputed pools with a PRNG key (inside the jitted step: no Python
  work per sample), plus Gaussian perturbation and uniform box points.
- Rejection sampling and emcee (EnsembleSampler, vectorised log-density, seeded) for densities where
  rejection wastes most draws: (a) uniform inside the solid, (b) concentrated near the medial axis.

The emcee samplers take a batched numpy field function (points (N, d) -> values (N,)); they count the
points they evaluate so that the cost per accepted sample can be compared with rejection sampling.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import emcee
import jax
import jax.numpy as jnp
import numpy as np

from dmf.errors import DmfInputError

# ---- JAX pool samplers -----------------------------------------------------------------------------

def pool_indices(key: jax.Array, pool_size: int, n: int) -> jax.Array:
    """n indices into a pool, with replacement (fixed shape, jittable)."""
    return jax.random.randint(key, (n,), 0, pool_size)


def surface_batch(key: jax.Array, points: jax.Array, normals: jax.Array, n: int) -> tuple[jax.Array, jax.Array]:
    idx = pool_indices(key, points.shape[0], n)
    return points[idx], normals[idx]


def perturb(key: jax.Array, points: jax.Array, sigma: float) -> jax.Array:
    """Surface points plus isotropic N(0, σ²) noise (the release's volume samples use σ = 0.5)."""
    return points + sigma * jax.random.normal(key, points.shape, points.dtype)


def uniform_box(key: jax.Array, n: int, lo, hi, dim: int = 3) -> jax.Array:
    lo = jnp.broadcast_to(jnp.asarray(lo, jnp.float32), (dim,))
    hi = jnp.broadcast_to(jnp.asarray(hi, jnp.float32), (dim,))
    return jax.random.uniform(key, (n, dim), jnp.float32, lo, hi)


# ---- numpy samplers for the exact field (edges) -------------------------------------------------------

class SampleResult(NamedTuple):
    points: np.ndarray  # (n, d)
    evaluations: int  # field evaluations spent, including rejected draws and burn-in


def rejection_inside(
    sdf_fn: Callable[[np.ndarray], np.ndarray], n: int, lo, hi, seed: int, batch: int = 65536, max_draws: int = 10**8
) -> SampleResult:
    """Uniform points inside {Φ < 0} ∩ box by rejection."""
    rng = np.random.default_rng(seed)
    lo = np.asarray(lo, np.float64)
    hi = np.asarray(hi, np.float64)
    kept, count, evaluations = [], 0, 0
    while count < n:
        if evaluations >= max_draws:
            raise DmfInputError(f"rejection sampling accepted {count} of {n} points in {evaluations} draws")
        x = rng.uniform(lo, hi, (batch, lo.shape[0]))
        accepted = np.flatnonzero(np.asarray(sdf_fn(x)) < 0)
        need = n - count
        if accepted.shape[0] >= need:
            # Count only the draws up to the n-th acceptance, so the cost per point is not inflated by the batch.
            evaluations += int(accepted[need - 1]) + 1
            accepted = accepted[:need]
        else:
            evaluations += batch
        kept.append(x[accepted])
        count += accepted.shape[0]
    return SampleResult(np.concatenate(kept)[:n], evaluations)


def _run_emcee(log_prob, p0: np.ndarray, n: int, seed: int, burn: int, thin: int, moves=None) -> SampleResult:
    walkers, dim = p0.shape
    sampler = emcee.EnsembleSampler(walkers, dim, log_prob, vectorize=True, moves=moves)
    sampler.random_state = np.random.RandomState(seed).get_state()  # emcee draws all its moves from this state
    steps_kept = int(np.ceil(n / walkers))
    steps = burn + steps_kept * thin
    # Starting points inside a thin solid can be nearly coplanar; the DE moves do not need them spread.
    sampler.run_mcmc(p0, steps, progress=False, skip_initial_state_check=True)
    chain = sampler.get_chain(discard=burn, thin=thin, flat=True)
    return SampleResult(chain[:n], walkers * steps)


def _moves(lo, hi):
    """Differential-evolution moves mix along thin parts far better than the stretch move; a small
    Gaussian move keeps the ensemble full-dimensional even if every walker starts on one plane."""
    step = 0.01 * float(np.max(hi - lo))
    return [
        (emcee.moves.DEMove(), 0.7),
        (emcee.moves.DESnookerMove(), 0.1),
        (emcee.moves.GaussianMove(step**2), 0.2),
    ]


def _in_box_log_prob(log_density: Callable[[np.ndarray], np.ndarray], lo, hi):
    """A vectorised emcee log-probability: −∞ outside the box; the field is evaluated only at points inside it."""

    def log_prob(x):
        inside = np.all((x >= lo) & (x <= hi), axis=-1)
        out = np.full(x.shape[0], -np.inf)
        if inside.any():
            out[inside] = log_density(x[inside])
        return out

    return log_prob


def emcee_inside_uniform(
    sdf_fn: Callable[[np.ndarray], np.ndarray],
    n: int,
    start: np.ndarray,
    lo,
    hi,
    seed: int,
    walkers: int = 64,
    burn: int = 200,
    thin: int = 10,
) -> SampleResult:
    """Uniform points inside the solid: log p = 0 where Φ < 0 (in the box), −∞ elsewhere.

    ``start`` holds at least ``walkers`` points inside (e.g. surface points moved inwards along the normal);
    the walkers start at distinct ones. A mix of differential-evolution and stretch moves mixes along thin
    parts better than the stretch move alone (see _moves)."""
    start = np.asarray(start, np.float64)
    if start.shape[0] < walkers:
        raise DmfInputError(f"emcee needs {walkers} starting points inside, got {start.shape[0]}")
    lo = np.asarray(lo, np.float64)
    hi = np.asarray(hi, np.float64)

    log_prob = _in_box_log_prob(lambda x: np.where(np.asarray(sdf_fn(x)) < 0, 0.0, -np.inf), lo, hi)

    rng = np.random.default_rng(seed)
    p0 = start[rng.choice(start.shape[0], walkers, replace=False)]
    return _run_emcee(log_prob, p0, n, seed, burn, thin, _moves(lo, hi))


def emcee_near_medial(
    field_fn: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    n: int,
    start: np.ndarray,
    lo,
    hi,
    seed: int,
    width: float = 0.02,
    walkers: int = 64,
    burn: int = 200,
    thin: int = 10,
) -> SampleResult:
    """Points concentrated near the medial axis, inside and outside: log p = −(M − |Φ|)/width.

    ``field_fn`` maps points to (Φ, M); M − |Φ| is the distance along the spoke to the medial axis, 0 on it.
    Unbounded M (exterior spokes that never meet the axis) has probability 0."""
    start = np.asarray(start, np.float64)
    lo = np.asarray(lo, np.float64)
    hi = np.asarray(hi, np.float64)

    def near_axis(x):
        phi, m = field_fn(x)
        excess = np.asarray(m) - np.abs(np.asarray(phi))
        return np.where(np.isfinite(excess), -np.maximum(excess, 0.0) / width, -np.inf)

    log_prob = _in_box_log_prob(near_axis, lo, hi)

    rng = np.random.default_rng(seed)
    p0 = start[rng.choice(start.shape[0], walkers, replace=start.shape[0] < walkers)]
    return _run_emcee(log_prob, p0, n, seed, burn, thin, _moves(lo, hi))
