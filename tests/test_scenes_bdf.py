"""dmf.geometry.scenes.bdf_scenes: the lattice of spheres in closed form, and the lower-bound Φ and conservative b of
the gears and the mountain against marching-cubes meshes with a numpy per-face BDF."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.ndimage
import skimage.measure
from scenes_testing import brute_bdf_outside, f32, outward, points_around

from dmf.geometry import scenes
from dmf.geometry.scenes.bdf_scenes import octave_bounds

# ----------------------------------------------------------------------------------------------------------------
# gears and mountain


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
    bounds = octave_bounds()
    assert np.abs(H).max() <= sum(a for a, _, _ in bounds)
    assert np.linalg.norm(grad, axis=-1).max() <= sum(gi for _, gi, _ in bounds)
    assert H.std() > 0.05  # a terrain, not a plane
    # the surface z = H(x, y) is the zero set inside the column
    inner = xy * 0.99
    surface = jnp.concatenate([inner, scenes.mountain_height(inner)[:, None]], axis=-1)
    assert np.abs(np.asarray(scenes.get_scene("mountain").sdf(surface))).max() < 1e-5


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
