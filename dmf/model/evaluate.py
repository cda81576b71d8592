"""Metrics of a trained medial field against the exact ground truth (all lengths in normalised units).

- sdf_mae_near: mean |Φ − Φ*| over points within 0.05 of the surface (surface + noise, filtered by Φ*);
  sdf_mae_uniform: the same over uniform points in the box padded by 0.1.
- medial_mae_inner: mean |M − M*| over those points inside (Φ* < 0); medial_median_outer: the median
  |M − M*| outside, where M* is finite and below the network's exterior cap. M is the network's own
  where(Φ < 0, M⁻, M⁺).
- maximality_violation: the fraction of points with M < |Φ| − 1e-3 (network's Φ and M).
- orthogonality_rms: RMS of the cosine between ∇M and ∇Φ (0 when M is constant along the spokes).
- chamfer: between the scikit-image marching-cubes mesh of Φ (contours in 2D) and the input surface:
  the mean of the two one-sided mean closest-point distances.
- Safety of the medial spheres (`medial_safety`, with the geometry): the medial tracer steps across the learned
  sphere of centre c = proj_M(x) (`network.medial_center`) and radius M, so a step is safe only where that
  sphere holds no surface. unsafe_outside: the share of the points outside (Φ* > 0) with Φ*(c) < M − τ, a
  sphere that reaches into the exact solid; unsafe_inside: the share of those inside with −Φ*(c) < M − τ, one
  that reaches out of it (a non-finite c counts as unsafe). τ = SAFETY_TOLERANCE × the geometry's largest
  extent (1e-3 in normalised units), above float32 rounding. medial_overestimate_{p95,p99,max}_{inside,outside}:
  quantiles of max(M − M*, 0) over the points of that side with a finite M*. A median can be small while a
  few per cent of the spheres overshoot, and one overshooting sphere is enough for a ray to step through the
  surface, so these are tails, not medians.
"""
from __future__ import annotations

import time

import jax
import numpy as np
import trimesh
from scipy.spatial import cKDTree
from skimage import measure

from dmf.chunking import map_chunked
from dmf.model import network

NEAR_BAND = 0.05
VIOLATION_TOLERANCE = 1e-3
# τ of the safety metrics, relative to the geometry's largest extent: well above the float32 rounding of Φ*(c)
# at a centre a few sizes away (~1e-6), well below an error a tracer would notice.
SAFETY_TOLERANCE = 1e-3
SAFETY_QUANTILES = (95, 99)
# The chamfer's marching-cubes grid per axis by dimension: a 2D contour grid costs N², a 3D one N³.
CHAMFER_RESOLUTION = {3: 128, 2: 512}


def field_values(params, x: np.ndarray) -> dict[str, np.ndarray]:
    """Φ, ∇Φ, M, ∇M and the heads at points (numpy in, numpy out)."""
    @jax.jit
    def fn(p):
        phi, grad = network.sdf_and_gradient(params, p)
        m, grad_m = network.medial_gradient(params, p)
        out = network.apply(params, p)
        return {"sdf": phi, "grad_sdf": grad, "medial": m, "grad_medial": grad_m,
                "medial_inner": out.medial_inner, "medial_outer": out.medial_outer, "grad_head": out.grad,
                "medial_center": network.medial_center_from(p, phi, grad, m)}
    return map_chunked(fn, x, 16384)


def _sdf_grid(params, lo, hi, resolution: int):
    dim = lo.shape[0]
    axes = [np.linspace(lo[k], hi[k], resolution) for k in range(dim)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, dim)
    fn = jax.jit(lambda p: network.apply(params, p).sdf)
    values = map_chunked(fn, grid, 65536).reshape((resolution,) * dim)
    spacing = (hi - lo) / (resolution - 1)
    return values, spacing


def _chamfer(a: np.ndarray, b: np.ndarray) -> float:
    da = cKDTree(b).query(a)[0]
    db = cKDTree(a).query(b)[0]
    return float(0.5 * (da.mean() + db.mean()))


