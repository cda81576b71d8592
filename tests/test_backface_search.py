"""The fast backface search (dmf.geometry.backface_search) against the brute force, on small meshes built in code:
closed and open meshes, points on faces, edges and vertices, far points, points with no backfacing face, the
relaxed (slack > 0) test, and meshes smaller than one block."""
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from conftest import shared_mesh

from dmf.fields import grids
from dmf.geometry import backface_search as bs
from dmf.geometry.exact import ExactMesh, backface_distance_bruteforce, backface_min, point_triangle_sqdist
from dmf.geometry.mesh import Mesh, load_normalized_mesh


def _exact(tm) -> ExactMesh:
    return ExactMesh(Mesh(np.asarray(tm.vertices, np.float64), np.asarray(tm.faces)))


def _remeasure(em, P, face):
    out = np.full(len(P), np.inf)
    ok = face >= 0
    out[ok] = np.sqrt(point_triangle_sqdist(P[ok], em.V[em.F[face[ok]]]))
    return out


def _assert_search_is_brute_force(em, P, slack=None):
    """Same winner distance (re-measured in float64) as `backface_min` over all faces, and the same points
    without any counting face."""
    slack = np.zeros(len(em.F), np.float32) if slack is None else np.asarray(slack, np.float32)
    Q = em.to_unit_frame(P)
    d, face = bs.backface_search(em.backface_blocks(), Q, slack)
    _, brute = backface_min(jnp.asarray(Q), em.backface_table(), jnp.asarray(slack))
    fast, ref = _remeasure(em, P, face), _remeasure(em, P, np.asarray(brute, np.int64))
    np.testing.assert_array_equal(np.isinf(fast), np.isinf(ref))
    fin = np.isfinite(ref)
    assert np.all(np.abs(fast[fin] - ref[fin]) <= 1e-6 * em.size), np.max(np.abs(fast[fin] - ref[fin]))
    # The float32 distance it reports is that of its face.
    assert np.all(np.isinf(d[~fin])) and np.allclose(np.sqrt(d[fin]) / em.frame_scale, fast[fin], atol=1e-5 * em.size)
    return fast


def _surface_points(em, rng, n):
    """Barycentric samples on faces, points on edges and the vertices themselves."""
    tri = em.V[em.F]
    f = rng.integers(0, len(em.F), n)
    bary = rng.dirichlet([1, 1, 1], n)
    on_faces = np.einsum("nk,nkd->nd", bary, tri[f])
    t = rng.random((n, 1))
    e = rng.integers(0, 3, n)
    on_edges = (1 - t) * tri[f, e] + t * tri[f, (e + 1) % 3]
    return np.concatenate([on_faces, on_edges, em.V])


def _displaced_sphere(seed):
    tm = trimesh.creation.icosphere(subdivisions=3)
    rng = np.random.default_rng(seed)
    v = np.asarray(tm.vertices) * (1 + 0.15 * rng.random((len(tm.vertices), 1)))
    return trimesh.Trimesh(v, tm.faces, process=False)


MESHES = {
    "icosphere": lambda: trimesh.creation.icosphere(subdivisions=3),
    "torus": lambda: trimesh.creation.torus(major_radius=1.0, minor_radius=0.3, major_sections=48, minor_sections=16),
    "box": lambda: trimesh.creation.box(extents=(1.0, 0.6, 0.3)),
    "displaced_sphere": lambda: _displaced_sphere(3),
}


@pytest.mark.parametrize("name", sorted(MESHES))
def test_search_equals_brute_force_on_closed_meshes(name):
    em = _exact(MESHES[name]())
    rng = np.random.default_rng(0)
    lo, hi = em.mesh.bounds
    box = rng.uniform(lo - 0.3 * em.size, hi + 0.3 * em.size, (2000, 3))
    far = rng.normal(size=(200, 3)) * 20 * em.size
    P = np.concatenate([box, far, _surface_points(em, rng, 300)])
    b = _assert_search_is_brute_force(em, P)
    assert np.all(np.isfinite(b[:2200][em.signed_distance(P[:2200])[0] > 1e-9]))  # closed: always a backface


def test_search_equals_brute_force_with_random_slacks():
    """The relaxed test of the grid correction: per-face slacks > 0, here random ones."""
    em = _exact(MESHES["torus"]())
    rng = np.random.default_rng(1)
    n = np.asarray(em.backface_table()[:, 9:12], np.float64)
    slack = rng.random(len(em.F)) * 0.05 * np.linalg.norm(n, axis=1)
    lo, hi = em.mesh.bounds
    P = np.concatenate([rng.uniform(lo - 0.2, hi + 0.2, (2000, 3)), _surface_points(em, rng, 200)])
    _assert_search_is_brute_force(em, P, slack)


def test_search_equals_brute_force_on_an_open_hemisphere():
    tm = trimesh.creation.icosphere(subdivisions=3)
    keep = tm.triangles_center[:, 2] > 0.1
    em = _exact(trimesh.Trimesh(tm.vertices, tm.faces[keep], process=False))
    rng = np.random.default_rng(2)
    P = np.concatenate([rng.uniform(-1.5, 1.5, (2000, 3)), _surface_points(em, rng, 200)])
    b = _assert_search_is_brute_force(em, P)
    # High above the cap every face, the rim's included, faces the point: inf.
    above = np.array([[0.0, 0.0, 20.0], [0.5, -0.3, 30.0]])
    assert np.all(np.isinf(_assert_search_is_brute_force(em, above)))
    assert np.isfinite(b).any()


