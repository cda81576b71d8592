"""Helpers shared by the tests/test_scenes_*.py files: sample points around a scene, orient a mesh, and a numpy
brute-force BDF over a mesh's faces (docs/algorithms.md §3). Not a test module: pytest collects nothing here."""
import jax
import jax.numpy as jnp
import numpy as np


def points_around(scene, n: int, seed: int, margin: float = 0.3) -> np.ndarray:
    lo, hi = np.asarray(scene.bounds[0]), np.asarray(scene.bounds[1])
    pad = margin * (hi - lo).max()
    key = jax.random.PRNGKey(seed)
    u = np.asarray(jax.random.uniform(key, (n, 3)), dtype=np.float64)
    return lo - pad + u * (hi - lo + 2 * pad)


def point_triangle_distance(P: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Exact distances, shape (len(P), len(tri)): the plane distance when the projection falls inside the
    triangle, else the nearest of the three edge segments."""
    a, b, c = (tri[None, :, k, :] for k in range(3))
    p = P[:, None, :]
    n = np.cross(b - a, c - a)
    nn = np.maximum(np.sum(n * n, axis=-1), 1e-300)  # degenerate faces: their edges still give the distance
    h = np.sum((p - a) * n, axis=-1) / nn
    q = p - h[..., None] * n
    inside = np.ones(h.shape, dtype=bool)
    for u, v in ((a, b), (b, c), (c, a)):
        inside &= np.sum(np.cross(v - u, q - u) * n, axis=-1) >= 0
    plane = np.abs(h) * np.sqrt(nn)
    seg = np.full(h.shape, np.inf)
    for u, v in ((a, b), (b, c), (c, a)):
        e = v - u
        t = np.clip(np.sum((p - u) * e, axis=-1) / np.maximum(np.sum(e * e, axis=-1), 1e-300), 0.0, 1.0)
        seg = np.minimum(seg, np.linalg.norm(p - u - t[..., None] * e, axis=-1))
    return np.where(inside, plane, seg)


def brute_bdf_outside(P: np.ndarray, V: np.ndarray, F: np.ndarray, normal=None, chunk: int = 8) -> np.ndarray:
    """docs/algorithms.md §3 on a mesh, for points outside: a face counts iff p is on the inner side of (or on) its
    plane; b = min over counting faces of the point–triangle distance. `normal` overrides the facet normals."""
    tri = V[F]
    if normal is None:
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    out = np.empty(len(P))
    for s in range(0, len(P), chunk):
        p = P[s : s + chunk]
        counts = np.einsum("fk,pfk->pf", normal, tri[None, :, 0, :] - p[:, None, :]) >= 0
        d = point_triangle_distance(p, tri)
        out[s : s + chunk] = np.min(np.where(counts, d, np.inf), axis=1)
    return out


def f32(x):
    return jnp.asarray(x, dtype=jnp.float32)


def outward(V, F):
    """Orient a closed mesh outwards (positive signed volume)."""
    tri = V[F]
    volume = np.einsum("fk,fk->f", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6
    return (F if volume > 0 else F[:, ::-1]).copy()