def reconstruction_chamfer(params, geometry, resolution: int, n: int, seed: int) -> float:
    """Chamfer distance between the zero set of Φ (marching cubes / contours) and the input surface."""
    lo, hi = geometry.bounds(0.05)
    values, spacing = _sdf_grid(params, np.asarray(lo), np.asarray(hi), resolution)
    if not (values.min() < 0 < values.max()):
        return float("inf")
    target, _ = geometry.sample_surface(n, seed)
    if geometry.dim == 3:
        verts, faces, _, _ = measure.marching_cubes(values, 0.0, spacing=tuple(spacing))
        verts = verts + np.asarray(lo)
        recon = trimesh.Trimesh(verts, faces, process=False)
        pts = trimesh.sample.sample_surface(recon, n, seed=seed)[0]
    else:
        contours = measure.find_contours(values, 0.0)
        pts = np.concatenate(contours) * spacing + np.asarray(lo)
    return _chamfer(np.asarray(pts), np.asarray(target))


def ground_truth(geometry, n_points: int = 20000, seed: int = 1) -> dict:
    """The evaluation points (near-surface, then uniform in the box padded by 0.1) and their exact Φ and M."""
    rng = np.random.default_rng(seed)
    dim = geometry.dim
    surface, _ = geometry.sample_surface(n_points, seed)
    near = surface + rng.uniform(-1.0, 1.0, (n_points, 1)) * NEAR_BAND * rng.standard_normal((n_points, dim)) / np.sqrt(dim)
    near_sdf = geometry.signed_distance(near)
    keep = np.abs(near_sdf) < NEAR_BAND
    near, near_sdf = near[keep], near_sdf[keep]
    lo, hi = geometry.bounds(0.1)
    uniform = rng.uniform(lo, hi, (n_points, dim))
    uniform_sdf = geometry.signed_distance(uniform)
    points = np.concatenate([near, uniform])
    t_gt = time.perf_counter()
    m_true, _ = geometry.medial_field(points, cap=np.inf)
    return {"points": points, "sdf": np.concatenate([near_sdf, uniform_sdf]), "medial": m_true,
            "n_near": np.asarray(near.shape[0]), "medial_s": np.asarray(time.perf_counter() - t_gt)}


def _tail(values: np.ndarray, prefix: str, side: str) -> dict:
    """p95, p99 and max of `values` (nan where there are none)."""
    quantiles = np.percentile(values, SAFETY_QUANTILES) if values.size else [np.nan] * len(SAFETY_QUANTILES)
    out = {f"{prefix}_p{q}_{side}": float(v) for q, v in zip(SAFETY_QUANTILES, quantiles)}
    out[f"{prefix}_max_{side}"] = float(values.max()) if values.size else float("nan")
    return out


def medial_safety(truth: dict, center: np.ndarray, radius: np.ndarray, geometry) -> dict:
    """The safety metrics of the module docstring for medial spheres (center, radius) at `truth`'s points.

    Any field's spheres are measured, not only a network's: `truth` is `ground_truth`'s (its exact Φ* and M* at
    the points), `geometry` gives Φ* at the centres (numpy edge)."""
    sdf_true, m_true = np.asarray(truth["sdf"], np.float64), np.asarray(truth["medial"], np.float64)
    center, radius = np.asarray(center, np.float64), np.asarray(radius, np.float64)
    lo, hi = geometry.bounds(0.0)
    tolerance = SAFETY_TOLERANCE * float(np.max(np.asarray(hi) - np.asarray(lo)))
    sdf_at_center = np.full(radius.shape, np.nan)
    finite_center = np.all(np.isfinite(center), axis=-1)
    if finite_center.any():
        sdf_at_center[finite_center] = geometry.signed_distance(center[finite_center])
    outside, inside = sdf_true > 0, sdf_true < 0
    # Written as "not safe" so that a NaN (a non-finite centre) counts as unsafe.
    unsafe = np.where(outside, ~(sdf_at_center >= radius - tolerance), ~(-sdf_at_center >= radius - tolerance))
    finite_m = np.isfinite(m_true)
    overestimate = np.maximum(radius - np.where(finite_m, m_true, 0.0), 0.0)
    return {
        "unsafe_outside": float(unsafe[outside].mean()) if outside.any() else float("nan"),
        "unsafe_inside": float(unsafe[inside].mean()) if inside.any() else float("nan"),
        **_tail(overestimate[outside & finite_m], "medial_overestimate", "outside"),
        **_tail(overestimate[inside & finite_m], "medial_overestimate", "inside"),
        "safety_tolerance": tolerance,
        # A side with no finite M* (the outside of a convex shape) has no overestimate: its tails are nan.
        "safety_counts": {"outside": int(outside.sum()), "inside": int(inside.sum()),
                          "outside_finite_medial": int((outside & finite_m).sum()),
                          "inside_finite_medial": int((inside & finite_m).sum())},
    }


