"""Physics proxies from a medial field: furthest sphere sampling (paper eq. 12, docs/algorithms.md §4).

    centers, radii = medial_spheres(field, params, interior_points)             # one evaluation per point
    keep = furthest_sphere_sampling(interior_points, radii, k)                   # greedy, eq. 12
    phi = union_of_spheres_sdf(centers[keep], radii[keep], query_points)

Everything here is dimension-generic (points (N, d), d = 2 or 3; a sphere costs d + 1 floats). The JAX
parts (sphere mapping, selection, the proxy distances) are pure and jitted; the numpy edge builds the
baselines (voxel grid, convex hull, oriented box) and the metrics against exact distances.

Eq. 12 measures the separation between the *sample points* x_n (each carries its medial sphere's radius
r_n), not between the sphere centres: many points on one spoke share a centre, and the centres crowd
onto the branches of a faceted mesh's medial axis that run into every convex corner with r → 0, which
the separation ‖c_n − c_m‖/(r_n + r_m) then favours (measured on bunny_20k and armadillo_20k, exact and learned M, K = 16–256:
the points' separation gave 2–21 % lower MAE in 11 of 12 cases; BUILD_NOTES). ``separation="centers"`` is kept for shapes
whose spheres all have one radius (a capsule), where the points' separation spends picks on points across
the axis from each other, which map to one sphere. Its first pick is undefined (the min over an empty
set); we start from the largest sphere, the one a physics engine would miss most, and break every tie by
the lowest index (jnp.argmax).
"""
from __future__ import annotations

import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import trimesh
from jax import lax

from dmf.chunking import map_chunked
from dmf.errors import DmfInputError
from dmf.fields import field_from_network, unit
from dmf.model import network
from dmf.model.samplers import emcee_inside_uniform
from dmf.model.training.solvers import jaxopt  # the one import that filters jaxopt's "unmaintained" warning

# ε of eq. 12, in normalised units (largest extent 1). A tiny ε only keeps the separation finite, and
# then the many small spheres of thin parts win every pick; an ε comparable to the large radii turns the
# selection towards even coverage with a mild preference for small spheres. With the exact medial field,
# N = 8192, K = 16/64/256 (BUILD_NOTES.md): ε = 1e-3 gives 3.09/1.41/0.18% MAE on spot, 4.93/1.27/0.52
# on armadillo, 3.57/1.59/0.63 on bunny; ε = 0.3 gives 2.29/1.22/0.45 (armadillo), 2.76/1.01/0.42 (bunny).
SEPARATION_EPSILON = 0.3
# What eq. 12's x_n are: the sample points or their spheres' centres (module docstring; BUILD_NOTES).
SEPARATIONS = ("points", "centers")
SEPARATION = "points"
# Proxy-error points are uniform in the shape's bounding box padded by this fraction of its largest extent.
BOX_PAD = 0.1
# Spheres shrunk below this radius (normalised units) by the inside constraint are dropped as candidates.
MIN_RADIUS = 1e-4
QUERY_CHUNK = 4096


class Spheres(NamedTuple):
    centers: np.ndarray  # (K, d)
    radii: np.ndarray  # (K,)

    @property
    def floats(self) -> int:
        return int(self.centers.size + self.radii.size)


# ---- medial spheres and their selection (JAX) -----------------------------------------------------------

