"""dmf.scenes against brute force: fine meshes with libigl / a numpy per-face BDF, closed forms, bisection."""
import igl
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.ndimage
import skimage.measure
import trimesh

from dmf import scenes
from dmf.errors import DmfInputError


# ----------------------------------------------------------------------------------------------------------------
# helpers


def random_rotation(seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


POSE = dict(rotation=random_rotation(0), translation=(0.3, -0.2, 0.15), scale=1.7)


def pose_mesh(mesh: trimesh.Trimesh, rotation, translation, scale):
    V = scale * np.asarray(mesh.vertices) @ np.asarray(rotation).T + np.asarray(translation)
    return np.ascontiguousarray(V, dtype=np.float64), np.ascontiguousarray(mesh.faces, dtype=np.int64)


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
    """ALGORITHMS.md §3 on a mesh, for points outside: a face counts iff p is on the inner side of (or on) its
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


def edge_length(V: np.ndarray, F: np.ndarray, percentile: float) -> float:
    tri = V[F]
    lengths = np.concatenate([np.linalg.norm(tri[:, i] - tri[:, (i + 1) % 3], axis=-1) for i in range(3)])
    return float(np.percentile(lengths, percentile))


def facet_error(scene, V, F) -> float:
    """How far the facets stray from the true surface: |Φ| at face centroids (the vertices lie on it)."""
    centroids = V[F].mean(axis=1)
    return float(np.abs(np.asarray(scene.sdf(jnp.asarray(centroids, jnp.float32)))).max())


def f32(x):
    return jnp.asarray(x, dtype=jnp.float32)


def outward(V, F):
    """Orient a closed mesh outwards (positive signed volume)."""
    tri = V[F]
    volume = np.einsum("fk,fk->f", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6
    return (F if volume > 0 else F[:, ::-1]).copy()


# meshes of the primitives, built by trimesh (independent of dmf.scenes) and posed the same way
PRIMITIVES = {
    "sphere": (lambda: scenes.sphere(0.8), lambda: trimesh.creation.icosphere(subdivisions=5, radius=0.8)),
    "box": (lambda: scenes.box((0.5, 0.3, 0.7)), lambda: trimesh.creation.box(extents=(1.0, 0.6, 1.4))),
    "torus": (
        lambda: scenes.torus(0.7, 0.25),
        lambda: trimesh.creation.torus(0.7, 0.25, major_sections=160, minor_sections=64),
    ),
    "capsule": (
        lambda: scenes.capsule(0.4, 0.3),
        lambda: trimesh.creation.capsule(height=0.8, radius=0.3, count=[64, 64]),
    ),
}


def posed(name):
    make_scene, make_mesh = PRIMITIVES[name]
    scene = scenes.transform(make_scene(), **POSE)
    V, F = pose_mesh(make_mesh(), **POSE)
    return scene, V, outward(V, F)


# ----------------------------------------------------------------------------------------------------------------
# registry and types


def test_registry_has_the_required_scenes():
    for name in ("sphere", "box", "torus", "capsule", "spheres", "gears", "mountain"):
        scene = scenes.get_scene(name)
        assert scene.name == name and scene is scenes.get_scene(name)
        hash(scene)
        for bound in scene.bounds:
            assert len(bound) == 3 and all(type(v) is float for v in bound)


def test_unknown_scene_raises_input_error():
    with pytest.raises(DmfInputError, match="unknown scene 'teapot'; choose from .*sphere"):
        scenes.get_scene("teapot")


@pytest.mark.parametrize(
    "call",
    [
        lambda: scenes.sphere(-1.0),
        lambda: scenes.torus(0.3, 0.5),
        lambda: scenes.transform(scenes.sphere(), rotation=np.ones((3, 3))),
        lambda: scenes.transform(scenes.sphere(), scale=0.0),
        lambda: scenes.union(),
        lambda: scenes.sphere().sdf(jnp.zeros((4, 2))),
    ],
)
def test_bad_arguments_raise_input_error(call):
    with pytest.raises(DmfInputError):
        call()


def test_scene_is_a_static_jit_argument_and_fields_batch():
    traced = jax.jit(lambda scene, x: scene.sdf(x), static_argnums=0)
    x = f32(points_around(scenes.get_scene("torus"), 24, 0)).reshape(2, 3, 4, 3)
    for name in ("box", "torus"):
        scene = scenes.get_scene(name)
        phi = traced(scene, x)
        assert phi.shape == (2, 3, 4) and phi.dtype == jnp.float32
        assert scene.bdf(x).shape == (2, 3, 4)
        np.testing.assert_allclose(np.asarray(jax.vmap(scene.sdf)(x.reshape(-1, 3))), np.asarray(phi).ravel(),
                                   rtol=1e-6, atol=1e-6)
        value, grad = scenes.sdf_and_grad(scene, x)
        assert value.shape == (2, 3, 4) and grad.shape == (2, 3, 4, 3)
        assert np.all(np.isfinite(np.asarray(grad)))


def test_bounds_contain_every_solid():
    for name in scenes.SCENES:
        scene = scenes.get_scene(name)
        lo, hi = np.asarray(scene.bounds[0]), np.asarray(scene.bounds[1])
        x = points_around(scene, 4000, 1, margin=0.5)
        outside_box = np.any((x < lo - 1e-4) | (x > hi + 1e-4), axis=1)
        phi = np.asarray(scene.sdf(f32(x)))
        assert np.all(phi[outside_box] > 0), name
        assert np.any(phi < 0), name


# ----------------------------------------------------------------------------------------------------------------
# signed distance


@pytest.mark.parametrize("name", sorted(PRIMITIVES))
def test_sdf_matches_libigl_on_posed_mesh(name):
    scene, V, F = posed(name)
    assert np.abs(np.asarray(scene.sdf(f32(V)))).max() < 1e-5 * POSE["scale"] + 1e-5
    tol = 1.5 * facet_error(scene, V, F) + 2e-6
    x = points_around(scene, 1500, 2)
    S, _, _, _ = igl.signed_distance(np.ascontiguousarray(x), V, F)
    phi = np.asarray(scene.sdf(f32(x)), dtype=np.float64)
    assert np.all(np.sign(phi[np.abs(S) > tol]) == np.sign(S[np.abs(S) > tol]))
    np.testing.assert_allclose(phi, S, atol=tol)


@pytest.mark.parametrize("name", ["sphere", "box", "torus", "capsule", "spheres"])
def test_exact_sdfs_are_eikonal(name):
    scene = scenes.transform(scenes.get_scene(name), **POSE)
    x = points_around(scene, 2000, 3)
    phi, grad = scenes.sdf_and_grad(scene, f32(x))
    keep = np.abs(np.asarray(phi)) > 1e-3  # off the medial axis of the box almost surely
    np.testing.assert_allclose(np.linalg.norm(np.asarray(grad), axis=-1)[keep], 1.0, atol=1e-4)


@pytest.mark.parametrize("name", ["gears", "mountain"])
def test_lower_bound_sdfs_are_1_lipschitz(name):
    scene = scenes.get_scene(name)
    x = points_around(scene, 2000, 4)
    _, grad = scenes.sdf_and_grad(scene, f32(x))
    assert np.linalg.norm(np.asarray(grad), axis=-1).max() <= 1.0 + 1e-4


def test_mountain_noise_constants_bound_the_terrain():
    """The bounds that make Φ and b safe: ‖∇H‖ ≤ ΣG_i and |H| ≤ ΣA_i, checked on a dense grid by autodiff."""
    g = np.linspace(-2.0, 2.0, 121, dtype=np.float32)
    xy = jnp.stack(jnp.meshgrid(f32(g), f32(g), indexing="ij"), axis=-1).reshape(-1, 2)
    H = np.asarray(scenes.mountain_height(xy))
    grad = np.asarray(jax.vmap(jax.grad(lambda p: scenes.mountain_height(p)))(xy))
    bounds = scenes._octave_bounds()
    assert np.abs(H).max() <= sum(a for a, _, _ in bounds)
    assert np.linalg.norm(grad, axis=-1).max() <= sum(gi for _, gi, _ in bounds)
    assert H.std() > 0.05  # a terrain, not a plane
    # the surface z = H(x, y) is the zero set inside the column
    inner = xy * 0.99
    surface = jnp.concatenate([inner, scenes.mountain_height(inner)[:, None]], axis=-1)
    assert np.abs(np.asarray(scenes.get_scene("mountain").sdf(surface))).max() < 1e-5


# ----------------------------------------------------------------------------------------------------------------
# backface distance


@pytest.mark.parametrize("name", sorted(PRIMITIVES))
def test_exact_bdf_matches_per_face_brute_force(name):
    scene, V, F = posed(name)
    assert scene.bdf_exact
    x = points_around(scene, 300, 5)
    phi = np.asarray(scene.sdf(f32(x)))
    b = np.asarray(scene.bdf(f32(x)))
    inside = phi < 0
    np.testing.assert_array_equal(b[inside], phi[inside])
    out = x[~inside][:120]
    brute = brute_bdf_outside(out, V, F)
    # The box mesh is exact. Elsewhere the counting region's rim is jagged by one facet across the curved
    # direction; the capsule's few long cylinder edges run along its flat direction, hence a percentile.
    tol = 1e-4 if name == "box" else 1.2 * edge_length(V, F, 90)
    np.testing.assert_allclose(b[~inside][:120], brute, atol=tol)
    assert np.mean(brute > phi[~inside][:120] + 3 * tol) > 0.3  # b really differs from Φ here


def test_disjoint_union_of_spheres_bdf_is_exact():
    a = scenes.transform(scenes.sphere(0.5), translation=(-0.7, 0.0, 0.1))
    c = scenes.transform(scenes.sphere(0.3), translation=(0.6, 0.4, -0.2))
    both = scenes.union(a, c, disjoint=True)
    assert both.bdf_exact and not scenes.union(a, c).bdf_exact
    x = f32(points_around(both, 500, 6))
    phi = np.asarray(both.sdf(x))
    np.testing.assert_allclose(phi, np.minimum(np.asarray(a.sdf(x)), np.asarray(c.sdf(x))), atol=1e-6)
    centres = np.array([[-0.7, 0.0, 0.1], [0.6, 0.4, -0.2]])
    radii = np.array([0.5, 0.3])
    D = np.linalg.norm(np.asarray(x, np.float64)[:, None, :] - centres[None], axis=-1)
    tangent = np.sqrt(np.maximum(D**2 - radii**2, 0)).min(axis=1)
    out = phi > 0
    np.testing.assert_allclose(np.asarray(both.bdf(x))[out], tangent[out], rtol=1e-5, atol=1e-5)


def csg_mesh(scene, spacing: float):
    lo = np.asarray(scene.bounds[0]) - 3 * spacing
    hi = np.asarray(scene.bounds[1]) + 3 * spacing
    axes = [np.arange(lo[i], hi[i] + spacing, spacing, dtype=np.float32) for i in range(3)]
    grid = jnp.stack(jnp.meshgrid(*map(f32, axes), indexing="ij"), axis=-1)
    phi = np.array(jax.jit(scene.sdf)(grid))
    V, F, _, _ = skimage.measure.marching_cubes(phi, 0.0, spacing=(spacing,) * 3, allow_degenerate=False)
    V = np.ascontiguousarray(V + lo, dtype=np.float64)
    return V, outward(V, np.ascontiguousarray(F, dtype=np.int64))


@pytest.mark.parametrize("name,spacing", [("gears", 0.025), ("mountain", 0.04)])
def test_conservative_bdf_never_exceeds_brute_force(name, spacing):
    scene = scenes.get_scene(name)
    assert not scene.bdf_exact
    V, F = csg_mesh(scene, spacing)
    x = points_around(scene, 400, 7, margin=0.15)
    phi = np.asarray(scene.sdf(f32(x)))
    b = np.asarray(scene.bdf(f32(x)))
    inside = phi < 0
    # sdf and bdf are separately compiled programs: allow float rounding between their copies of Φ
    np.testing.assert_allclose(b[inside], phi[inside], atol=1e-6)
    assert np.all(b >= phi - 1e-6)
    out = np.flatnonzero(~inside)[:32]
    # Marching cubes rounds the sharp edges by about a cell, and a rounded edge has a tangent plane through
    # almost any p, so its facets would count where the sharp edge's faces do not. The per-face test therefore
    # takes each facet's normal from the true shape: ∇Φ at its centroid (which the rounding puts just inside,
    # where ∇Φ is the normal of the nearest true face). The distances are still to the facets.
    # (Central differences in one batched call: cheaper to compile than the autodiff gradient at this size.)
    centroids = V[F].mean(axis=1)
    h = 1e-3
    offsets = h * np.concatenate([np.eye(3), -np.eye(3)])
    values = np.asarray(scene.sdf(f32(centroids[None] + offsets[:, None, :])), np.float64)
    normal = (values[:3] - values[3:]).T / (2 * h)
    brute = brute_bdf_outside(x[out], V, F, normal=normal)
    tol = 2.0 * spacing
    assert np.all(b[out] <= brute + tol), np.max(b[out] - brute)
    assert np.all(brute >= phi[out] - tol)
    # the bound is worth having: above Φ on average (gears: b ≈ brute force, which is ≈ 1.16 Φ on these points)
    assert np.mean(b[out] / phi[out]) > 1.1


# ----------------------------------------------------------------------------------------------------------------
# medial field


def medial_projection(scene, x):
    phi, grad = scenes.sdf_and_grad(scene, x)
    M = scene.medial(x)
    n = grad / jnp.linalg.norm(grad, axis=-1, keepdims=True)
    step = (jnp.maximum(M, jnp.abs(phi)) - jnp.abs(phi)) * jnp.sign(phi)
    return np.asarray(phi), np.asarray(M), x + step[..., None] * n


MEDIAL_SCENES = {
    "sphere": lambda: scenes.sphere(0.8),
    "capsule": lambda: scenes.capsule(0.4, 0.3),
    "torus": lambda: scenes.torus(0.7, 0.25),
    "spheres": lambda: scenes.get_scene("spheres"),
}


@pytest.mark.parametrize("name", sorted(MEDIAL_SCENES))
def test_medial_closed_form_is_maximal_and_inscribed(name):
    scene = scenes.transform(MEDIAL_SCENES[name](), **POSE)
    x = f32(points_around(scene, 2000, 8))
    phi, M, c = medial_projection(scene, x)
    keep = np.abs(phi) > 1e-3
    assert np.all(M[keep] >= np.abs(phi[keep]) - 1e-5)
    finite = keep & np.isfinite(M)
    assert finite.sum() > 50
    inscribed = np.abs(np.asarray(scene.sdf(c)))
    np.testing.assert_allclose(inscribed[finite], M[finite], atol=2e-4 * POSE["scale"], rtol=1e-4)
    inner = phi < -1e-3
    assert np.all(np.isfinite(M[inner]))
    if name in ("sphere", "capsule"):
        assert np.all(np.isinf(M[phi > 0]))  # convex: every exterior spoke is unbounded


def spoke_bisection(scene, x, cap: float, tol: float, steps: int = 40):
    """sup r ≤ cap with Φ(p + r·u) ≥ r − tol, p the closest point and u the outward spoke direction."""
    phi, grad = scenes.sdf_and_grad(scene, x)
    u = grad / jnp.linalg.norm(grad, axis=-1, keepdims=True)
    p = x - phi[..., None] * u
    lo, hi = jnp.abs(phi), jnp.full_like(phi, cap)
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        ok = scene.sdf(p + mid[..., None] * u) >= mid - tol
        lo, hi = jnp.where(ok, mid, lo), jnp.where(ok, hi, mid)
    return np.asarray(phi), np.asarray(lo)


@pytest.mark.parametrize("name", ["torus", "spheres"])
def test_exterior_medial_matches_spoke_bisection(name):
    scene = scenes.transform(MEDIAL_SCENES[name](), **POSE)
    x = f32(points_around(scene, 1500, 9))
    cap = 20.0
    phi, r = spoke_bisection(scene, x, cap, tol=1e-4)
    M = np.asarray(scene.medial(x))
    out = phi > 1e-2
    # Spokes nearly parallel to the torus axis have finite but huge M⁺; beyond the cap the bisection saturates.
    below_cap = out & (M < 0.9 * cap)
    assert below_cap.sum() > 100 and (out & np.isinf(M)).sum() > 100
    np.testing.assert_allclose(r[below_cap], M[below_cap], rtol=2e-3, atol=2e-3)
    assert np.all(r[out & (M >= cap)] > 0.99 * cap)


# ----------------------------------------------------------------------------------------------------------------
# the spheres scene


def test_spheres_scene_has_exactly_64_spheres():
    scene = scenes.get_scene("spheres")
    centres = np.array(np.meshgrid(*[np.arange(-2, 2) + 0.5] * 3, indexing="ij")).reshape(3, -1).T
    np.testing.assert_allclose(np.asarray(scene.sdf(f32(centres))), -0.35, atol=1e-6)
    g = np.arange(-2.5, 2.5, 0.04, dtype=np.float32) + 0.02
    grid = jnp.stack(jnp.meshgrid(f32(g), f32(g), f32(g), indexing="ij"), axis=-1)
    _, count = scipy.ndimage.label(np.asarray(scene.sdf(grid)) < 0)
    assert count == 64


def test_spheres_scene_lattice_inside_and_nearest_real_sphere_outside():
    scene = scenes.get_scene("spheres")
    x = np.asarray(jax.random.uniform(jax.random.PRNGKey(0), (4000, 3), minval=-4.0, maxval=4.0), np.float64)
    phi = np.asarray(scene.sdf(f32(x)))
    b = np.asarray(scene.bdf(f32(x)))
    inbox = np.all(np.abs(x) <= 2, axis=1)
    lattice = np.linalg.norm(np.mod(x, 1.0) - 0.5, axis=1) - 0.35
    np.testing.assert_allclose(phi[inbox], lattice[inbox], atol=1e-5)
    centres = np.array(np.meshgrid(*[np.arange(-2, 2) + 0.5] * 3, indexing="ij")).reshape(3, -1).T
    D = np.linalg.norm(x[:, None, :] - centres[None], axis=-1).min(axis=1)
    np.testing.assert_allclose(phi, D - 0.35, atol=1e-5)
    assert np.any(~inbox & (np.abs(lattice - (D - 0.35)) > 0.1))  # the clamp matters out there
    out = phi > 0
    np.testing.assert_allclose(b[out], np.sqrt(D[out] ** 2 - 0.35**2), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(b[~out], phi[~out])
