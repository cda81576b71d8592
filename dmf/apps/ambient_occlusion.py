"""Ambient occlusion from the medial field (MFAO), its baselines and its calibration (docs/algorithms.md §5).

All AO values here are *visibility*: 1 is open, 0 fully occluded (MFAO's convention). libigl's embree
ambient_occlusion returns the occluded fraction; `reference_ao` converts it.

    constants, which = load_constants(model_dir)                                    # "calibrated" or "default"
    ao = mfao_at(field, params, positions, normals, constants=constants)            # JAX, jit-able
    ref = reference_ao(exact_mesh, hit_points, hit_faces, samples=256)              # numpy edge (embree)
    ss = ssao(positions, normals, hit, camera, key)                                 # JAX, depth buffer

MFAO(x) = clip(a·(M(x + ε∇Φ) + bias)^p, floor, 1). Three sets of constants:

- calibrated: `calibrate` refits a, p, ε against the ray-traced reference on the training mesh; `dmf train`
  does so at the end of training (and `dmf ao calibrate` on demand), stored beside the model (MODEL_DIR/ao.json).
- DEFAULT_CONSTANTS: what a model without ao.json (and a scene or a mesh) uses, fitted once to the exact
  medial fields of the shared meshes pooled (`python -m benchmarks.mfao_default_constants`).
- RELEASE_CONSTANTS (a = 2.5, p = 0.3, ε = 0.01): the release's, kept for comparison; they saturate at our
  normalisation (largest extent 1), 68% of surface points at 1 on the shared meshes.

Whole views and models (tracing a view, loading a model with its mesh) are `dmf.apps.ao_views`.
"""
from __future__ import annotations

import functools
import json
import pathlib
from typing import Any, NamedTuple

import igl.embree
import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.signal import convolve2d
from skimage.metrics import structural_similarity

from dmf.atomic import save_json
from dmf.errors import DmfInputError
from dmf.fields import Field, unit

AO_FILE = "ao.json"


class AOConstants(NamedTuple):
    a: float
    p: float
    epsilon: float
    bias: float = 0.005
    floor: float = 0.05

    def as_dict(self) -> dict:
        return {k: float(v) for k, v in self._asdict().items()}


RELEASE_CONSTANTS = AOConstants(a=2.5, p=0.3, epsilon=0.01, bias=0.005, floor=0.05)

# One (a, p, ε) for all meshes, for models that were never calibrated: fitted by
# `python -m benchmarks.mfao_default_constants --points 2048 --samples 128` (the exact medial field of the six
# shared *_20k.ply meshes, normalised to largest extent 1, vs embree AO at 2048 surface points each, pooled;
# BUILD_NOTES.md "MFAO defaults"). Pooled: Pearson 0.766, MAE 0.090, 29% of points saturated at 1; the release
# constants on the same points: Pearson 0.673, MAE 0.154, 68% saturated. Per mesh the pooled fit is within
# 0.03 in Pearson of the mesh's own fit. The fitted values, rounded to four significant digits.
DEFAULT_CONSTANTS = AOConstants(a=1.394, p=0.2434, epsilon=0.02, bias=0.005, floor=0.05)


# ---- MFAO (JAX) -----------------------------------------------------------------------------------------

def mfao(m_at_offset, a, p, bias, floor):
    """clip(a·(M + bias)^p, floor, 1): monotone non-decreasing in M for a, p > 0. M = ∞ (an unbounded
    exterior spoke: nothing occludes) gives 1."""
    return jnp.clip(a * jnp.power(m_at_offset + bias, p), floor, 1.0)


def mfao_at(field, params, positions, normals, epsilon=None, constants: AOConstants = DEFAULT_CONSTANTS):
    """MFAO at surface points (..., 3) with unit normals: M of the field at x + ε·n, one evaluation each.

    `field` is a `dmf.fields.Field` with a medial function; ε defaults to the constants' own."""
    field.require("medial")
    eps = constants.epsilon if epsilon is None else epsilon
    _, _, m = field.medial(params, positions + eps * normals)
    return mfao(m, constants.a, constants.p, constants.bias, constants.floor)


