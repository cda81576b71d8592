"""MFAO closed forms, the embree reference against uniform-hemisphere visibility, SSAO on a corner, the
calibration's fit and the metrics. The `dmf ao` pipeline (whole views) is tested in test_ao_views.py."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from dmf.apps import ambient_occlusion as ao
from dmf.fields import field_from_scene
from dmf.geometry import scenes
from dmf.geometry.exact import ExactMesh
from dmf.geometry.mesh import mesh_from_trimesh
from dmf.render.camera import camera_rays, look_at


def test_mfao_is_the_formula_and_monotone_in_m(key):
    m = jnp.sort(jax.random.uniform(key, (200,), jnp.float32, 0.0, 0.5))
    c = ao.RELEASE_CONSTANTS
    v = np.asarray(ao.mfao(m, c.a, c.p, c.bias, c.floor))
    expected = np.clip(c.a * (np.asarray(m, np.float64) + c.bias) ** c.p, c.floor, 1.0)
    np.testing.assert_allclose(v, expected, rtol=1e-5)
    assert np.all(np.diff(v) >= 0)
    # Strictly increasing between the floor and the saturation; a larger M never darkens.
    low = ao.mfao(m, 1.0, 0.5, 0.0, 0.0)
    assert np.all(np.diff(np.asarray(low)) > 0)
    assert float(ao.mfao(jnp.float32(jnp.inf), c.a, c.p, c.bias, c.floor)) == 1.0
    assert float(ao.mfao(jnp.float32(0.0), 1.0, 0.3, 0.0, 0.05)) == pytest.approx(0.05)


def test_mfao_at_a_torus_follows_its_closed_form_medial_field():
    R, r = 0.35, 0.12
    field = field_from_scene(scenes.torus(R, r))
    c = ao.AOConstants(a=1.5, p=0.3, epsilon=0.01)
    # Inner equator (normal towards the axis): M⁺ = the distance from the surface to the axis, R − r.
    # Outer equator: the spoke never meets the medial axis, M⁺ = ∞, nothing occludes.
    pos = jnp.asarray([[R - r, 0.0, 0.0], [R + r, 0.0, 0.0], [0.0, -(R - r), 0.0]], jnp.float32)
    nrm = jnp.asarray([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], jnp.float32)
    v = np.asarray(ao.mfao_at(field, None, pos, nrm, constants=c))
    inner = min(1.0, 1.5 * (R - r + c.bias) ** 0.3)
    np.testing.assert_allclose(v, [inner, 1.0, inner], rtol=1e-4)
    assert inner < 1.0
    # It is jit-able with the field static and the constants as plain numbers.
    v_jit = jax.jit(lambda p, n: ao.mfao_at(field, None, p, n, constants=c))(pos, nrm)
    np.testing.assert_allclose(np.asarray(v_jit), v, rtol=1e-6)


def _floor_and_wall():
    floor = trimesh.creation.box(extents=(4.0, 0.2, 4.0))
    floor.apply_translation((0.0, -0.1, 0.0))
    wall = trimesh.creation.box(extents=(0.2, 2.0, 4.0))
    wall.apply_translation((-0.1, 1.0, 0.0))
    return ExactMesh(mesh_from_trimesh(trimesh.util.concatenate([floor, wall])))


def test_reference_ao_is_uniform_hemisphere_visibility():
    exact = _floor_and_wall()
    # On the floor at the foot of a (10× larger) wall, facing up: the wall blocks half the hemisphere.
    # Far from it, and on top of the wall, the hemisphere is open. Uniform sampling: σ ≈ 0.5/√n.
    pts = np.array([[0.02, 0.0, 0.0], [1.9, 0.0, 1.9], [-0.1, 2.0, 0.0]])
    _, _, face = exact.unsigned_distance(pts)
    vis = ao.reference_ao(exact, pts, face, samples=1024)
    assert vis[0] == pytest.approx(0.5, abs=0.08)
    assert vis[1] > 0.8
    assert vis[2] == pytest.approx(1.0, abs=1e-9)
    assert ao.reference_ao(exact, np.zeros((0, 3)), np.zeros(0, np.int64)).shape == (0,)


def _corner_gbuffer(cam, with_wall=True):
    """Closed-form G-buffer of the floor y = 0 (x > 0) meeting the wall x = 0 (y < 2): the first of the two
    planes each camera ray meets, with its normal."""
    o, d = (np.asarray(v, np.float64) for v in camera_rays(cam))
    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = np.where(d[:, 1] < 0, -o[:, 1] / d[:, 1], np.inf)
        t_wall = np.where(d[:, 0] < 0, -o[:, 0] / d[:, 0], np.inf)
    t_floor = np.where((o[:, 0] + t_floor * d[:, 0]) >= 0, t_floor, np.inf)
    t_wall = np.where(((o[:, 1] + t_wall * d[:, 1]) <= 2.0) & with_wall, t_wall, np.inf)
    wall = t_wall < t_floor
    t = np.minimum(t_floor, t_wall)
    pos = o + np.where(np.isfinite(t), t, 0.0)[:, None] * d
    nrm = np.where(wall[:, None], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    h, w = cam.height, cam.width
    return (jnp.asarray(pos.reshape(h, w, 3), jnp.float32), jnp.asarray(nrm.reshape(h, w, 3), jnp.float32),
            jnp.asarray(np.isfinite(t).reshape(h, w)), pos, wall)


def test_ssao_and_reference_darken_the_corner(key):
    """A floor meeting a wall, seen from above: both AO estimates are darker at the foot of the wall than
    out on the floor, and SSAO leaves an open plane unoccluded."""
    exact = _floor_and_wall()
    cam = look_at((0.8, 1.2, 0.0), (0.5, 0.0, 0.0), up=(0.0, 0.0, -1.0), fov_degrees=60.0, width=32)
    pos, nrm, hit, pos_np, wall = _corner_gbuffer(cam)
    assert bool(jnp.all(hit))
    ss = np.asarray(ao.ssao(pos, nrm, hit, cam, key, radius=0.3)).reshape(-1)
    _, _, face = exact.unsigned_distance(pos_np)
    ref = ao.reference_ao(exact, pos_np, face, samples=128)
    x = pos_np[:, 0]
    near, far = ~wall & (x < 0.15), ~wall & (x > 0.7)
    assert near.sum() > 5 and far.sum() > 5
    for name, v in (("ssao", ss), ("reference", ref)):
        assert v[near].mean() < v[far].mean() - 0.1, name
        assert np.all((v >= 0) & (v <= 1)), name
    # The floor alone: SSAO sees an open plane.
    pos_f, nrm_f, hit_f, _, _ = _corner_gbuffer(cam, with_wall=False)
    open_ss = ao.ssao(pos_f, nrm_f, hit_f, cam, key, radius=0.3)
    assert float(jnp.min(open_ss)) > 0.95


def test_metrics_and_view_consistency(key):
    ref = np.asarray(jax.random.uniform(key, (16, 16)))
    mask = np.ones((16, 16), bool)
    same = ao.image_metrics(ref, ref, mask)
    assert same["mae"] == 0 and same["ssim"] == pytest.approx(1.0) and same["pearson"] == pytest.approx(1.0)
    worse = ao.image_metrics(np.clip(ref + 0.2, 0, 1), ref, mask)
    assert worse["mae"] > 0.1 and worse["ssim"] < 1.0
    # A view-independent AO (a function of position) is consistent between views; per-pixel noise is not.
    cams = [look_at((0.0, 1.0, 0.0), (0.0, 0.0, 0.0), up=(0.0, 0.0, -1.0), width=16),
            look_at((0.1, 1.0, 0.0), (0.0, 0.0, 0.0), up=(0.0, 0.0, -1.0), width=16)]
    pos, hits = [], []
    for cam in cams:
        o, d = (np.asarray(v, np.float64) for v in camera_rays(cam))
        t = -o[:, 1] / d[:, 1]
        pos.append((o + t[:, None] * d).reshape(16, 16, 3))
        hits.append(np.ones((16, 16), bool))
    f = [0.5 + 0.5 * np.sin(3 * p[..., 0]) for p in pos]
    c = ao.view_consistency(f[0], pos[0], hits[0], f[1], pos[1], hits[1], cams[1], tolerance=0.05)
    noise = [np.asarray(jax.random.uniform(k, (16, 16))) for k in jax.random.split(key)]
    n = ao.view_consistency(noise[0], pos[0], hits[0], noise[1], pos[1], hits[1], cams[1], tolerance=0.05)
    assert c["points"] > 100 and c["mean_abs_difference"] < 0.05 < n["mean_abs_difference"]


def test_fit_recovers_constants_and_reports_the_release(key):
    m = np.asarray(jax.random.uniform(key, (2000,), jnp.float32, 0.0, 0.6), np.float64)
    truth = ao.AOConstants(1.3, 0.4, 0.01)
    ref = np.asarray(ao.mfao(jnp.asarray(m, jnp.float32), truth.a, truth.p, truth.bias, truth.floor), np.float64)
    fitted, report = ao.fit_constants({0.01: m, 0.02: m * 1.5 + 0.1}, ref)
    assert fitted.epsilon == 0.01
    assert fitted.a == pytest.approx(1.3, rel=0.02) and fitted.p == pytest.approx(0.4, abs=0.01)
    assert len(report["candidates"]) == 2
