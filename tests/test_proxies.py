"""Furthest sphere sampling against a brute-force eq. 12, a capsule rebuilt from its closed-form medial
field, the inside constraint, the proxy distances against closed forms, the metrics, and `dmf proxies`."""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from dmf.apps import proxies
from dmf.cli import main
from dmf.fields import field_from_scene
from dmf.geometry import scenes
from dmf.geometry.exact import ExactMesh
from dmf.geometry.mesh import load_mesh
from dmf.model import model_io, network, training


def _brute_force_eq12(c, r, k, eps, valid=None):
    """Eq. 12 as written: each pick maximises the min normalised separation to all earlier picks."""
    c, r = np.asarray(c, np.float64), np.asarray(r, np.float64)
    valid = np.ones(len(r), bool) if valid is None else np.asarray(valid)
    chosen = [int(np.argmax(np.where(valid, r, -np.inf)))]
    while len(chosen) < k:
        best, arg = -np.inf, -1
        for n in range(len(r)):
            if not valid[n] or n in chosen:
                continue
            s = min(np.linalg.norm(c[n] - c[m]) / (r[n] + r[m] + eps) for m in chosen)
            if s > best:
                best, arg = s, n
        chosen.append(arg)
    return np.array(chosen)


@pytest.mark.parametrize("dim", [2, 3])
def test_greedy_selection_equals_brute_force_eq12(key, dim):
    kc, kr, kv = jax.random.split(key, 3)
    c = jax.random.uniform(kc, (60, dim), jnp.float32, -1.0, 1.0)
    r = jax.random.uniform(kr, (60,), jnp.float32, 0.01, 0.3)
    idx = np.asarray(proxies.furthest_sphere_sampling(c, r, 12, epsilon=1e-3))
    np.testing.assert_array_equal(idx, _brute_force_eq12(c, r, 12, 1e-3))
    assert idx[0] == int(np.argmax(np.asarray(r)))  # the documented first pick: the largest sphere
    assert len(set(idx.tolist())) == 12
    valid = np.asarray(jax.random.bernoulli(kv, 0.5, (60,)))
    idx_v = np.asarray(proxies.furthest_sphere_sampling(c, r, 8, epsilon=1e-3, valid=jnp.asarray(valid)))
    np.testing.assert_array_equal(idx_v, _brute_force_eq12(c, r, 8, 1e-3, valid))
    assert valid[idx_v].all()


def _capsule_candidates(n=768, seed=0):
    sc = scenes.capsule(half_length=0.5, radius=0.2)
    lo, hi = np.array(sc.bounds[0]), np.array(sc.bounds[1])
    sdf = lambda x: np.asarray(sc.sdf(jnp.asarray(x, jnp.float32)), np.float64)  # noqa: E731
    pts = proxies.interior_points(sdf, n, lo, hi, seed, walkers=32, burn=60, thin=3)
    c, r = proxies.learned_candidates(field_from_scene(sc), None, pts.astype(np.float32))
    return sc, sdf, lo, hi, pts, c, r


def test_capsule_is_rebuilt_from_a_few_medial_spheres():
    sc, sdf, lo, hi, pts, c, r = _capsule_candidates()
    assert np.all(sdf(pts) < 0)
    # The capsule's medial axis is its segment and M⁻ its radius: every centre lies on the segment.
    np.testing.assert_allclose(r, 0.2, rtol=1e-5)
    assert np.abs(c[:, :2]).max() < 1e-5 and np.abs(c[:, 2]).max() <= 0.5 + 1e-5
    q, diag = proxies.evaluation_points(lo, hi, 20000, seed=1)
    exact = sdf(q)
    errors = {}
    for k in (2, 8, 12):
        s = proxies.select_proxies(pts, c, r, k, "furthest", inside_sdf=sdf)
        errors[k] = proxies.proxy_error(proxies.union_of_spheres_sdf(s.centers, s.radii, q), exact, diag)
        assert s.floats == 4 * k
    # With equal radii the second pick is the sample point furthest from the first; six spheres spread
    # along the segment and are almost the capsule.
    i, j = np.asarray(proxies.furthest_sphere_sampling(jnp.asarray(pts, jnp.float32), jnp.asarray(r, jnp.float32), 2))
    assert np.linalg.norm(pts[j] - pts[i]) == pytest.approx(np.linalg.norm(pts - pts[i], axis=1).max(), rel=1e-5)
    # Eight balls of radius 0.2 along a segment of length 1 leave shallow cusps between them (0.02 deep at
    # an even spacing of 0.14); twelve, shallower still.
    assert errors[8]["mae_percent"] < 0.3 and errors[8]["iou"] > 0.94
    assert errors[12]["mae_percent"] < 0.15 and errors[12]["iou"] > 0.97
    assert errors[12]["mae_percent"] < errors[8]["mae_percent"] < errors[2]["mae_percent"]
    z = np.sort(proxies.select_proxies(pts, c, r, 8, "furthest").centers[:, 2])
    assert z[0] < -0.49 and z[-1] > 0.49 and np.diff(z).max() < 0.25  # both ends, no large gap