# ---- ray-traced reference (numpy edge) ------------------------------------------------------------------

def reference_ao(exact, points, faces, samples: int = 256, offset: float = 1e-4) -> np.ndarray:
    """Visibility = 1 − the occluded fraction of uniform hemisphere rays (unbounded length), by libigl's embree
    ambient_occlusion on the exact mesh.

    ``exact`` is a `dmf.geometry.exact.ExactMesh`; ``faces`` the mesh face of each point (e.g. from `ray_first_hit`
    or the closest-point query). Rays leave along the *face* normal, nudged off the face by ``offset`` (of
    the mesh size): a smooth normal tilted from its facet would send some rays into the solid."""
    P = np.ascontiguousarray(np.asarray(points, np.float64).reshape(-1, 3))
    f = np.asarray(faces, np.int64).reshape(-1)
    if len(P) == 0:
        return np.zeros(0)
    N = np.ascontiguousarray(exact.face_normals[f])
    P = np.ascontiguousarray(P + offset * exact.size * N)
    occluded = igl.embree.ambient_occlusion(exact.V, exact.F, P, N, int(samples))
    return 1.0 - np.asarray(occluded, np.float64)


# ---- screen-space baseline (JAX) ------------------------------------------------------------------------

def _to_view(camera, x):
    eye = camera.eye.reshape((1,) * (x.ndim - 1) + (3,))
    return (x - eye) @ camera.rotation.T  # (right, up, forward)


def _to_view_direction(camera, n):
    return n @ camera.rotation.T


def _project(camera, v):
    """View-space points → (row, col) continuous pixel coordinates (pixel centres at integers)."""
    aspect = camera.width / camera.height
    z = jnp.maximum(v[..., 2], 1e-6)
    u = v[..., 0] / (z * camera.tan_half_fov * aspect)
    w = v[..., 1] / (z * camera.tan_half_fov)
    col = (u + 1.0) * 0.5 * camera.width - 0.5
    row = (1.0 - w) * 0.5 * camera.height - 0.5
    return row, col


@functools.partial(jax.jit, static_argnames=("samples", "blur"))
def ssao(positions, normals, hit, camera, key, samples: int = 32, radius: float = 0.1, bias: float = 0.002,
         blur: int = 2):
    """Normal-oriented hemisphere SSAO from the depth (view z) buffer; visibility (H, W), 1 off the surface.

    Per pixel, `samples` points in the hemisphere around the normal (radius `radius`, denser near the
    centre) are projected into the image; a sample is occluded when the depth buffer there is in front of
    it by more than `bias`, weighted by a range check that ignores occluders far beyond the radius. A
    (2·blur+1)² box blur over surface pixels removes the per-pixel noise, as SSAO implementations do.

    The occluder depth at a sample is the depth where the sample's view ray meets the tangent plane of the
    surface in the sample's pixel (position and normal buffers), not the pixel centre's depth: on a
    low-resolution buffer the depth varies across a pixel by more than a sample's height above the
    surface, and the plain lookup occludes ~40% of an open plane seen at an angle."""
    h, w = camera.height, camera.width
    view = _to_view(camera, positions)
    depth = jnp.where(hit, view[..., 2], jnp.inf)
    k_dir, k_len = jax.random.split(key)
    d = jax.random.normal(k_dir, (h, w, samples, 3), jnp.float32)
    d = unit(d)
    d = jnp.where(jnp.sum(d * normals[:, :, None, :], axis=-1, keepdims=True) < 0, -d, d)
    scale = jax.random.uniform(k_len, (h, w, samples, 1), jnp.float32)
    scale = 0.1 + 0.9 * scale * scale
    sample = positions[:, :, None, :] + radius * scale * d
    sv = _to_view(camera, sample)
    row, col = _project(camera, sv)
    r = jnp.clip(jnp.round(row).astype(jnp.int32), 0, h - 1)
    c = jnp.clip(jnp.round(col).astype(jnp.int32), 0, w - 1)
    on_screen = (row > -0.5) & (row < h - 0.5) & (col > -0.5) & (col < w - 0.5)
    q, nq = view[r, c], _to_view_direction(camera, normals)[r, c]
    ray = sv / jnp.linalg.norm(sv, axis=-1, keepdims=True)
    facing = jnp.sum(nq * ray, axis=-1)
    lam = jnp.sum(nq * q, axis=-1) / jnp.where(jnp.abs(facing) > 0.1, facing, 1.0)
    buffer = jnp.where(jnp.abs(facing) > 0.1, lam * ray[..., 2], depth[r, c])
    buffer = jnp.where(hit[r, c], buffer, jnp.inf)
    in_front = buffer < sv[..., 2] - bias
    gap = jnp.abs(view[..., 2][:, :, None] - jnp.where(jnp.isfinite(buffer), buffer, 0.0))
    weight = jnp.clip(radius / jnp.maximum(gap, 1e-6), 0.0, 1.0)
    occ = jnp.where(on_screen & in_front & jnp.isfinite(buffer), weight, 0.0)
    vis = 1.0 - jnp.mean(occ, axis=-1)
    vis = jnp.where(hit, vis, 0.0)
    if blur > 0:
        m = hit.astype(jnp.float32)
        kernel = jnp.ones((2 * blur + 1, 2 * blur + 1), jnp.float32)
        num = convolve2d(vis, kernel, mode="same")
        den = convolve2d(m, kernel, mode="same")
        vis = jnp.where(hit, num / jnp.maximum(den, 1e-6), 0.0)
    return jnp.where(hit, vis, 1.0)


