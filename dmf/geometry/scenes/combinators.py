"""Scene combinators: unions, similarity transforms, and Φ with its autodiff gradient."""
from __future__ import annotations

import functools
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from dmf.errors import DmfInputError
from dmf.geometry.scenes.bounds import as_points
from dmf.geometry.scenes.primitives import Scene, check_positive


def union(*scenes: Scene, disjoint: bool = False, name: Optional[str] = None) -> Scene:
    """Union of scenes: Φ = min Φ_i; b = min b_i outside (conservative; exact if `disjoint` and every b_i exact).

    Pass disjoint=True only for solids that do not touch: then Φ and b are exact where each part's are. The
    medial field of a union has no general closed form (the parts change each other's exterior axis): None.
    """
    if not scenes:
        raise DmfInputError("union needs at least one scene")

    def sdf(x):
        return jnp.min(jnp.stack([s.sdf(x) for s in scenes], axis=0), axis=0)

    def bdf(x):
        phi = sdf(x)
        b = jnp.min(jnp.stack([s.bdf(x) for s in scenes], axis=0), axis=0)
        return jnp.where(phi < 0, phi, jnp.maximum(b, phi))

    lo = tuple(min(s.bounds[0][i] for s in scenes) for i in range(3))
    hi = tuple(max(s.bounds[1][i] for s in scenes) for i in range(3))
    exact = bool(disjoint) and all(s.bdf_exact for s in scenes)
    label = name if name is not None else "union(" + ",".join(s.name for s in scenes) + ")"
    sdf_exact = bool(disjoint) and all(s.sdf_exact for s in scenes)
    return Scene(label, sdf, bdf, exact, None, (lo, hi), sdf_exact=sdf_exact)


def transform(scene: Scene, rotation=None, translation=None, scale: float = 1.0, name: Optional[str] = None) -> Scene:
    """Similarity transform x ↦ s·R·x + t of a scene: f'(x) = s·f(Rᵀ(x − t)/s) for Φ, b and M.

    All three fields are similarity-covariant: distances scale by s and rotations preserve normals, hence the
    backfacing test. `rotation` must be orthogonal (3x3); the parameters become python constants in the closure.
    """
    R = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
    t = np.zeros(3) if translation is None else np.asarray(translation, dtype=np.float64)
    s = float(scale)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)) or not np.allclose(R @ R.T, np.eye(3), atol=1e-5):
        raise DmfInputError("transform rotation must be an orthogonal 3x3 matrix")
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise DmfInputError(f"transform translation must be 3 finite numbers, got shape {t.shape}")
    check_positive(scale=s)
    # x_local = Rᵀ(x − t)/s, written row-wise as (x − t) @ R / s.
    R_const = tuple(tuple(float(v) for v in row) for row in R)
    t_const = tuple(float(v) for v in t)

    def to_local(x):
        x = as_points(x)
        offset = jnp.broadcast_to(jnp.asarray(t_const, dtype=jnp.float32), x.shape)
        return (x - offset) @ jnp.asarray(R_const, dtype=jnp.float32) / s

    def sdf(x):
        return s * scene.sdf(to_local(x))

    def bdf(x):
        return s * scene.bdf(to_local(x))

    medial = None
    if scene.medial is not None:
        inner_medial = scene.medial

        def medial(x):
            return s * inner_medial(to_local(x))

    lo, hi = np.asarray(scene.bounds[0]), np.asarray(scene.bounds[1])
    corners = np.array([[(lo, hi)[(k >> i) & 1][i] for i in range(3)] for k in range(8)])
    world = s * corners @ R.T + t
    bounds = (tuple(float(v) for v in world.min(axis=0)), tuple(float(v) for v in world.max(axis=0)))
    label = name if name is not None else f"transformed({scene.name})"
    return Scene(label, sdf, bdf, scene.bdf_exact, medial, bounds, sdf_exact=scene.sdf_exact)


def sdf_and_grad(scene: Scene, x) -> tuple[jax.Array, jax.Array]:
    """Φ(x) and ∇Φ(x) by autodiff, for points of shape (..., 3): returns (...) and (..., 3)."""
    return _sdf_and_grad(scene, as_points(x))


@functools.partial(jax.jit, static_argnums=0)
def _sdf_and_grad(scene: Scene, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    flat = x.reshape(-1, 3)
    phi, grad = jax.vmap(jax.value_and_grad(scene.sdf))(flat)
    return phi.reshape(x.shape[:-1]), grad.reshape(x.shape)
