"""How two tracers of the same scene compare, view by view: depth agreement, iterations, tunnelling.

Inputs are per-ray (or per-pixel) numpy arrays, as `dmf.render.views.render_rays_np` returns them: ``hit``,
``depth`` and ``iterations``. Depths are in the field's units (normalised for meshes: largest extent 1).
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


__all__ = ["DEPTH_TOLERANCE", "agreeing_pixels", "depth_agreement", "view_metrics"]