# ---- metrics --------------------------------------------------------------------------------------------

def pearson(a, b) -> float:
    a, b = np.asarray(a, np.float64).ravel(), np.asarray(b, np.float64).ravel()
    if a.size < 2 or a.std() == 0 or b.std() == 0:
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


def image_metrics(ao, reference, mask) -> dict[str, float]:
    """MAE and Pearson over the masked pixels, and SSIM (scikit-image) of the images with both set to 1 off the mask."""
    ao, reference, mask = (np.asarray(v) for v in (ao, reference, mask))
    mask = mask.astype(bool)
    a = np.where(mask, ao, 1.0).astype(np.float64)
    r = np.where(mask, reference, 1.0).astype(np.float64)
    win = min(7, *(s if s % 2 else s - 1 for s in a.shape))
    return {"mae": float(np.mean(np.abs(a[mask] - r[mask]))) if mask.any() else float("nan"),
            "pearson": pearson(a[mask], r[mask]),
            "ssim": float(structural_similarity(a, r, data_range=1.0, win_size=max(win, 3))),
            "saturated_fraction": float(np.mean(a[mask] >= 1.0)) if mask.any() else float("nan"),
            "pixels": int(mask.sum())}


def view_consistency(ao_1, positions_1, hit_1, ao_2, positions_2, hit_2, camera_2, tolerance: float) -> dict:
    """AO difference at the same surface points seen from two views.

    Each surface pixel of view 1 is projected into view 2; it counts where view 2's pixel there shows the
    same point (within `tolerance`, so occluded points drop out). Returns the mean and p95 of |Δ AO|."""
    p1 = np.asarray(positions_1, np.float32)[np.asarray(hit_1, bool)]
    a1 = np.asarray(ao_1, np.float64)[np.asarray(hit_1, bool)]
    row, col = (np.asarray(v) for v in _project(camera_2, _to_view(camera_2, jnp.asarray(p1))))
    r, c = np.round(row).astype(np.int64), np.round(col).astype(np.int64)
    ok = (r >= 0) & (r < camera_2.height) & (c >= 0) & (c < camera_2.width)
    r, c = np.clip(r, 0, camera_2.height - 1), np.clip(c, 0, camera_2.width - 1)
    hit2 = np.asarray(hit_2, bool)[r, c]
    same = ok & hit2 & (np.linalg.norm(np.asarray(positions_2, np.float64)[r, c] - p1, axis=1) < tolerance)
    diff = np.abs(a1[same] - np.asarray(ao_2, np.float64)[r[same], c[same]])
    return {"mean_abs_difference": float(diff.mean()) if diff.size else float("nan"),
            "p95_abs_difference": float(np.percentile(diff, 95)) if diff.size else float("nan"),
            "points": int(diff.size)}