def field_metrics(params, truth: dict, geometry=None) -> dict:
    """The metrics of the module docstring but the chamfer, against `ground_truth`'s arrays; the safety
    metrics too when given the geometry (they need Φ* at the learned centres)."""
    cap = float(params["constants"]["exterior_cap"])
    points, sdf_true, m_true = truth["points"], truth["sdf"], truth["medial"]
    n_near = int(truth["n_near"])
    t_net = time.perf_counter()
    f = field_values(params, points)
    t_net = time.perf_counter() - t_net
    err_sdf = np.abs(f["sdf"] - sdf_true)
    inside = sdf_true < 0
    finite = np.isfinite(m_true) & (m_true < cap)
    err_m = np.abs(f["medial"] - np.where(finite, m_true, 0.0))
    inner = inside & finite
    outer = ~inside & finite
    cos = np.sum(f["grad_medial"] * f["grad_sdf"], axis=-1) / np.maximum(
        np.linalg.norm(f["grad_medial"], axis=-1) * np.linalg.norm(f["grad_sdf"], axis=-1), 1e-12)
    off_surface = np.abs(sdf_true) > 1e-3
    safety = {} if geometry is None else medial_safety(truth, f["medial_center"], f["medial"], geometry)
    return {
        "sdf_mae_near": float(err_sdf[:n_near].mean()),
        "sdf_mae_uniform": float(err_sdf[n_near:].mean()),
        "medial_mae_inner": float(err_m[inner].mean()) if inner.any() else float("nan"),
        "medial_median_outer": float(np.median(err_m[outer])) if outer.any() else float("nan"),
        "maximality_violation": float(np.mean(f["medial"] < np.abs(f["sdf"]) - VIOLATION_TOLERANCE)),
        "orthogonality_rms": float(np.sqrt(np.mean(cos[off_surface] ** 2))),
        "eikonal_mae": float(np.mean(np.abs(np.linalg.norm(f["grad_sdf"], axis=-1) - 1.0))),
        **safety,
        "counts": {"near": n_near, "uniform": int(points.shape[0] - n_near), "inner": int(inner.sum()),
                   "outer_finite": int(outer.sum()), "outer_unbounded": int((~inside & ~finite).sum())},
        "exterior_cap": cap,
        "network_eval_s": t_net,
        "network_points_per_s": points.shape[0] / max(t_net, 1e-9),
    }


def evaluate(params, geometry, n_points: int = 20000, seed: int = 1, resolution: int | None = None) -> dict:
    """Every metric of the module docstring, with timings."""
    t0 = time.perf_counter()
    truth = ground_truth(geometry, n_points, seed)
    metrics = field_metrics(params, truth, geometry)
    t_net = metrics.pop("network_eval_s")
    rate = metrics.pop("network_points_per_s")
    t_ch = time.perf_counter()
    metrics["chamfer"] = reconstruction_chamfer(
        params, geometry, resolution or CHAMFER_RESOLUTION[geometry.dim], n=min(n_points, 50000), seed=seed)
    t_ch = time.perf_counter() - t_ch
    metrics["timings"] = {
        "ground_truth_medial_s": round(float(truth["medial_s"]), 3),
        "network_eval_s": round(t_net, 3),
        "network_points_per_s": round(rate, 1),
        "chamfer_s": round(t_ch, 3),
        "total_s": round(time.perf_counter() - t0, 3),
    }
    return metrics
