"""The peers' side of `python -m experiments.physics_proxies --peers`: the hulls' field against closed forms,
the proxies' surface samples, the metrics on shapes whose answers are known, the budget arithmetic on real
hulls, the tools themselves (cached) on a tiny mesh, and the experiment with and without the peers."""
import json

import numpy as np
import pytest
import trimesh

from dmf.apps import proxies
from dmf.geometry.exact import ExactMesh
from dmf.geometry.mesh import mesh_from_trimesh
from experiments import common, physics_proxies, proxy_peers


def _box_sdf(x, lo, hi):
    c, h = (lo + hi) / 2, (hi - lo) / 2
    d = np.abs(x - c) - h
    return np.linalg.norm(np.maximum(d, 0), axis=1) + np.minimum(np.max(d, axis=1), 0)


def _cube_part(lo, hi):
    box = trimesh.creation.box(bounds=np.array([lo, hi]))
    return np.asarray(box.vertices, np.float64), np.asarray(box.faces, np.int64)


def test_hulls_sdf_is_the_union_of_boxes_distance():
    """Two overlapping axis boxes: outside the union the distance is exact (min of the two); inside, the depth
    in the deeper box, which for boxes is the closed form."""
    lo1, hi1 = np.array([0.0, 0, 0]), np.array([1.0, 1, 1])
    lo2, hi2 = np.array([0.5, 0.2, 0.2]), np.array([2.0, 0.8, 0.8])
    parts = [_cube_part(lo1, hi1), _cube_part(lo2, hi2)]
    x = np.random.default_rng(0).uniform(-0.5, 2.5, (4000, 3))
    expected = np.minimum(_box_sdf(x, lo1, hi1), _box_sdf(x, lo2, hi2))
    np.testing.assert_allclose(proxy_peers.hulls_sdf(parts, x), expected, atol=1e-9)


def test_surface_points_lie_on_the_union_boundary():
    c, r = np.array([[0.0, 0, 0], [0.8, 0, 0]]), np.array([0.5, 0.4])
    pts = proxy_peers.spheres_surface_points(c, r, 5000, seed=0)
    phi = proxies.union_of_spheres_sdf(c, r, pts)
    assert np.max(np.abs(phi)) < 1e-5 and 4000 < len(pts) < 5000  # the lens inside the other sphere is dropped
    parts = [_cube_part(np.zeros(3), np.ones(3)), _cube_part(np.array([0.5, 0.5, 0.5]), np.array([1.5, 1.5, 1.5]))]
    pts = proxy_peers.hulls_surface_points(parts, 6000, seed=0)
    assert np.max(np.abs(proxy_peers.hulls_sdf(parts, pts))) < 1e-9
    # Each cube has 6 unit faces; 3 quarter faces of each lie inside the other: 12 − 1.5 of 12 are kept.
    assert abs(len(pts) / 6000 - 10.5 / 12) < 0.03


def test_metrics_on_known_shapes():
    """A solid ball of radius 1 and a proxy ball of radius 0.5 inside it: IoU = coverage = 1/8, protrusion 0,
    and every proxy surface point lies 0.5 from the solid's surface."""
    q = np.random.default_rng(1).uniform(-1.2, 1.2, (200_000, 3))
    exact = lambda x: np.linalg.norm(x, axis=1) - 1.0  # noqa: E731
    phi_proxy = np.linalg.norm(q, axis=1) - 0.5
    surface = proxy_peers.spheres_surface_points(np.zeros((1, 3)), np.array([0.5]), 1000, seed=0)
    diag = float(np.linalg.norm([2.4, 2.4, 2.4]))
    m = proxy_peers.proxy_metrics(phi_proxy, exact(q), diag, surface, exact)
    assert abs(m["iou"] - 0.125) < 0.01 and abs(m["coverage"] - 0.125) < 0.01 and m["protrusion"] == 0.0
    np.testing.assert_allclose([m["hausdorff_mean_percent"], m["hausdorff_max_percent"]], 100 * 0.5 / diag, rtol=1e-6)
    np.testing.assert_allclose(m["mae_percent"], 100 * 0.5 / diag, rtol=1e-9)  # Φ_proxy − Φ_exact = 0.5 everywhere
    # The proxy swapped with the solid: everything of the small ball is covered, 7/8 of the big one protrudes.
    m = proxy_peers.proxy_metrics(exact(q), phi_proxy, diag, surface, lambda x: np.linalg.norm(x, axis=1) - 0.5)
    assert m["coverage"] == 1.0 and abs(m["protrusion"] - 0.875) < 0.01