# ---- calibration ----------------------------------------------------------------------------------------

def _fit_loss(theta, m, ref, bias, floor):
    a, p = jnp.exp(theta[0]), theta[1]
    return jnp.mean((mfao(m, a, p, bias, floor) - ref) ** 2)


@jax.jit
def _grid_losses(thetas, m, ref, bias, floor):
    flat = thetas.reshape(-1, 2)
    return jax.vmap(lambda t: _fit_loss(t, m, ref, bias, floor))(flat).reshape(thetas.shape[:-1])


def _fit_loss_numpy(theta, m, ref, bias, floor) -> float:
    """_fit_loss in numpy float64: what Nelder–Mead calls, ~200 times per ε, where a JAX dispatch per call
    (and jaxopt's wrapper) cost seconds of the few that `dmf train`'s calibration has."""
    ao = np.clip(np.exp(theta[0]) * np.power(m + bias, theta[1]), floor, 1.0)
    return float(np.mean((ao - ref) ** 2))


def fit_constants(m_by_epsilon: dict[float, np.ndarray], reference: np.ndarray,
                  bias: float = RELEASE_CONSTANTS.bias, floor: float = RELEASE_CONSTANTS.floor) -> tuple[AOConstants, dict]:
    """Least-squares a, p of MFAO against the reference, per ε: a grid search over (log a, p) in JAX, refined
    by scipy's Nelder–Mead (the clip makes the loss flat where MFAO saturates, so gradient steps stall
    there). The ε with the lowest error wins. Returns the constants and the per-ε table."""
    from scipy.optimize import minimize  # deferred: only calibration needs it (not `dmf render --ao mfao`)

    ref = jnp.asarray(reference, jnp.float32)
    ref64 = np.asarray(ref, np.float64)
    log_a = jnp.linspace(np.log(0.2), np.log(8.0), 48, dtype=jnp.float32)
    ps = jnp.linspace(0.02, 1.2, 60, dtype=jnp.float32)
    thetas = jnp.stack(jnp.meshgrid(log_a, ps, indexing="ij"), axis=-1)
    table, best = [], None
    for eps, m in sorted(m_by_epsilon.items()):
        mj = jnp.asarray(np.minimum(np.asarray(m, np.float64), 1e6), jnp.float32)  # ∞ → large: MFAO = 1
        m64 = np.asarray(mj, np.float64)
        losses = _grid_losses(thetas, mj, ref, bias, floor)
        i, j = np.unravel_index(int(jnp.argmin(losses)), losses.shape)
        start = np.asarray(thetas[i, j], np.float64)
        with np.errstate(over="ignore", invalid="ignore"):  # a wild simplex vertex may overflow a·M^p (a NaN loss
            # there loses every comparison, so the simplex moves away and the start stands against it)
            theta = minimize(_fit_loss_numpy, start, args=(m64, ref64, bias, floor), method="Nelder-Mead",
                             options={"maxiter": 200}).x
            if not _fit_loss_numpy(theta, m64, ref64, bias, floor) <= _fit_loss_numpy(start, m64, ref64, bias, floor):
                theta = start
        a, p = float(np.exp(theta[0])), float(theta[1])
        ao = np.asarray(mfao(mj, a, p, bias, floor))
        row = {"epsilon": float(eps), "a": a, "p": p, "mse": float(np.mean((ao - np.asarray(ref)) ** 2)),
               "pearson": pearson(ao, ref)}
        table.append(row)
        if best is None or row["mse"] < best["mse"]:
            best = row
    return AOConstants(best["a"], best["p"], best["epsilon"], bias, floor), {"candidates": table}


