"""dmf.geometry.scenes.primitives against brute force: fine trimesh meshes with libigl / a numpy per-face BDF, the
closed-form medial fields against their defining properties and spoke bisection, and `Scene` under jit."""
import igl
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from scenes_testing import brute_bdf_outside, f32, outward, points_around

from dmf.errors import DmfInputError
from dmf.geometry import scenes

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


def edge_length(V: np.ndarray, F: np.ndarray, percentile: float) -> float:
    tri = V[F]
    lengths = np.concatenate([np.linalg.norm(tri[:, i] - tri[:, (i + 1) % 3], axis=-1) for i in range(3)])
    return float(np.percentile(lengths, percentile))


def facet_error(scene, V, F) -> float:
    """How far the facets stray from the true surface: |Φ| at face centroids (the vertices lie on it)."""
    centroids = V[F].mean(axis=1)
    return float(np.abs(np.asarray(scene.sdf(jnp.asarray(centroids, jnp.float32)))).max())


# meshes of the primitives, built by trimesh (independent of dmf.geometry.scenes) and posed the same way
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
# types and arguments


@pytest.mark.parametrize(
    "call",
    [
        lambda: scenes.sphere(-1.0),
        lambda: scenes.torus(0.3, 0.5),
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
