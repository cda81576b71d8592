"""Discrete grids: trilinear lookup, the outside-box bound, and the conservative BDF correction on a posed mesh."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import shared_mesh

from dmf.fields import grids
from dmf.fields.grids import field_from_grid


def test_trilinear_is_exact_on_affine_functions_and_matches_scipy(key):
    from scipy.interpolate import RegularGridInterpolator

    n = 7
    lo, hi = np.array([-1.0, -0.5, 0.0]), np.array([1.0, 1.5, 3.0])
    pts = grids.grid_points(n, lo, hi)
    affine = pts @ np.array([0.3, -1.2, 0.7]) + 0.25
    x = lo + (hi - lo) * np.asarray(jax.random.uniform(key, (500, 3)), np.float64)
    got = grids.trilinear(jnp.asarray(affine, jnp.float32), jnp.asarray(lo, jnp.float32), jnp.asarray(hi, jnp.float32),
                          jnp.asarray(x, jnp.float32))
    np.testing.assert_allclose(np.asarray(got), x @ np.array([0.3, -1.2, 0.7]) + 0.25, atol=2e-5)
    values = np.asarray(jax.random.normal(jax.random.PRNGKey(1), (n, n, n)), np.float64)
    ref = RegularGridInterpolator([np.linspace(lo[k], hi[k], n) for k in range(3)], values)(x)
    got = grids.trilinear(jnp.asarray(values, jnp.float32), jnp.asarray(lo, jnp.float32), jnp.asarray(hi, jnp.float32),
                          jnp.asarray(x, jnp.float32))
    np.testing.assert_allclose(np.asarray(got), ref, atol=1e-5)


def test_outside_box_bound_never_oversteps(key):
    """A sphere SDF sampled on a box around it: outside the box the field is sqrt(d² + v(c)²), which must lie
    between the distance to the box and the true distance."""
    n, r = 17, 0.5
    lo, hi = np.full(3, -0.8), np.full(3, 0.8)
    sdf = np.linalg.norm(grids.grid_points(n, lo, hi), axis=-1) - r
    params = grids.Grid(*(jnp.asarray(a, jnp.float32) for a in (sdf, lo, hi)))
    u = np.asarray(jax.random.normal(key, (400, 3)), np.float64)
    x = u / np.linalg.norm(u, axis=1, keepdims=True) * np.asarray(jax.random.uniform(key, (400, 1), minval=1.4, maxval=5.0))
    x = x[np.abs(x).max(1) > 0.8]
    got = np.asarray(grids.grid_sdf(params, jnp.asarray(x, jnp.float32)))
    true = np.linalg.norm(x, axis=1) - r
    box = np.linalg.norm(x - np.clip(x, lo, hi), axis=1)
    assert np.all(got <= true + 1e-5) and np.all(got >= box - 1e-5)
    assert np.all(np.isfinite(np.asarray(jax.grad(lambda p: grids.grid_sdf(params, p).sum())(jnp.asarray(x, jnp.float32)))))


@pytest.fixture(scope="module")
def posed_mesh():
    """bunny_2k normalised, then rotated, scaled and moved off the origin."""
    from dmf.geometry.exact import ExactMesh
    from dmf.geometry.mesh import Mesh, load_normalized_mesh

    mesh, _ = load_normalized_mesh(shared_mesh("bunny_2k.ply"))
    q, _ = np.linalg.qr(np.asarray(jax.random.normal(jax.random.PRNGKey(3), (3, 3)), np.float64))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    posed = Mesh(mesh.vertices @ q.T * 1.7 + np.array([0.3, -1.1, 0.6]), mesh.faces)
    return ExactMesh(posed)


@pytest.fixture(scope="module")
def posed_grids(posed_mesh):
    grid, info = grids.mesh_grids(posed_mesh, 28, raw_bdf=True)
    return grid, info


def _cell_samples(grid, cells, per_cell, key):
    n = grid.sdf.shape[0]
    lo, hi = np.asarray(grid.lo, np.float64), np.asarray(grid.hi, np.float64)
    h = (hi - lo) / (n - 1)
    u = np.asarray(jax.random.uniform(key, (len(cells), per_cell, 3)), np.float64)
    # Include the corners and edges of each cell, where trilinear interpolation is most exposed.
    u[:, :8] = np.stack(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij"), -1).reshape(8, 3)
    return (lo + (cells[:, None, :] + u) * h).reshape(-1, 3)


def test_corrected_bdf_never_exceeds_the_true_bdf(posed_mesh, posed_grids, key):
    from dmf.geometry.exact import backface_distance_bruteforce

    grid, info = posed_grids
    n = grid.sdf.shape[0]
    lo, hi = np.asarray(grid.lo, np.float64), np.asarray(grid.hi, np.float64)
    h = (hi - lo) / (n - 1)
    idx = np.stack(np.meshgrid(*[np.arange(n - 1)] * 3, indexing="ij"), -1).reshape(-1, 3)
    phi_c = posed_mesh.signed_distance(lo + (idx + 0.5) * h)[0]
    outside = idx[phi_c >= info["band_tau"]]
    # Cells just outside the band (where the BDF is most discontinuous and the tracer steps most) and random ones.
    near = outside[np.argsort(phi_c[phi_c >= info["band_tau"]])[:150]]
    rand = outside[np.asarray(jax.random.choice(key, len(outside), (100,), replace=False))]
    x = _cell_samples(grid, np.concatenate([near, rand]), 16, jax.random.PRNGKey(5))
    b_interp = np.asarray(grids.grid_bdf(grid, jnp.asarray(x, jnp.float32)), np.float64)
    b_true = posed_mesh.backface_distance(x)
    assert np.all(b_interp <= b_true + 1e-6), (b_interp - b_true).max()
    # The brute-force definition agrees on a subset (it is one libigl query per point).
    sub = slice(0, 600, 3)
    b_brute = backface_distance_bruteforce(posed_mesh.mesh, x[sub])
    assert np.all(b_interp[sub] <= b_brute + 1e-6)
    # The raw (uncorrected) grid does exceed it: the test has teeth.
    b_raw = np.asarray(grids.grid_bdf(grids.with_bdf(grid, grid.bdf_raw), jnp.asarray(x, jnp.float32)))
    assert np.mean(b_raw > b_true + 1e-4) > 0.05
    # And the correction is not just the SDF: at this coarse resolution it keeps a (small) part of the gain.
    phi = posed_mesh.signed_distance(x)[0]
    assert np.mean(b_interp > phi + 0.005) > 0.01


def test_corrected_bdf_equals_the_discrete_sdf_where_the_surface_is(posed_grids):
    """In every cell whose SDF corners change sign, the corrected BDF corners are exactly the SDF corners."""
    grid, _ = posed_grids
    sdf, bdf = np.asarray(grid.sdf), np.asarray(grid.bdf)
    m = sdf.shape[0] - 1
    corners = np.stack([sdf[dx:dx + m, dy:dy + m, dz:dz + m] for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)])
    crossing = (corners.min(0) < 0) & (corners.max(0) > 0)
    assert crossing.sum() > 100
    bcorners = np.stack([bdf[dx:dx + m, dy:dy + m, dz:dz + m] for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)])
    np.testing.assert_array_equal(bcorners[:, crossing], corners[:, crossing])
    # Inside the solid b = Φ: interior corners keep their SDF value, and no corner changes sign.
    np.testing.assert_array_equal(bdf[sdf < 0], sdf[sdf < 0])
    assert np.all(bdf[sdf > 0] > 0)


def test_corrected_bdf_traces_the_discrete_sdf_silhouette_and_normals(posed_grids):
    from dmf.render import render
    from dmf.render.camera import orbit
    from dmf.render.tracers import Tracer

    grid, _ = posed_grids
    centre = (np.asarray(grid.lo) + np.asarray(grid.hi)) / 2
    tracer = dict(epsilon=1e-4, t_max=8.0, max_iterations=300)
    results = {}
    render_jit = jax.jit(render)  # the camera is traced data: the second view reuses each compilation
    for az in (0.0, 140.0):
        cam = orbit(az, 25.0, 4.2, target=tuple(centre), width=48)
        ref = render_jit(field_from_grid("sdf"), grid, cam, Tracer("sphere", **tracer))
        got = render_jit(field_from_grid("bdf"), grid, cam, Tracer("backface", **tracer))
        raw = render_jit(field_from_grid("bdf"), grids.with_bdf(grid, grid.bdf_raw), cam, Tracer("backface", **tracer))
        hs, hb, hr = (np.asarray(im.hit) for im in (ref, got, raw))
        assert 0.1 < hs.mean() < 0.9
        iou = (hs & hb).sum() / (hs | hb).sum()
        both = hs & hb
        cos = np.clip(np.sum(np.asarray(ref.normal)[both] * np.asarray(got.normal)[both], -1), -1, 1)
        results[az] = (iou, np.median(np.degrees(np.arccos(cos))), (hs & hr).sum() / (hs | hr).sum())
    for iou, angle, _ in results.values():
        assert iou >= 0.995 and angle <= 1.0, results
    assert min(r[2] for r in results.values()) < 0.995, results  # the raw BDF does change the silhouette


def test_relaxed_cell_bdf_is_the_exact_bdf_for_a_point_cell_and_shrinks_with_the_cell(posed_mesh, key):
    lo, hi = grids.cubic_bounds(posed_mesh.mesh)
    x = lo + (hi - lo) * np.asarray(jax.random.uniform(key, (400, 3)), np.float64)
    x = x[posed_mesh.signed_distance(x)[0] > 0.05]
    exact = posed_mesh.backface_distance(x)
    point = grids.relaxed_cell_bdf(posed_mesh, x, np.zeros(3))
    np.testing.assert_allclose(point, exact, rtol=1e-5, atol=1e-5)
    wide = grids.relaxed_cell_bdf(posed_mesh, x, np.full(3, 0.05))
    assert np.all(wide <= point + 1e-9) and np.mean(wide < point - 1e-4) > 0.1


def test_with_bdf_gives_only_the_arrays_the_field_reads(posed_grids):
    """The field's params are a pytree of exactly sdf, lo, hi, b and the stacked [b, Φ], whichever b is chosen."""
    grid, _ = posed_grids
    assert grid.bdf_raw is not None and grid.bdf_raw_band is not None
    for b in (grid.bdf, grid.bdf_raw, grid.bdf_raw_band):
        params = grids.with_bdf(grid, b)
        assert params.bdf is b and params.bdf_raw is None and params.bdf_raw_band is None
        assert len(jax.tree_util.tree_leaves(params)) == 5
        np.testing.assert_array_equal(np.asarray(params.bdf_sdf), np.stack([np.asarray(b), np.asarray(grid.sdf)], -1))
    sdf_only = grids.Grid(grid.sdf, grid.lo, grid.hi)
    x = jnp.asarray(np.asarray(grid.lo) + 0.37 * (np.asarray(grid.hi) - np.asarray(grid.lo)), jnp.float32)[None]
    lookup = jax.jit(grids.grid_sdf)
    assert lookup(sdf_only, x) == lookup(grid, x)
    assert field_from_grid("bdf") is field_from_grid("bdf") and field_from_grid("sdf").bdf is None
    with pytest.raises(Exception, match="grid kind"):
        field_from_grid("medial")


def test_a_grid_with_no_outside_cells_keeps_the_discrete_sdf():
    """At 8³ around a small icosphere every cell is in the surface band (τ = 3 cell radii), so the correction
    has nothing to lower; it used to fail reshaping zero cells' sub-cell bounds."""
    import trimesh

    from dmf.geometry.exact import ExactMesh
    from dmf.geometry.mesh import Mesh

    ico = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    grid, info = grids.mesh_grids(ExactMesh(Mesh(np.asarray(ico.vertices), np.asarray(ico.faces))), 8)
    assert info["outside_cells"] == 0
    np.testing.assert_array_equal(np.asarray(grid.bdf), np.asarray(grid.sdf))