def calibration_points(exact, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """n area-uniform surface points of the mesh and their faces (for the reference rays)."""
    points, _ = exact.sample_surface(n, seed)
    _, closest, face = exact.unsigned_distance(points)
    return closest, face


def save_constants(model_dir, constants: AOConstants, report: dict) -> pathlib.Path:
    path = pathlib.Path(model_dir) / AO_FILE
    save_json(path, {"constants": constants.as_dict(), **report})
    return path


def load_constants(model_dir) -> tuple[AOConstants, str]:
    """The model's calibrated constants (MODEL_DIR/ao.json) if present, else DEFAULT_CONSTANTS; and which
    ("calibrated" or "default"). Never the release's: they saturate at our normalisation."""
    path = pathlib.Path(model_dir) / AO_FILE
    if not path.is_file():
        return DEFAULT_CONSTANTS, "default"
    try:
        c = json.loads(path.read_text())["constants"]
        return AOConstants(float(c["a"]), float(c["p"]), float(c["epsilon"]), float(c["bias"]), float(c["floor"])), "calibrated"
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise DmfInputError(f"{path}: cannot read the AO constants ({e})") from None


CALIBRATION_EPSILONS = (0.0025, 0.005, 0.01, 0.02, 0.04, 0.08, 0.12)


def calibrate(medial_at: "callable", points: np.ndarray, normals: np.ndarray, reference: np.ndarray,
              epsilons=CALIBRATION_EPSILONS) -> tuple[AOConstants, dict]:
    """Fit a, p, ε of MFAO against reference visibility at surface points with unit normals.

    ``medial_at(x) -> M`` (numpy) is the field's medial function (learned or exact). The report holds the
    fit per ε and the release and default constants' Pearson/MSE/saturation on the same points, for comparison."""
    m_by_eps = {float(e): np.asarray(medial_at(points + e * normals), np.float64) for e in epsilons}
    constants, report = fit_constants(m_by_eps, reference)
    rel = RELEASE_CONSTANTS

    def summary(c: AOConstants):
        m = m_by_eps[c.epsilon] if c.epsilon in m_by_eps else np.asarray(medial_at(points + c.epsilon * normals))
        ao = np.asarray(mfao(jnp.asarray(np.minimum(m, 1e6), jnp.float32), c.a, c.p, c.bias, c.floor), np.float64)
        return {"pearson": pearson(ao, reference), "mse": float(np.mean((ao - reference) ** 2)),
                "mae": float(np.mean(np.abs(ao - reference))), "saturated_fraction": float(np.mean(ao >= 1.0))}

    report.update({"points": int(len(points)), "release": {"constants": rel.as_dict(), **summary(rel)},
                   "default": {"constants": DEFAULT_CONSTANTS.as_dict(), **summary(DEFAULT_CONSTANTS)},
                   "calibrated": {"constants": constants.as_dict(), **summary(constants)},
                   "spearman_raw_m": _spearman(m_by_eps[min(m_by_eps, key=lambda e: abs(e - rel.epsilon))], reference)})
    return constants, report


def calibrate_on_mesh(medial_at: "callable", normal_at: "callable", exact, points: int = 2048,
                      samples: int = 128, seed: int = 0) -> tuple[AOConstants, dict]:
    """`calibrate` at `points` area-uniform surface points of the exact mesh (in the field's frame), against
    embree AO with `samples` rays each; the normals are the field's own (`normal_at`), as rendering uses them.
    The report also records the points, rays and seed."""
    x, faces = calibration_points(exact, points, seed)
    reference = reference_ao(exact, x, faces, samples)
    constants, report = calibrate(medial_at, x, normal_at(x), reference)
    report.update({"samples": int(samples), "seed": int(seed)})
    return constants, report


def _spearman(a, b) -> float:
    from scipy.stats import spearmanr  # deferred: scipy.stats takes ~1.5 s to import, for this one statistic

    return float(spearmanr(np.minimum(a, 1e6), b).statistic)


def medial_field_ao(field: Field, params: Any, positions: np.ndarray, normals: np.ndarray, hit: np.ndarray,
                    constants: AOConstants = DEFAULT_CONSTANTS) -> np.ndarray:
    """MFAO at hit points (field units) as float32, 0 on misses; `hit` gives the output's shape."""
    field.require("medial")
    ao = jax.jit(mfao_at)(field, params, jnp.asarray(positions, jnp.float32), jnp.asarray(normals, jnp.float32),
                          constants=constants)
    return np.where(hit, np.asarray(ao).reshape(hit.shape), 0.0).astype(np.float32)