def test_inside_constraint_shrinks_spheres_into_the_solid(key):
    sc, sdf, lo, hi, pts, c, r = _capsule_candidates(256, seed=2)
    # A learned field that overestimates M by 30% gives spheres that poke out; the constraint fixes them.
    fat = r * 1.3
    assert np.max(fat + sdf(c)) > 0.05
    s = proxies.select_proxies(pts, c, fat, 8, "furthest", inside_sdf=sdf)
    assert np.max(s.radii + sdf(s.centers)) <= 1e-6
    rand = proxies.select_proxies(pts, c, fat, 8, "random", seed=3, inside_sdf=sdf)
    assert np.max(rand.radii + sdf(rand.centers)) <= 1e-6
    with pytest.raises(proxies.DmfInputError):
        proxies.select_proxies(pts, c, r, 1000, "furthest")
    with pytest.raises(proxies.DmfInputError):
        proxies.select_proxies(pts, c, r, 8, "furthest", separation="nearest")
    # Between the centres, eq. 12 runs on the centres: the same picks as the sampler called on them.
    by_centres = proxies.select_proxies(pts, c, r, 8, "furthest", separation="centers")
    idx = np.asarray(proxies.furthest_sphere_sampling(jnp.asarray(c, jnp.float32), jnp.asarray(r, jnp.float32), 8))
    np.testing.assert_array_equal(by_centres.centers, np.asarray(c, np.float64)[idx])


def test_proxy_distances_match_closed_forms(key):
    q = np.asarray(jax.random.uniform(key, (500, 3), jnp.float32, -1.0, 1.0), np.float64)
    centers = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]])
    radii = np.array([0.3, 0.2])
    expected = np.min(np.linalg.norm(q[:, None] - centers[None], axis=-1) - radii[None], axis=1)
    np.testing.assert_allclose(proxies.union_of_spheres_sdf(centers, radii, q), expected, atol=1e-5)
    # A fully occupied grid is its box: the exact box SDF inside and outside.
    lo, hi = np.array([-0.5, -0.3, -0.2]), np.array([0.5, 0.3, 0.2])
    full = proxies.voxel_grid(lambda x: np.ones(len(x), bool), lo, hi, 4)
    d = np.abs(q - (lo + hi) / 2) - (hi - lo) / 2
    box = np.linalg.norm(np.maximum(d, 0), axis=1) + np.minimum(d.max(axis=1), 0)
    np.testing.assert_allclose(proxies.voxel_sdf(full, q), box, atol=1e-5)
    # A hollow 3³ grid: the centre of the empty cell is half a cell from the cavity walls.
    inside = lambda x: np.linalg.norm(x, axis=1) > 0.1  # noqa: E731
    hollow = proxies.voxel_grid(inside, -np.ones(3) * 0.3, np.ones(3) * 0.3, 3)
    assert hollow.occupied.sum() == 26
    np.testing.assert_allclose(proxies.voxel_sdf(hollow, np.zeros((1, 3))), [0.1], atol=1e-6)
    np.testing.assert_allclose(proxies.voxel_sdf(hollow, np.array([[0.0, 0.0, 0.15]])), [-0.05], atol=1e-6)
    # The oriented box of a rotated box's corners is that box.
    rot = np.linalg.qr(np.asarray(jax.random.normal(key, (3, 3)), np.float64))[0]
    half = np.array([0.4, 0.2, 0.1])
    corners = np.array(np.meshgrid(*[[-1, 1]] * 3)).reshape(3, -1).T * half @ rot + 0.3
    centre, rotation, h = proxies.oriented_box(corners)
    np.testing.assert_allclose(np.sort(h), np.sort(half), atol=1e-6)
    np.testing.assert_allclose(proxies.oriented_box_sdf(centre, rotation, h, corners), 0.0, atol=1e-6)
    assert proxies.oriented_box_sdf(centre, rotation, h, np.array([[0.3, 0.3, 0.3]]))[0] == pytest.approx(-0.1)


def test_error_metrics():
    phi = (np.arange(100) - 49.5) / 50  # ±0.01, ±0.03, …: no value on a sign boundary after the shift
    assert proxies.proxy_error(phi, phi, 2.0) == {"mae_percent": 0.0, "iou": 1.0}
    e = proxies.proxy_error(phi + 0.02, phi, 2.0)
    assert e["mae_percent"] == pytest.approx(1.0) and e["iou"] == pytest.approx(49 / 50)


