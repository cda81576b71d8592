"""Exact mesh geometry (dmf.geometry.exact) against closed forms on posed, scaled shapes and against brute force."""

import numpy as np
import pytest
import trimesh
from conftest import shared_mesh
from scipy.spatial.transform import Rotation

from dmf.geometry import exact as exact_mod
from dmf.geometry.exact import ExactMesh, backface_distance_bruteforce
from dmf.geometry.mesh import Mesh, MeshWarning, load_normalized_mesh


class Pose:
    """x_world = s·R·x_local + t: a rigid motion with uniform scale."""

    def __init__(self, seed, scale):
        self.R = Rotation.random(random_state=seed).as_matrix()
        self.s = scale
        self.t = np.random.default_rng(seed).uniform(-5, 5, 3)

    def apply(self, x):
        return self.s * x @ self.R.T + self.t

    def local(self, x):
        return ((x - self.t) / self.s) @ self.R

    def mesh(self, tm):
        return Mesh(self.apply(np.asarray(tm.vertices)), np.asarray(tm.faces))


def interior_points(n, seed, radius_fn, lo, hi):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(lo, hi, (n * 20, 3))
    return pts[radius_fn(pts) < 0][:n]


@pytest.fixture(scope="module")
def posed_sphere():
    pose = Pose(1, 3.7)
    return pose, ExactMesh(pose.mesh(trimesh.creation.icosphere(subdivisions=4, radius=0.7)))


@pytest.fixture(scope="module")
def posed_torus():
    pose = Pose(2, 0.31)
    tm = trimesh.creation.torus(major_radius=1.0, minor_radius=0.3, major_sections=160, minor_sections=48)
    return pose, ExactMesh(pose.mesh(tm))


def test_signed_distance_matches_sphere(posed_sphere):
    pose, em = posed_sphere
    x = pose.apply(np.random.default_rng(0).uniform(-1.2, 1.2, (500, 3)))
    sdf, closest, _ = em.signed_distance(x)
    true = pose.s * (np.linalg.norm(pose.local(x), axis=1) - 0.7)
    assert np.max(np.abs(sdf - true)) < 1e-3 * em.size  # facet error of a 5k-face icosphere
    # The closest point lies on the surface, at distance |sdf| from x.
    assert np.allclose(np.linalg.norm(x - closest, axis=1), np.abs(sdf), atol=1e-9 * em.size)
    assert np.allclose(em.unsigned_distance(closest)[0], 0.0, atol=1e-9 * em.size)


def test_medial_interior_sphere_is_radius(posed_sphere):
    pose, em = posed_sphere
    x = pose.apply(interior_points(150, 3, lambda p: np.linalg.norm(p, axis=1) - 0.69, -0.7, 0.7))
    M, center, inside = em.medial_field(x)
    assert inside.all()
    err = np.abs(M - pose.s * 0.7) / em.size
    assert np.percentile(err, 95) <= 1e-3 and err.max() <= 2.5e-3, (np.percentile(err, 95), err.max())
    # Every interior spoke of a sphere runs through its centre.
    assert np.percentile(np.linalg.norm(center - pose.t, axis=1), 95) < 3e-3 * em.size


def test_medial_exterior_sphere_is_unbounded_or_capped(posed_sphere):
    pose, em = posed_sphere
    x = pose.apply(np.random.default_rng(4).normal(size=(100, 3)) * 1.5)
    x = x[np.linalg.norm(pose.local(x), axis=1) > 0.75]
    M, center, inside = em.medial_field(x)
    assert not inside.any() and np.all(np.isinf(M)) and np.all(np.isinf(center))
    Mc, _, _ = em.medial_field(x, cap=2.5)
    assert np.all(Mc == 2.5)


def test_medial_interior_torus_is_tube_radius(posed_torus):
    pose, em = posed_torus
    x_local = interior_points(200, 5, lambda p: np.hypot(np.hypot(p[:, 0], p[:, 1]) - 1.0, p[:, 2]) - 0.29, -1.3, 1.3)
    M, _, inside = em.medial_field(pose.apply(x_local))
    assert inside.all()
    err = np.abs(M - pose.s * 0.3) / em.size
    assert np.percentile(err, 95) <= 1e-3 and err.max() <= 2e-3, (np.percentile(err, 95), err.max())


def smooth_torus_exterior_m(x_local, R=1.0, r=0.3):
    """Closed-form M⁺ of a torus: finite only on spokes towards the axis, where it is the spoke's length to it."""
    rho = np.hypot(x_local[:, 0], x_local[:, 1])
    q = np.stack([rho - R, x_local[:, 2]], axis=1)  # meridional plane, tube centre at the origin
    u = q / np.linalg.norm(q, axis=1, keepdims=True)
    rho_p = R + r * u[:, 0]
    with np.errstate(divide="ignore"):
        return np.where(u[:, 0] < -1e-9, rho_p / -u[:, 0], np.inf)


