"""How two tracers of the same scene compare, view by view: depth agreement, iterations, tunnelling.

Inputs are per-ray (or per-pixel) numpy arrays, as `dmf.render.views.render_rays_np` returns them: ``hit``,
``depth`` and ``iterations``. Depths are in the field's units (normalised for meshes: largest extent 1).

The metrics that separate a tracer's own error from the network's (`tracing_metrics`), for a tracer under
test and a reference trace of the same field and rays (sphere tracing):
- lost: the reference's hits that the tracer misses, as a share of the reference's hits (the tracer's error:
  the field is the same, so a ray sphere tracing finds and the tracer does not is the step's fault);
- exact misses, of either tracer: the hits of exact ray casting against the mesh that the tracer misses, as a
  share of the exact hits (the network's surface error plus the tracer's);
- same depth: the reference's hits that the tracer hits within `tolerance` in depth (1e-3 × the shape's size,
  `same_depth_tolerance`), as a share of the reference's hits;
- gained: the tracer's hits where the reference misses, as a share of the reference's hits.
A share of nothing (no reference or exact hit) is None, never 0 or 1.
"""
from __future__ import annotations

import numpy as np

# Normalised units: a thousandth of the shape's largest extent, well under a pixel at the resolutions used.
DEPTH_TOLERANCE = 1e-3


def agreeing_pixels(hit_a, depth_a, hit_b, depth_b, tolerance: float = DEPTH_TOLERANCE) -> np.ndarray:
    """Where both images miss, or both hit within `tolerance` in depth (boolean, the inputs' shape)."""
    hit_a, hit_b = np.asarray(hit_a, bool), np.asarray(hit_b, bool)
    both = hit_a & hit_b
    # Depths are compared only where both hit: a miss has depth inf (or t_max), and inf − inf is nan.
    gap = np.where(both, depth_a, 0.0) - np.where(both, depth_b, 0.0)
    return (~hit_a & ~hit_b) | (both & (np.abs(gap) <= tolerance))


def depth_agreement(hit_a, depth_a, hit_b, depth_b, tolerance: float = DEPTH_TOLERANCE) -> float:
    """The fraction of pixels where both images miss, or both hit within `tolerance` in depth."""
    return float(np.mean(agreeing_pixels(hit_a, depth_a, hit_b, depth_b, tolerance)))


def view_metrics(sphere: dict, medial: dict, exact_hit: np.ndarray, entered: np.ndarray, *,
                 max_iterations: int, tolerance: float = DEPTH_TOLERANCE) -> dict:
    """One view's numbers from the per-ray outputs of sphere and medial tracing of the same rays.

    `entered`: the rays that enter the bounding sphere (the others count 0 iterations and no hit);
    `exact_hit`: where exact ray casting hits the shape (tunnelling: it hits, the tracer misses);
    `max_iterations`: the tracers' cap (capped: a ray that entered, missed and used the whole cap)."""
    it_s = np.where(entered, sphere["iterations"], 0)
    it_m = np.where(entered, medial["iterations"], 0)
    hs, hm = sphere["hit"] & entered, medial["hit"] & entered
    return {"sphere_mean": float(it_s.mean()), "medial_mean": float(it_m.mean()),
            "sphere_mean_hit": float(it_s[hs].mean()) if hs.any() else None,
            "medial_mean_hit": float(it_m[hm].mean()) if hm.any() else None,
            "depth_agreement": depth_agreement(hs, sphere["depth"], hm, medial["depth"], tolerance),
            "tunnelling": float(np.mean(exact_hit & ~hm)),
            "sphere_tunnelling": float(np.mean(exact_hit & ~hs)),
            "medial_capped": float(np.mean(entered & ~hm & (medial["iterations"] >= max_iterations))),
            "sphere_capped": float(np.mean(entered & ~hs & (sphere["iterations"] >= max_iterations))),
            "hit_fraction": float(hs.mean()), "exact_hit_fraction": float(exact_hit.mean()),
            "pixels": int(entered.size)}


def share(part, whole) -> float | None:
    """|part ∧ whole| / |whole| over boolean arrays; None when `whole` is empty."""
    part, whole = np.asarray(part, bool), np.asarray(whole, bool)
    count = int(whole.sum())
    return float((part & whole).sum()) / count if count else None