def test_learned_candidates_on_a_network(key):
    """The trained-model path: the network's medial spheres, shapes and finiteness (untrained weights)."""
    params = network.init(key, training.preset("quick").network)
    sdf_fn, net_field = proxies.network_functions(params)
    x = np.asarray(jax.random.uniform(key, (100, 3), jnp.float32, -0.3, 0.3))
    c, r = proxies.learned_candidates(net_field, params, x)
    assert c.shape == (100, 3) and r.shape == (100,) and np.all(np.isfinite(c)) and np.all(r >= np.abs(sdf_fn(x)) - 1e-6)


def test_fitting_recovers_balls_from_perturbed_spheres():
    """Target: the union of two balls. Two spheres started off their centres and radii are fitted back onto
    them, and a third, where the target has no solid, is shrunk to nothing and dropped."""
    true_c = np.array([[-0.3, 0.0, 0.0], [0.25, 0.1, 0.0]])
    true_r = np.array([0.25, 0.15])
    x = np.random.default_rng(0).uniform(-0.7, 0.7, (8000, 3))
    target = proxies.union_of_spheres_sdf(true_c, true_r, x)
    start = proxies.Spheres(np.concatenate([true_c + np.array([[0.04, -0.03, 0.02], [-0.03, 0.02, 0.03]]),
                                            [[0.6, 0.6, 0.6]]]), np.concatenate([true_r * np.array([0.7, 1.3]), [0.05]]))
    before = np.mean(np.abs(proxies.union_of_spheres_sdf(start.centers, start.radii, x) - target))
    got = proxies.fit_proxies(start, x, target)
    assert len(got.radii) == 2 and np.all(got.radii > proxies.MIN_RADIUS)
    np.testing.assert_allclose(got.centers, true_c, atol=2e-3)
    np.testing.assert_allclose(got.radii, true_r, atol=2e-3)
    after = np.mean(np.abs(proxies.union_of_spheres_sdf(got.centers, got.radii, x) - target))
    assert after < 0.02 * before
    assert proxies.fit_proxies(start, x, target, iterations=0) is start


def test_proxies_command(tmp_path, monkeypatch, capsys):
    """The command end to end, with a closed-form capsule field standing in for the trained network, and a
    non-trivial normalisation so that mesh coordinates are checked."""
    sc = scenes.capsule(half_length=0.3, radius=0.15)
    field = field_from_scene(sc)
    sdf = lambda x: np.asarray(sc.sdf(jnp.asarray(x, jnp.float32)), np.float64)  # noqa: E731
    monkeypatch.setattr(proxies, "network_functions", lambda params: (sdf, field))
    center, scale = np.array([1.0, 2.0, 3.0]), 0.5
    params = network.init(jax.random.PRNGKey(0), training.preset("quick").network)
    model_io.save_model(tmp_path / "m", params, {"dim": 3, "normalization": {"center": center.tolist(), "scale": scale}})
    mesh = trimesh.creation.capsule(height=0.6, radius=0.15, count=[24, 24])  # axis z, like the scene
    mesh.apply_scale(1 / scale)
    mesh.apply_translation(center)
    mesh.export(tmp_path / "capsule.ply")
    out = tmp_path / "s.json"
    # The capsule's spheres all share one radius, so eq. 12 between the *points* spends picks on points
    # across the axis from each other, which map to one sphere; six picks then cover it well or badly
    # depending on the sample (MAE 0.28–1.37 %, IoU 0.76–0.93 over emcee seeds 0–5). Between the centres
    # (on the axis) six picks spread along it for every seed (0.23–0.34 %, IoU ≥ 0.93), so the end-to-end
    # quality bound is checked there; BUILD_NOTES has both separations on bunny and armadillo.
    assert main(["proxies", str(tmp_path / "m"), "--spheres", "6", "--out", str(out), "--mesh",
                 str(tmp_path / "capsule.ply"), "--points", "512", "--eval-points", "20000",
                 "--separation", "centers", "--fit-iterations", "0"]) == 0
    result = json.loads(out.read_text())
    assert result["separation"] == "centers"
    s = np.asarray(result["spheres"])
    assert s.shape == (6, 4) and result["K"] == 6 and result["N"] == 512 and "exact" in result["inside"]
    # Mesh coordinates: centres on the capsule's axis through `center`; radii ≤ 0.15/scale (shrunk into the mesh).
    np.testing.assert_allclose(s[:, :2], np.broadcast_to(center[:2], (6, 2)), atol=1e-3)
    assert np.all(s[:, 3] <= 0.15 / scale + 1e-6) and np.all(s[:, 3] > 0.2)
    exact = ExactMesh(load_mesh(tmp_path / "capsule.ply"))
    assert np.max(s[:, 3] + exact.signed_distance(s[:, :3])[0]) <= 1e-6
    assert result["error"]["mae_percent"] < 1.0 and result["error"]["iou"] > 0.9
    # The default fits the picked spheres to the mesh's Φ: the union moves closer to the capsule (0.24 % to
    # 0.15 % here: six spheres cannot rebuild its cylinder exactly).
    fitted = tmp_path / "fitted.json"
    assert main(["proxies", str(tmp_path / "m"), "--spheres", "6", "--out", str(fitted), "--mesh",
                 str(tmp_path / "capsule.ply"), "--points", "512", "--eval-points", "20000",
                 "--separation", "centers"]) == 0
    fit = json.loads(fitted.read_text())
    assert fit["fit"] == {"iterations": 200, "target": "mesh"}
    assert fit["error"]["mae_percent"] < 0.75 * result["error"]["mae_percent"] and fit["error"]["iou"] > result["error"]["iou"]
    for bad in ("-1", str(10**20)):
        assert main(["proxies", str(tmp_path / "m"), "--spheres", "4", "--out", str(out), "--fit-iterations", bad]) == 2
    assert main(["proxies", str(tmp_path / "m"), "--spheres", "0", "--out", str(out)]) == 2
    assert main(["proxies", str(tmp_path / "m"), "--spheres", "4", "--out", str(out), "--inside", "exact"]) == 2
    assert main(["proxies", str(tmp_path / "nope"), "--spheres", "4", "--out", str(tmp_path / "t.json")]) == 2
    assert not (tmp_path / "t.json").exists()
    assert "Traceback" not in capsys.readouterr().err