def test_medial_exterior_torus_on_spokes_to_axis(posed_torus):
    pose, em = posed_torus
    rng = np.random.default_rng(6)
    x_local = rng.uniform(-1.4, 1.4, (600, 3)) * np.array([1, 1, 0.4])
    tube = np.hypot(np.hypot(x_local[:, 0], x_local[:, 1]) - 1.0, x_local[:, 2]) - 0.3
    x_local = x_local[tube > 0.01]
    truth = smooth_torus_exterior_m(x_local) * pose.s
    M, _, inside = em.medial_field(pose.apply(x_local))
    assert not inside.any()
    # Steep spokes towards the axis (within ~45° of it, spoke length < 1.1 R): finite, and equal to the
    # closed form. Shallower spokes are finite too, but their error grows (BUILD_NOTES.md has the table).
    steep = np.isfinite(truth) & (truth < 1.1 * pose.s)
    err = np.abs(M[steep] - truth[steep]) / em.size
    assert steep.sum() > 50 and np.median(err) < 4e-3 and np.percentile(err, 90) < 1.2e-2, (np.median(err), np.percentile(err, 90))
    assert np.all(np.isfinite(M[np.isfinite(truth) & (truth < 2.0 * pose.s)]))
    # Away from the axis (outer half of the tube) the spoke never meets the medial axis.
    away = np.hypot(x_local[:, 0], x_local[:, 1]) > 1.05
    assert away.sum() > 50 and np.all(np.isinf(M[away]))


def test_medial_interior_capsule_is_radius():
    pose = Pose(7, 2.2)
    em = ExactMesh(pose.mesh(trimesh.creation.capsule(height=1.0, radius=0.25, count=[64, 64])))
    seg = lambda p: np.linalg.norm(p - np.clip(p[:, 2:3], -0.5, 0.5) * np.array([0, 0, 1.0]), axis=1) - 0.245
    x = pose.apply(interior_points(150, 8, seg, -0.8, 0.8))
    M, _, inside = em.medial_field(x)
    assert inside.all()
    err = np.abs(M - pose.s * 0.25) / em.size
    assert np.percentile(err, 95) <= 1e-3, np.percentile(err, 95)


def test_medial_field_is_maximal_and_inscribed(posed_torus):
    """M ≥ |Φ| and the medial ball is empty: dist(centre) ≈ M (the definition, independent of closed forms)."""
    pose, em = posed_torus
    x = pose.apply(np.random.default_rng(9).uniform(-1.3, 1.3, (300, 3)) * np.array([1, 1, 0.5]))
    sdf, _, _ = em.signed_distance(x)
    M, center, _ = em.medial_field(x)
    assert np.all(M >= np.abs(sdf) - 1e-12)
    fin = np.isfinite(M)
    d_center, _, _ = em.unsigned_distance(center[fin])
    assert np.all(d_center >= M[fin] - 2e-3 * em.size)
    assert np.percentile(np.abs(d_center - M[fin]), 90) < 2e-3 * em.size


@pytest.mark.parametrize("seed", [0, 1])
def test_backface_distance_matches_bruteforce_posed_torus(posed_torus, seed):
    pose, em = posed_torus
    x = pose.apply(np.random.default_rng(seed).uniform(-1.6, 1.6, (150, 3)))
    fast = em.backface_distance(x)
    brute = backface_distance_bruteforce(em.mesh, x)
    assert np.max(np.abs(fast - brute)) <= 1e-6 * em.size


def test_backface_distance_properties_and_sphere_tangent_length(posed_sphere):
    pose, em = posed_sphere
    x = pose.apply(np.random.default_rng(10).uniform(-1.5, 1.5, (2000, 3)))
    sdf, _, _ = em.signed_distance(x)
    b = em.backface_distance(x)
    assert np.array_equal(b[sdf < 0], sdf[sdf < 0])  # inside, b = Φ
    assert np.all(b[sdf > 0] >= sdf[sdf > 0] - 1e-9)  # outside, b ≥ Φ
    # Far from the surface the faceted BDF approaches the sphere's tangent length sqrt(D² − R²).
    D = np.linalg.norm(pose.local(x), axis=1) * pose.s
    far = D > 1.3 * pose.s * 0.7
    tangent = np.sqrt(D[far] ** 2 - (pose.s * 0.7) ** 2)
    # (the faceted silhouette sits up to sqrt(2·D·δ) from the smooth one, δ the facet sag)
    assert np.max(np.abs(b[far] - tangent)) < 3e-2 * em.size