def medial_spheres(field, params, points: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Each point's medial sphere: centre proj_M(x) = x + sign(Φ)(M − |Φ|)·∇Φ/‖∇Φ‖ (eq. 5) and radius M.

    ``field`` is a `dmf.fields.Field` with a medial function. The direction is the autodiff ∇Φ, not the
    field's g: a network's gradient head is a tracing aid and may be off by tens of degrees where the
    eikonal/gradient-head terms are not yet small, which throws the centre off the axis by (M − |Φ|)·sin θ.
    M below |Φ| (a learned field violating maximality) is raised to |Φ|: x's own distance ball is empty."""
    field.require("medial")
    phi, grad = field.sdf_and_grad(params, points)
    _, _, m = field.medial(params, points)
    m = jnp.maximum(m, jnp.abs(phi))
    centers = points + (jnp.sign(phi) * (m - jnp.abs(phi)))[..., None] * unit(grad)
    return centers, m


@functools.partial(jax.jit, static_argnames=("k",))
def furthest_sphere_sampling(points: jax.Array, radii: jax.Array, k: int,
                             epsilon: float = SEPARATION_EPSILON, valid: jax.Array | None = None) -> jax.Array:
    """Indices of k spheres picked greedily by eq. 12: x* = argmax_n min_m ‖x_n − x_m‖/(r_n + r_m + ε),
    with x_n the sample points and r_n = M(x_n) their medial radii.

    The first pick is the largest radius. ``valid`` (bool (N,)) excludes candidates; at least k must be
    valid. O(N·k) work in a fori_loop that carries each candidate's running minimum."""
    n = points.shape[0]
    valid = jnp.ones((n,), bool) if valid is None else valid
    eps = jnp.asarray(epsilon, radii.dtype)

    def separation(j):
        d = jnp.sqrt(jnp.sum((points - points[j][None, :]) ** 2, axis=-1))
        return d / (radii + radii[j] + eps)

    first = jnp.argmax(jnp.where(valid, radii, -jnp.inf))
    # Invalid candidates score -inf so that they are never picked; chosen ones fall to 0 through their own term.
    score = jnp.where(valid, separation(first), -jnp.inf)
    chosen = jnp.zeros((k,), jnp.int32).at[0].set(first.astype(jnp.int32))

    def body(i, carry):
        chosen, score = carry
        j = jnp.argmax(score)
        return chosen.at[i].set(j.astype(jnp.int32)), jnp.minimum(score, separation(j))

    chosen, _ = lax.fori_loop(1, k, body, (chosen, score))
    return chosen


def random_sphere_selection(key: jax.Array, n: int, k: int, valid=None) -> jax.Array:
    """Baseline (a): k distinct candidates uniformly at random, without furthest sampling."""
    p = None if valid is None else jnp.asarray(valid, jnp.float32) / jnp.sum(jnp.asarray(valid, jnp.float32))
    return jax.random.choice(key, n, (k,), replace=False, p=p)


def shrink_inside(radii, sdf_at_centers) -> tuple[np.ndarray, np.ndarray]:
    """Radii shrunk so that every sphere lies inside the solid, r ≤ −Φ(c), and the mask of usable ones.

    With the exact Φ of the mesh this is a guarantee; with the learned Φ it is only as good as Φ."""
    r = np.minimum(np.asarray(radii, np.float64), -np.asarray(sdf_at_centers, np.float64))
    return np.maximum(r, 0.0), r > MIN_RADIUS


# ---- proxy distances (JAX) ----------------------------------------------------------------------------

def _chunked(fn, x: np.ndarray, chunk: int = QUERY_CHUNK) -> np.ndarray:
    """fn over fixed-size chunks of x (one compile), back to numpy float64."""
    return map_chunked(fn, x, chunk).astype(np.float64)


@jax.jit
def _union_sdf(centers, radii, x):
    d = jnp.sqrt(jnp.maximum(jnp.sum((x[:, None, :] - centers[None, :, :]) ** 2, axis=-1), 1e-30))
    return jnp.min(d - radii[None, :], axis=1)


def union_of_spheres_sdf(centers, radii, points) -> np.ndarray:
    """Φ_proxy = min_k (‖x − c_k‖ − r_k): exact outside the union; inside it is the depth in the deepest
    single sphere, a lower bound of the union's true depth."""
    c = jnp.asarray(centers, jnp.float32)
    r = jnp.asarray(radii, jnp.float32)
    return _chunked(lambda x: _union_sdf(c, r, x), points)


def _box_distance(x, lo, hi):
    """Unsigned distance from x (P, d) to each box [lo_j, hi_j] (B, d); 0 inside."""
    q = jnp.maximum(jnp.maximum(lo[None] - x[:, None], x[:, None] - hi[None]), 0.0)
    return jnp.sqrt(jnp.sum(q * q, axis=-1))


@jax.jit
def _voxel_sdf(occ_lo, occ_hi, empty_lo, empty_hi, grid_lo, grid_hi, x):
    outside = jnp.min(_box_distance(x, occ_lo, occ_hi), axis=1)
    # The complement of the occupied union is the empty cells plus everything outside the grid.
    to_exterior = jnp.min(jnp.minimum(x - grid_lo[None], grid_hi[None] - x), axis=1)
    to_empty = jnp.min(_box_distance(x, empty_lo, empty_hi), axis=1, initial=jnp.inf)
    depth = jnp.minimum(to_empty, jnp.maximum(to_exterior, 0.0))
    return jnp.where(outside > 0, outside, -depth)


class VoxelGrid(NamedTuple):
    occupied: np.ndarray  # bool (n,)*d
    lo: np.ndarray
    hi: np.ndarray

    @property
    def floats(self) -> int:
        return int(self.occupied.size)  # one float per cell (a bit-packed grid would hold 32 cells per float)


def voxel_grid(inside_fn: Callable[[np.ndarray], np.ndarray], lo, hi, cells: int) -> VoxelGrid:
    """Baseline (c): an occupancy grid of `cells` per axis over the shape's bounds, by the inside test at cell centres."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    d = lo.shape[0]
    axes = [lo[i] + (np.arange(cells) + 0.5) * (hi[i] - lo[i]) / cells for i in range(d)]
    centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, d)
    return VoxelGrid(np.asarray(inside_fn(centres), bool).reshape((cells,) * d), lo, hi)


def voxel_sdf(grid: VoxelGrid, points) -> np.ndarray:
    """The exact signed distance to the union of occupied cells (both outside and inside)."""
    n, d = grid.occupied.shape[0], grid.occupied.ndim
    size = (grid.hi - grid.lo) / n
    idx = np.stack(np.meshgrid(*[np.arange(n)] * d, indexing="ij"), axis=-1).reshape(-1, d)
    cell_lo = grid.lo + idx * size
    occ = grid.occupied.reshape(-1)
    if not occ.any():
        raise DmfInputError("the voxel grid has no occupied cell; use more cells")
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    args = (f32(cell_lo[occ]), f32(cell_lo[occ] + size), f32(cell_lo[~occ]), f32(cell_lo[~occ] + size),
            f32(grid.lo), f32(grid.hi))
    return _chunked(lambda x: _voxel_sdf(*args, x), points, chunk=1024)


def oriented_box(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Baseline (d): the minimum-volume oriented bounding box of 3D points (trimesh), as (centre, rotation
    rows = box axes, half extents). 10 floats with the rotation as a unit quaternion."""
    to_box, extents = trimesh.bounds.oriented_bounds(np.asarray(points, np.float64))
    rot = to_box[:3, :3]
    centre = -rot.T @ to_box[:3, 3]
    return centre, rot, np.asarray(extents, np.float64) / 2


def oriented_box_sdf(centre, rotation, half, points) -> np.ndarray:
    q = (np.asarray(points, np.float64) - centre) @ rotation.T
    d = np.abs(q) - half
    outside = np.linalg.norm(np.maximum(d, 0.0), axis=1)
    return outside + np.minimum(np.max(d, axis=1), 0.0)


# ---- fitting the picked spheres to Φ (JAX, jaxopt) ------------------------------------------------------

# Eq. 12 picks spheres that are each maximal, but nothing moves them once picked: the union leaves gaps
# between them and its surface sits inside the shape's. Fitting the K centres and radii so that the union's Φ
# matches the target Φ at fixed points (LBFGS on a smooth L1) took bunny_20k's learned-M proxies from
# 1.33 % to 0.20 % MAE and IoU 0.67 to 0.93 at 64 spheres (`python -m experiments.physics_proxies --peers`;
# README, beside Fig. 7).
FIT_ITERATIONS = 200
# δ of the smooth L1 sqrt(e² + δ²), normalised units: small against the errors fitted, large enough for LBFGS.
FIT_SMOOTHING = 1e-3
# The fit's points: this many uniform in the box (plus the interior candidates).
FIT_BOX_POINTS = 16384


def fit_points(lo, hi, interior: np.ndarray, seed: int, n: int = FIT_BOX_POINTS) -> np.ndarray:
    """Where the fit compares Φ: n uniform points of the box padded as the error's (`evaluation_points`, another
    seed) and the interior candidates, which weigh the solid where the box is mostly empty."""
    box, _ = evaluation_points(lo, hi, n, seed + 7919)
    return np.concatenate([box, np.asarray(interior, np.float64)])


@functools.partial(jax.jit, static_argnames=("iterations",))
def fit_spheres(centers: jax.Array, radii: jax.Array, points: jax.Array, target: jax.Array,
                iterations: int = FIT_ITERATIONS, smoothing: float = FIT_SMOOTHING) -> tuple[jax.Array, jax.Array]:
    """Centres and radii moved by jaxopt.LBFGS so that min_k(‖x − c_k‖ − r_k) matches ``target`` at ``points``:
    the mean of sqrt(e² + δ²), e the difference. Radii that the fit drives below 0 come back as 0."""
    delta2 = jnp.asarray(smoothing, points.dtype) ** 2

    def objective(theta):
        e = _union_sdf(theta[0], theta[1], points) - target
        return jnp.mean(jnp.sqrt(e * e + delta2))

    (c, r), _ = jaxopt.LBFGS(fun=objective, maxiter=iterations).run((centers, radii))
    return c, jnp.maximum(r, 0.0)


def fit_proxies(spheres: "Spheres", points, target, iterations: int = FIT_ITERATIONS) -> "Spheres":
    """`fit_spheres` on numpy spheres (float32 inside); iterations = 0 returns them as picked.

    A sphere the fit shrinks below `MIN_RADIUS` is dropped: it had been pushed out of every place where it was
    the nearest, so it no longer shapes the union, and a physics engine refuses a radius of 0."""
    if iterations == 0:
        return spheres
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    c, r = fit_spheres(f32(spheres.centers), f32(spheres.radii), f32(points), f32(target), iterations=iterations)
    c, r = np.asarray(c, np.float64), np.asarray(r, np.float64)
    keep = r > MIN_RADIUS
    return Spheres(c[keep], r[keep])


# ---- metrics (numpy edge) -----------------------------------------------------------------------------

def evaluation_points(lo, hi, n: int, seed: int, pad: float = BOX_PAD) -> tuple[np.ndarray, float]:
    """n uniform points in the bounds padded by `pad` of the largest extent, and the padded box's diagonal."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    margin = pad * float(np.max(hi - lo))
    lo, hi = lo - margin, hi + margin
    rng = np.random.default_rng(seed)
    return rng.uniform(lo, hi, (n, lo.shape[0])), float(np.linalg.norm(hi - lo))


def proxy_error(phi_proxy, phi_exact, diagonal: float) -> dict[str, float]:
    """% MAE = mean |Φ_proxy − Φ_exact| in % of the box diagonal, and the volume IoU of {Φ < 0}."""
    phi_proxy, phi_exact = np.asarray(phi_proxy, np.float64), np.asarray(phi_exact, np.float64)
    a, b = phi_proxy < 0, phi_exact < 0
    union = np.sum(a | b)
    return {"mae_percent": float(100.0 * np.mean(np.abs(phi_proxy - phi_exact)) / diagonal),
            "iou": float(np.sum(a & b) / union) if union else 1.0}


# ---- sampling the interior ----------------------------------------------------------------------------

# The interior sampler's box: the shape's box padded by this fraction of its largest extent.
SAMPLING_MARGIN = 0.05


def padded_box(lo, hi, margin: float = SAMPLING_MARGIN) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    pad = margin * float(np.max(hi - lo))
    return lo - pad, hi + pad


def sampling_box(recorded, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Where to sample a model's interior without its mesh: its recorded bounds (config.json), padded; a model
    that recorded none gets [−1, 1]^d, which holds every normalised shape (median-vertex centre, largest
    extent 1) but can be mostly empty around a thin or elongated one."""
    if recorded.bounds is None:
        return -np.ones(dim), np.ones(dim)
    return padded_box(*recorded.bounds)

# The walkers' start points are drawn uniformly in the box in rounds of this many, until enough test inside:
# at most START_ROUNDS rounds (16.8 M points: a solid under 4·10⁻⁶ of its box is taken for an empty field).
# The first round is the one fixed batch of before, so a shape it served samples as it did.
START_BATCH = 4096
START_ROUNDS = 4096


def interior_start_points(sdf_fn: Callable[[np.ndarray], np.ndarray], count: int, lo, hi,
                          rng: np.random.Generator) -> np.ndarray:
    """At least `count` uniform points of the box that test inside (Φ < 0), by rejection in rounds (all the
    inside points of the rounds drawn): a thin or small solid fills little of its box, and one fixed batch of
    start points can hold too few of them."""
    found, drawn = [], 0
    for _ in range(START_ROUNDS):
        batch = rng.uniform(lo, hi, (START_BATCH, lo.shape[0]))
        found.append(batch[np.asarray(sdf_fn(batch)) < 0])
        drawn += START_BATCH
        if sum(len(f) for f in found) >= count:
            return np.concatenate(found)
    inside = sum(len(f) for f in found)
    raise DmfInputError(f"only {inside} of {drawn} uniform points of the box fall inside the solid; the field may "
                        f"be empty")


def interior_points(sdf_fn: Callable[[np.ndarray], np.ndarray], n: int, lo, hi, seed: int,
                    walkers: int = 64, burn: int = 200, thin: int = 10) -> np.ndarray:
    """N points uniform inside {Φ < 0} by the emcee interior sampler (dmf.model.samplers), started from
    uniform box points that test inside (`interior_start_points`)."""
    sdf_fn = padded_to_power_of_two(sdf_fn)
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    start = interior_start_points(sdf_fn, walkers, lo, hi, np.random.default_rng(seed))
    return emcee_inside_uniform(sdf_fn, n, start, lo, hi, seed, walkers=walkers, burn=burn, thin=thin).points


def padded_to_power_of_two(fn: Callable[[np.ndarray], np.ndarray], minimum: int = 64) -> Callable[[np.ndarray], np.ndarray]:
    """fn on inputs zero-padded to a power-of-two length: emcee asks for a different number of points at
    every step, and a jitted field would otherwise compile once per length."""

    def padded(x):
        x = np.asarray(x)
        n = len(x)
        size = max(minimum, 1 << max(int(n - 1).bit_length(), 0))
        xp = np.concatenate([x, np.zeros((size - n,) + x.shape[1:], x.dtype)]) if size > n else x
        return np.asarray(fn(xp))[:n]

    return padded


# ---- pipelines ----------------------------------------------------------------------------------------

def network_functions(params) -> tuple[Callable[[np.ndarray], np.ndarray], object]:
    """(Φ as a batched numpy function, the `dmf.fields.Field`) of a trained `dmf.model.network` model, in normalised units."""
    sdf = jax.jit(network.sdf)
    return (lambda x: _chunked(lambda q: sdf(params, q), x)), field_from_network()


def learned_candidates(field, params, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Medial spheres of interior points from a field (one evaluation and one gradient per point), as numpy."""

    @jax.jit
    def step(q):
        c, r = medial_spheres(field, params, q)
        return jnp.concatenate([c, r[:, None]], axis=1)

    out = _chunked(step, points)
    return out[:, :-1], out[:, -1]


def exact_candidates(exact, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Baseline (b): the ground-truth medial spheres of interior points (`dmf.geometry.exact.ExactMesh.medial_field`)."""
    m, center, inside = exact.medial_field(np.ascontiguousarray(points, np.float64))
    ok = inside & np.isfinite(m)
    return np.where(ok[:, None], center, 0.0), np.where(ok, m, 0.0)


def select_proxies(points, centers, radii, k: int, selection: str = "furthest", seed: int = 0,
                   inside_sdf: Callable[[np.ndarray], np.ndarray] | None = None,
                   epsilon: float = SEPARATION_EPSILON, separation: str = SEPARATION) -> Spheres:
    """K spheres from the candidates (sample points, their medial centres and radii), by eq. 12
    ('furthest') or at random ('random'); with `inside_sdf`, each candidate is first shrunk to lie inside
    that field (r ≤ −Φ(c)) and the empty ones are dropped. The selection sees the shrunk radii, and eq. 12's
    x_n are the sample points (``separation="points"``) or the sphere centres (``"centers"``)."""
    points = np.asarray(points, np.float64)
    centers, radii = np.asarray(centers, np.float64), np.asarray(radii, np.float64)
    valid = radii > MIN_RADIUS
    if inside_sdf is not None:
        radii, inside = shrink_inside(radii, inside_sdf(centers))
        valid &= inside
    if int(valid.sum()) < k:
        raise DmfInputError(f"only {int(valid.sum())} usable medial spheres for {k} proxies; sample more points")
    if separation not in SEPARATIONS:
        raise DmfInputError(f"unknown separation {separation!r} (expected one of {', '.join(SEPARATIONS)})")
    if selection == "furthest":
        between = centers if separation == "centers" else points
        idx = furthest_sphere_sampling(jnp.asarray(between, jnp.float32), jnp.asarray(radii, jnp.float32), k,
                                       epsilon=epsilon, valid=jnp.asarray(valid))
    elif selection == "random":
        idx = random_sphere_selection(jax.random.PRNGKey(seed), len(radii), k, valid=jnp.asarray(valid))
    else:
        raise DmfInputError(f"unknown selection {selection!r} (expected furthest or random)")
    idx = np.asarray(idx)
    return Spheres(centers[idx], radii[idx])


# The proxies where users put them (files for MuJoCo and viewers; MJX scenes from JAX arrays): re-exported so that
# `dmf.apps.proxies` is the one entry point from candidate points to a simulated body.
from dmf.apps.proxy_export import (DENSITY, FORMATS, MassProperties, mjcf_string, spheres_mesh,  # noqa: E402
                                   union_mass_properties, urdf_string, write_proxies)
from dmf.apps.proxy_physics import drop_scene_model, import_mjx, mjx_drop_scene  # noqa: E402