@pytest.mark.parametrize("faces", [1, 5])
def test_search_on_meshes_smaller_than_one_block(faces):
    tm = trimesh.creation.icosphere(subdivisions=1)
    em = _exact(trimesh.Trimesh(tm.vertices, tm.faces[:faces], process=False))
    assert faces < bs.BLOCK
    rng = np.random.default_rng(3)
    P = np.concatenate([rng.uniform(-2, 2, (500, 3)), _surface_points(em, rng, 20)])
    b = _assert_search_is_brute_force(em, P)
    assert np.isinf(b).any() and np.isfinite(b).any()  # a lone triangle: one side sees it, the other does not


def test_backface_distance_uses_the_search_and_equals_the_definition():
    em = _exact(MESHES["displaced_sphere"]())
    rng = np.random.default_rng(4)
    P = rng.uniform(-1.6, 1.6, (120, 3))
    fast = em.backface_distance(P)
    assert np.max(np.abs(fast - backface_distance_bruteforce(em.mesh, P))) <= 1e-6 * em.size
    np.testing.assert_allclose(fast, em.backface_distance(P, method="brute"), rtol=0, atol=1e-6 * em.size)
    with pytest.raises(ValueError, match="method"):
        em.backface_distance(P, method="bvh")


def test_given_tiles_equal_morton_tiles_and_bad_tiles_are_refused():
    em = _exact(MESHES["box"]())
    rng = np.random.default_rng(5)
    Q = em.to_unit_frame(rng.uniform(-1, 1, (700, 3)))
    slack = np.zeros(len(em.F), np.float32)
    d, f = bs.backface_search(em.backface_blocks(), Q, slack)
    order = bs.morton_order(Q)
    d2, f2 = bs.backface_search(em.backface_blocks(), Q[order], slack, tile_starts=np.arange(0, 700, 50))
    np.testing.assert_array_equal(d[order], d2)
    with pytest.raises(ValueError, match="tile_starts"):
        bs.backface_search(em.backface_blocks(), Q, slack, tile_starts=np.array([0, 500]))
    assert bs.backface_search(em.backface_blocks(), Q[:0], slack)[1].shape == (0,)


def test_morton_tiles_are_compact_and_cover_every_point_once():
    rng = np.random.default_rng(6)
    P = np.concatenate([rng.normal(size=(3000, 3)) * 0.1, rng.normal(size=(3000, 3)) * 0.1 + 5.0])
    order, starts = bs.morton_tiles(P, 64)
    assert np.array_equal(np.sort(order), np.arange(len(P)))
    length = np.diff(np.append(starts, len(P)))
    assert length.min() >= 1 and length.max() <= 64
    # No tile spans the two clusters.
    cluster = (P[order] > 2.5).all(axis=1)
    assert all(cluster[s:s + n].all() or not cluster[s:s + n].any() for s, n in zip(starts, length))


def test_relaxed_cell_bdf_with_grouped_tiles_equals_brute_force():
    em = _exact(MESHES["torus"]())
    lo, hi = grids.cubic_bounds(em.mesh)
    h = (hi - lo) / 11
    centres = grids.grid_points(12, lo + h / 2, hi - h / 2).reshape(-1, 3)
    half = h / 4
    got = grids.relaxed_cell_bdf(em, centres, half)
    n = np.asarray(em.backface_table()[:, 9:12], np.float64)
    slack = (np.abs(n) @ (half * em.frame_scale) + 1e-5 * np.linalg.norm(n, axis=1)).astype(np.float32)
    _, brute = backface_min(jnp.asarray(em.to_unit_frame(centres)), em.backface_table(), jnp.asarray(slack))
    ref = _remeasure(em, centres, np.asarray(brute, np.int64))
    assert np.max(np.abs(got - ref)) <= 1e-6 * em.size
    # The same with the tiles the correction gives: groups of 2x2x2 cells in Morton order.
    ijk = np.stack(np.meshgrid(*[np.arange(12)] * 3, indexing="ij"), -1).reshape(-1, 3)
    order = np.argsort(bs.morton_codes(ijk), kind="stable")
    starts = bs.grouped_tiles(bs.morton_codes(ijk[order] // 2))
    grouped = grids.relaxed_cell_bdf(em, centres[order], half, tile_starts=starts)
    assert np.max(np.abs(grouped - ref[order])) <= 1e-6 * em.size


def test_search_equals_brute_force_on_a_shared_mesh():
    mesh, _ = load_normalized_mesh(shared_mesh("bunny_2k.ply"))
    em = ExactMesh(mesh)
    rng = np.random.default_rng(7)
    P = np.concatenate([rng.uniform(-0.7, 0.7, (3000, 3)), _surface_points(em, rng, 200)])
    _assert_search_is_brute_force(em, P)