def test_backface_distance_bunny_matches_bruteforce():
    mesh, _ = load_normalized_mesh(shared_mesh("bunny_2k.ply"))
    em = ExactMesh(mesh)
    x = np.random.default_rng(11).uniform(-0.7, 0.7, (200, 3))
    assert np.max(np.abs(em.backface_distance(x) - backface_distance_bruteforce(mesh, x))) <= 1e-6


def test_chunked_queries_equal_unchunked(posed_torus, monkeypatch):
    pose, em = posed_torus
    x = pose.apply(np.random.default_rng(12).uniform(-1.5, 1.5, (700, 3)))
    ref = [em.signed_distance(x)[0], em.medial_field(x)[0], em.backface_distance(x)]
    monkeypatch.setattr(exact_mod, "POINT_CHUNK", 64)
    monkeypatch.setattr(exact_mod, "BACKFACE_CHUNK", 128)
    got = [em.signed_distance(x)[0], em.medial_field(x)[0], em.backface_distance(x)]
    for a, b in zip(ref, got):
        np.testing.assert_array_equal(a, b)


def test_ray_first_hit_matches_sphere(posed_sphere):
    pose, em = posed_sphere
    rng = np.random.default_rng(13)
    o_local = rng.normal(size=(400, 3))
    o_local *= 2.0 / np.linalg.norm(o_local, axis=1, keepdims=True)
    d_local = -o_local / 2.0 + rng.normal(size=(400, 3)) * 0.25
    d_local /= np.linalg.norm(d_local, axis=1, keepdims=True)
    t, hit, face = em.ray_first_hit(pose.apply(o_local), d_local @ pose.R.T)
    b = np.einsum("nd,nd->n", o_local, d_local)
    disc = b**2 - (4.0 - 0.7**2)
    true_hit = disc > 0
    t_true = (-b - np.sqrt(np.maximum(disc, 0))) * pose.s
    clear = np.abs(disc) > 0.02  # grazing rays may hit or miss the facets
    assert np.array_equal(hit[clear], true_hit[clear])
    both = hit & true_hit & clear
    assert np.max(np.abs(t[both] - t_true[both])) < 3e-3 * em.size  # facet sag
    assert np.all(np.isinf(t[~hit])) and np.all(face[~hit] == -1)


def test_surface_samples_lie_on_surface_with_outward_normals(posed_sphere):
    pose, em = posed_sphere
    p, n = em.sample_surface(1000, seed=0)
    assert np.max(np.abs(em.unsigned_distance(p)[0])) < 1e-9 * em.size
    radial = pose.local(p) / np.linalg.norm(pose.local(p), axis=1, keepdims=True)
    assert np.min(np.einsum("nd,nd->n", n @ pose.R, radial)) > np.cos(np.deg2rad(2.0))
    p2, _ = em.sample_surface(1000, seed=0)
    np.testing.assert_array_equal(p, p2)  # seeded


def _box_faces_removed(k):
    tm = trimesh.creation.box(extents=(1, 1, 1))
    tm = trimesh.Trimesh(tm.vertices, tm.faces[k:], process=False)
    return tm


def test_open_mesh_warns_and_keeps_sign(tmp_path):
    from dmf.geometry.mesh import load_mesh

    path = tmp_path / "open_box.obj"
    _box_faces_removed(1).export(path)
    with pytest.warns(MeshWarning, match="not watertight"):
        mesh = load_mesh(path)
    em = ExactMesh(mesh)
    x = np.random.default_rng(14).uniform(-0.45, 0.45, (200, 3))
    sdf, _, _ = em.signed_distance(np.concatenate([x, x * 3.0]))
    assert np.all(sdf[:200] < 0) and np.all(sdf[200:][np.max(np.abs(x * 3), axis=1) > 0.55] > 0)


def test_inconsistent_winding_warns_and_keeps_sign(tmp_path):
    from dmf.geometry.mesh import load_mesh

    tm = trimesh.creation.icosphere(subdivisions=2)
    faces = np.asarray(tm.faces).copy()
    faces[::3] = faces[::3, ::-1]
    path = tmp_path / "flipped.ply"
    trimesh.Trimesh(tm.vertices, faces, process=False).export(path)
    with pytest.warns(MeshWarning, match="inconsistent winding"):
        mesh = load_mesh(path)
    em = ExactMesh(mesh)
    x = np.random.default_rng(15).normal(size=(300, 3))
    r = np.linalg.norm(x, axis=1)
    keep = np.abs(r - 1.0) > 0.05
    sdf, _, _ = em.signed_distance(x[keep])
    assert np.array_equal(sdf < 0, r[keep] < 1.0)