def same_depth_hits(reference_hit, reference_depth, hit, depth, tolerance: float) -> np.ndarray:
    """Where both hit and the depths differ by at most `tolerance` (boolean, the inputs' shape)."""
    both = np.asarray(reference_hit, bool) & np.asarray(hit, bool)
    # Only where both hit: a miss's depth is inf or t_max, and inf − inf is nan.
    gap = np.where(both, reference_depth, 0.0) - np.where(both, depth, 0.0)
    return both & (np.abs(gap) <= tolerance)


def lost_share(reference_hit, hit) -> float | None:
    """The reference's hits that `hit` misses, as a share of the reference's hits."""
    return share(~np.asarray(hit, bool), reference_hit)


def exact_miss_share(exact_hit, hit) -> float | None:
    """Exact ray casting's hits that `hit` misses, as a share of the exact hits."""
    return share(~np.asarray(hit, bool), exact_hit)


def gained_share(reference_hit, hit) -> float | None:
    """The hits of `hit` where the reference misses, as a share of the reference's hits (not a subset of
    them, so it can exceed 1)."""
    reference_hit, hit = np.asarray(reference_hit, bool), np.asarray(hit, bool)
    count = int(reference_hit.sum())
    return float((hit & ~reference_hit).sum()) / count if count else None


def same_depth_share(reference_hit, reference_depth, hit, depth, tolerance: float) -> float | None:
    """The reference's hits that are also hits within `tolerance` in depth, as a share of the reference's hits."""
    return share(same_depth_hits(reference_hit, reference_depth, hit, depth, tolerance), reference_hit)


def same_depth_tolerance(bounds, fraction: float = DEPTH_TOLERANCE) -> float:
    """`fraction` of the shape's size, the largest extent of its bounds ((lo), (hi))."""
    lo, hi = (np.asarray(b, np.float64) for b in bounds)
    return fraction * float(np.max(hi - lo))


def _mean_or_none(values: np.ndarray) -> float | None:
    return float(values.mean()) if values.size else None


def _ratio(a: float | None, b: float | None) -> float | None:
    return a / b if a is not None and b else None


def tracing_metrics(reference: dict, traced: dict, tolerance: float, exact_hit=None, active=None) -> dict:
    """A tracer against a reference trace of the same field and rays (both dicts of per-ray ``hit``, ``depth``,
    ``iterations``), and with `exact_hit` both against exact ray casting (module docstring).

    `active`: the rays that count (default all); the others are neither hits nor iterations of either tracer
    (camera rays that miss the bounding sphere). Iterations per hit are each tracer's mean over its own hits,
    per ray over every active ray; the ratios are the tracer's over the reference's."""
    ref_hit, hit = np.asarray(reference["hit"], bool), np.asarray(traced["hit"], bool)
    active = np.ones(ref_hit.shape, bool) if active is None else np.asarray(active, bool)
    ref_hit, hit = ref_hit & active, hit & active
    ref_it = np.asarray(reference["iterations"])[active]
    it = np.asarray(traced["iterations"])[active]
    out = {"rays": int(active.sum()), "reference_hits": int(ref_hit.sum()), "hits": int(hit.sum()),
           "lost": lost_share(ref_hit, hit), "gained": gained_share(ref_hit, hit),
           "same_depth": same_depth_share(ref_hit, reference["depth"], hit, traced["depth"], tolerance),
           "depth_tolerance": float(tolerance),
           "reference_iterations_per_hit": _mean_or_none(np.asarray(reference["iterations"])[ref_hit]),
           "iterations_per_hit": _mean_or_none(np.asarray(traced["iterations"])[hit]),
           "reference_iterations_per_ray": _mean_or_none(ref_it), "iterations_per_ray": _mean_or_none(it)}
    out["ratio_per_hit"] = _ratio(out["iterations_per_hit"], out["reference_iterations_per_hit"])
    out["ratio_per_ray"] = _ratio(out["iterations_per_ray"], out["reference_iterations_per_ray"])
    if exact_hit is not None:
        exact = np.asarray(exact_hit, bool) & active
        out.update({"exact_hits": int(exact.sum()), "reference_exact_misses": exact_miss_share(exact, ref_hit),
                    "exact_misses": exact_miss_share(exact, hit)})
    return out


__all__ = ["DEPTH_TOLERANCE", "agreeing_pixels", "depth_agreement", "view_metrics", "share", "same_depth_hits",
           "lost_share", "gained_share", "exact_miss_share", "same_depth_share", "same_depth_tolerance",
           "tracing_metrics"]