def test_budget_arithmetic_holds_for_real_hulls():
    """A closed triangulated hull of V vertices has 2V − 4 triangles, so it costs 9V − 12 floats, and the
    settings tried at a budget fit it."""
    rng = np.random.default_rng(2)
    for n in (8, 29, 115):
        hull = trimesh.convex.convex_hull(rng.normal(size=(n, 3)))
        v = len(hull.vertices)
        assert proxy_peers.Hulls([(hull.vertices, hull.faces)], 0.0).floats == 9 * v - 12
    for budget in proxy_peers.BUDGETS:
        settings = proxy_peers.settings_for(budget)
        assert settings and all(h * (9 * v - 12) <= budget < h * (9 * (v + 1) - 12) for h, v in settings)
        assert all(v >= proxy_peers.MIN_HULL_VERTICES for _, v in settings)


@pytest.mark.slow
@pytest.mark.parametrize("tool", proxy_peers.PEERS)
def test_peer_tool_on_a_tiny_mesh_meets_its_budget_and_caches(tool, tmp_path, monkeypatch):
    pytest.importorskip("coacd")
    pytest.importorskip("vhacdx")
    mesh = trimesh.creation.capsule(height=2.0, radius=0.5, count=[16, 16])
    path = tmp_path / "capsule.ply"
    mesh.export(path)
    h, v = proxy_peers.settings_for(256)[0]  # one hull of 29 vertices
    got = proxy_peers.decompose(tool, path, mesh, h, v, tmp_path / "cache")
    assert 1 <= len(got.parts) <= h and all(len(p[0]) <= v for p in got.parts) and got.floats <= 256
    # The hulls approximate the capsule: most of its volume is inside them, and little of theirs is outside it.
    q = np.random.default_rng(0).uniform(mesh.bounds[0] - 0.1, mesh.bounds[1] + 0.1, (20000, 3))
    inside = ExactMesh(mesh_from_trimesh(mesh)).signed_distance(q)[0] < 0
    in_hulls = proxy_peers.hulls_sdf(got.parts, q) < 0
    assert np.sum(in_hulls & inside) / np.sum(inside | in_hulls) > 0.8

    def no_rerun(*args):
        raise AssertionError("the cache was not used")

    monkeypatch.setattr(proxy_peers, "_run_tool", no_rerun)
    again = proxy_peers.decompose(tool, path, mesh, h, v, tmp_path / "cache")
    assert again.seconds == got.seconds and all(np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
                                                for a, b in zip(again.parts, got.parts))


def _run(argv):
    return common.main(physics_proxies.NAME, physics_proxies.parser(), physics_proxies.run, argv)


def test_experiment_without_the_peers_says_how_to_install_them(tmp_path, monkeypatch, capsys):
    """Without the extra: one line with the install command before any work (here a bad scene then stops it)."""
    monkeypatch.setattr(proxy_peers, "peers_available", lambda: False)
    out = tmp_path / "pp"
    assert _run(["--quick", "--peers", "--scenes", "no_such_scene", "--out", str(out)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len([line for line in err if "pip install -e '.[peers]'" in line and "running ours alone" in line]) == 1
    assert not out.exists() or not (out / "results.json").exists()


@pytest.mark.slow
def test_experiment_with_the_peers_on_a_builtin_capsule(tmp_path, monkeypatch):
    """Quick mode on the built-in capsule: every method at the quick budget, the peers within it, our exact
    spheres inside the solid, the goal lines, the plot."""
    monkeypatch.setattr(common, "SHARED", tmp_path / "absent")  # the built-in capsule and disk
    out = tmp_path / "pp"
    assert _run(["--quick", "--quiet", "--peers", "--out", str(out), "--models", str(tmp_path / "models")]) == 0
    rows = json.loads((out / "results.json").read_text())["scenes"]["capsule"]["comparison"]["rows"]
    assert set(rows) == {label for label, _, _ in proxy_peers.OURS} | set(proxy_peers.PEERS)
    for tool in proxy_peers.PEERS:
        assert rows[tool] and all(m["floats"] <= m["budget"] and m["seconds"] > 0 for m in rows[tool])
    for m in rows["ours, exact M"]:
        # Exact spheres shrunk into the exact solid protrude nowhere.
        assert m["floats"] == m["budget"] and m["protrusion"] < 1e-3 and 0.5 < m["coverage"] <= 1.0
    fitted, picked = rows[proxy_peers.HEADLINE][0], rows["ours, learned M"][0]
    assert fitted["mae_percent"] < picked["mae_percent"]
    text = (out / "results.md").read_text()
    assert "Against the peers: capsule" in text and "Goal (" in text and (out / "peers_vs_floats.png").is_file()