def _slab_sdf(center, half):
    """The box |x − center| ≤ half (exact outside and inside)."""
    center, half = np.asarray(center, np.float64), np.asarray(half, np.float64)

    def sdf(x):
        q = np.abs(np.asarray(x, np.float64) - center) - half
        return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(np.max(q, axis=1), 0.0)

    return sdf


@pytest.mark.parametrize("name, center, half, lo, hi", [
    # a thin plate: 0.4 % of its sampling box, so one batch of 4096 start points holds about 16 inside (< 64)
    ("thin", (0.0, 0.0, 0.0), (0.5, 0.5, 0.004), (-0.55, -0.55, -0.5), (0.55, 0.55, 0.5)),
    # a small shape in a large box, in units of thousands (the fast tier keeps the thin one)
    pytest.param("small", (2000.0, 0.0, -1000.0), (20.0, 20.0, 20.0), (1000.0, -1000.0, -2000.0),
                 (3000.0, 1000.0, 0.0), marks=pytest.mark.slow),
    # an off-centre one: the solid sits in one corner of its box, in millimetres
    pytest.param("off-centre", (0.9, 0.9, 0.9), (0.08, 0.08, 0.08), (-1.0, -1.0, -1.0), (1.0, 1.0, 1.0),
                 marks=pytest.mark.slow),
])
def test_interior_sampling_always_starts(name, center, half, lo, hi):
    """Proxies start from points inside the solid however little of the box it fills (issue 25 item 1): the
    start points are drawn in rounds until enough test inside, and every sample lies inside."""
    sdf = _slab_sdf(center, half)
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    fraction = np.prod(2 * np.asarray(half)) / np.prod(hi - lo)
    assert fraction * proxies.START_BATCH < 64  # one fixed batch, as before, would have stopped here
    points = proxies.interior_points(sdf, 256, lo, hi, seed=0, burn=50)
    assert points.shape == (256, 3) and np.all(sdf(points) < 0)
    start = proxies.interior_start_points(sdf, 64, lo, hi, np.random.default_rng(1))
    assert len(start) >= 64 and np.all(sdf(start) < 0)


def test_an_empty_field_is_one_clear_error():
    with pytest.raises(proxies.DmfInputError, match="fall inside the solid; the field may be empty"):
        proxies.interior_start_points(lambda x: np.ones(len(x)), 64, np.zeros(3), np.ones(3), np.random.default_rng(0))


def test_without_a_mesh_the_interior_is_sampled_in_the_recorded_bounds():
    recorded = model_io.ModelConfig.from_dict({"dim": 3, "bounds": {"lo": [-0.1, -0.4, 0.0], "hi": [0.9, 0.1, 0.02]}})
    lo, hi = proxies.sampling_box(recorded, 3)
    np.testing.assert_allclose(lo, [-0.15, -0.45, -0.05])
    np.testing.assert_allclose(hi, [0.95, 0.15, 0.07])
    lo, hi = proxies.sampling_box(model_io.ModelConfig.from_dict({"dim": 2}), 2)
    np.testing.assert_array_equal(lo, [-1, -1]) and np.testing.assert_array_equal(hi, [1, 1])
