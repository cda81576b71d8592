"""The one depth-agreement metric, the per-view comparison of sphere and medial tracing, and the metrics that
separate a tracer's error from the network's (lost, misses against the exact surface, same depth): in closed
form on hand-made traces, by brute force on random ones, and on two real traces of an analytic scene."""
import numpy as np
import pytest

from dmf.cli import main
from dmf.fields import field_from_scene
from dmf.geometry.scenes import get_scene
from dmf.render.metrics import (DEPTH_TOLERANCE, agreeing_pixels, depth_agreement, exact_miss_share, gained_share,
                                lost_share, same_depth_share, same_depth_tolerance, share, tracing_metrics,
                                view_metrics)
from dmf.render.tracers import Tracer
from dmf.render.views import rays_from_sphere, render_rays_np
from tracing_testing import exact_torus


def test_view_metrics_closed_form():
    entered = np.array([True, True, True, True, False])
    sphere = {"iterations": np.array([10, 10, 4, 6, 7]), "hit": np.array([True, True, False, True, False]),
              "depth": np.array([1.0, 2.0, np.inf, 1.0, np.inf])}
    medial = {"iterations": np.array([5, 5, 2, 100, 1]), "hit": np.array([True, True, False, False, False]),
              "depth": np.array([1.0 + 5e-4, 2.01, np.inf, np.inf, np.inf])}
    exact = np.array([True, True, False, True, False])
    m = view_metrics(sphere, medial, exact, entered, max_iterations=100)
    # Pixel 4 missed the bounding sphere: 0 iterations for both.
    assert m["sphere_mean"] == pytest.approx(30 / 5) and m["medial_mean"] == pytest.approx(112 / 5)
    # Agree: pixel 0 (within 1e-3), 2 (both miss), 4 (both miss); disagree: 1 (depth), 3 (medial missed).
    assert m["depth_agreement"] == pytest.approx(3 / 5)
    assert m["tunnelling"] == pytest.approx(1 / 5) and m["sphere_tunnelling"] == 0.0
    assert m["medial_capped"] == pytest.approx(1 / 5)


def test_depth_agreement_counts_common_misses_and_close_hits():
    hit_a = np.array([[True, True], [False, True]])
    hit_b = np.array([[True, True], [False, False]])
    depth_a = np.array([[1.0, 2.0], [np.inf, 3.0]])
    depth_b = np.array([[1.0 + 0.5 * DEPTH_TOLERANCE, 2.0 + 2 * DEPTH_TOLERANCE], [np.inf, np.inf]])
    with np.errstate(invalid="raise"):  # misses (inf depth) are never subtracted
        mask = agreeing_pixels(hit_a, depth_a, hit_b, depth_b)
    assert mask.tolist() == [[True, False], [True, False]]
    assert depth_agreement(hit_a, depth_a, hit_b, depth_b) == 0.5
    assert depth_agreement(hit_a, depth_a, hit_b, depth_b, tolerance=3 * DEPTH_TOLERANCE) == 0.75


# ---- the metrics that separate the tracer from the network (issue 24) --------------------------------

def _trace(hit, depth, iterations):
    return {"hit": np.asarray(hit, bool), "depth": np.asarray(depth, float), "iterations": np.asarray(iterations)}


def test_tracing_metrics_closed_form():
    # Rays 0–3: sphere tracing hits; 4–5: it misses. The tracer: 0 same depth, 1 off by 2 tolerances, 2 lost,
    # 3 same depth at exactly the tolerance, 4 gained, 5 both miss. Exact casting hits 0, 2, 4 and 5.
    tol = 1e-3
    sphere = _trace([1, 1, 1, 1, 0, 0], [1.0, 2.0, 3.0, 4.0, np.inf, np.inf], [10, 20, 30, 40, 100, 50])
    tracer = _trace([1, 1, 0, 1, 1, 0], [1.0, 2.0 + 2 * tol, np.inf, 4.0 + tol / 2, 0.5, np.inf], [4, 6, 100, 2, 8, 30])
    exact = np.array([1, 0, 1, 0, 1, 1], bool)
    with np.errstate(invalid="raise"):  # misses (inf depth) are never subtracted
        m = tracing_metrics(sphere, tracer, tol, exact_hit=exact)
    assert m["rays"] == 6 and m["reference_hits"] == 4 and m["hits"] == 4 and m["exact_hits"] == 4
    assert m["lost"] == pytest.approx(1 / 4)  # ray 2
    assert m["same_depth"] == pytest.approx(2 / 4)  # rays 0 and 3
    assert m["gained"] == pytest.approx(1 / 4)  # ray 4
    assert m["reference_exact_misses"] == pytest.approx(2 / 4)  # rays 4, 5
    assert m["exact_misses"] == pytest.approx(2 / 4)  # rays 2, 5
    assert m["reference_iterations_per_hit"] == pytest.approx(25.0)
    assert m["iterations_per_hit"] == pytest.approx((4 + 6 + 2 + 8) / 4)
    assert m["ratio_per_hit"] == pytest.approx(5.0 / 25.0)
    assert m["ratio_per_ray"] == pytest.approx((150 / 6) / (250 / 6))


def test_tracing_metrics_active_rays_only():
    # Ray 2 is inactive (it missed the bounding sphere): neither its hit nor its iterations count.
    sphere = _trace([1, 1, 1], [1.0, 1.0, 1.0], [10, 10, 99])
    tracer = _trace([1, 0, 0], [1.0, np.inf, np.inf], [5, 100, 99])
    m = tracing_metrics(sphere, tracer, 1e-3, active=np.array([1, 1, 0], bool))
    assert m["rays"] == 2 and m["reference_hits"] == 2 and m["lost"] == pytest.approx(0.5)
    assert m["reference_iterations_per_ray"] == pytest.approx(10.0) and m["iterations_per_ray"] == pytest.approx(52.5)


def test_shares_of_nothing_are_none():
    none = _trace([0, 0], [np.inf, np.inf], [3, 3])
    m = tracing_metrics(none, none, 1e-3, exact_hit=np.zeros(2, bool))
    assert all(m[k] is None for k in ("lost", "same_depth", "gained", "exact_misses", "reference_exact_misses",
                                      "reference_iterations_per_hit", "iterations_per_hit", "ratio_per_hit"))
    assert share(np.ones(3, bool), np.zeros(3, bool)) is None


def test_metrics_match_their_definitions_on_random_traces():
    """Brute force, ray by ray, against the vectorised shares; and the decomposition the metrics exist for:
    an exact hit the tracer misses is a miss of sphere tracing (the network) or a lost ray (the tracer)."""
    rng = np.random.default_rng(3)
    n, tol = 500, 0.01
    ref_hit, hit, exact = (rng.random(n) < p for p in (0.6, 0.55, 0.65))
    ref_depth = np.where(ref_hit, rng.uniform(1, 2, n), np.inf)
    depth = np.where(hit, ref_depth + rng.normal(0, tol, n), np.inf)
    m = tracing_metrics(_trace(ref_hit, ref_depth, np.ones(n)), _trace(hit, depth, np.ones(n)), tol, exact_hit=exact)
    refs = [i for i in range(n) if ref_hit[i]]
    exacts = [i for i in range(n) if exact[i]]
    assert m["lost"] == pytest.approx(sum(not hit[i] for i in refs) / len(refs))
    same = sum(hit[i] and abs(depth[i] - ref_depth[i]) <= tol for i in refs)
    assert m["same_depth"] == pytest.approx(same / len(refs))
    assert m["exact_misses"] == pytest.approx(sum(not hit[i] for i in exacts) / len(exacts))
    assert m["reference_exact_misses"] == pytest.approx(sum(not ref_hit[i] for i in exacts) / len(exacts))
    assert (m["exact_misses"] * m["exact_hits"]
            <= m["reference_exact_misses"] * m["exact_hits"] + m["lost"] * m["reference_hits"] + 1e-9)
    assert lost_share(ref_hit, hit) == m["lost"] and exact_miss_share(exact, hit) == m["exact_misses"]
    assert same_depth_share(ref_hit, ref_depth, hit, depth, tol) == m["same_depth"]
    assert gained_share(ref_hit, hit) == m["gained"]


def test_same_depth_tolerance_is_a_thousandth_of_the_largest_extent():
    assert same_depth_tolerance(((-1.3, -1.3, -0.3), (1.3, 1.3, 0.3))) == pytest.approx(2.6e-3)
    assert same_depth_tolerance(((0, 0, 0), (1, 2, 4)), fraction=0.5) == pytest.approx(2.0)


def test_rays_from_sphere_start_on_the_sphere_and_cross_the_box():
    lo, hi = np.array([-1.0, -0.5, 0.0]), np.array([3.0, 0.5, 1.0])
    o, d = rays_from_sphere((lo, hi), 4000, seed=7, radius_factor=1.5)
    centre, half = (lo + hi) / 2, np.linalg.norm(hi - lo) / 2
    assert np.allclose(np.linalg.norm(o - centre, axis=1), 1.5 * half)
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0)
    # Slab test: every ray enters the box ahead of its origin (it is aimed at a point of the box).
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - o) / d, (hi - o) / d
    t_near, t_far = np.max(np.minimum(t1, t2), axis=1), np.min(np.maximum(t1, t2), axis=1)
    assert np.all(t_far >= np.maximum(t_near, 0.0)) and np.all(t_near > 0)
    # Origins from every direction: each octant around the centre holds about an eighth of them.
    octant = ((o - centre) > 0) @ np.array([1, 2, 4])
    assert np.all(np.abs(np.bincount(octant, minlength=8) / 4000 - 1 / 8) < 0.03)
    again, _ = rays_from_sphere((lo, hi), 4000, seed=7)
    other, _ = rays_from_sphere((lo, hi), 4000, seed=8)
    assert np.array_equal(o, again) and not np.allclose(o, other)


def test_two_real_traces_of_the_analytic_torus():
    """Sphere and medial tracing of the exact torus field, from every direction, against the closed-form ray-torus
    intersection: the field is exact, so what either tracer misses of the exact hits is only grazing rays at
    the iteration cap, and medial tracing keeps sphere tracing's hits at its depths."""
    scene = get_scene("torus")
    field = field_from_scene(scene)
    origins, directions = rays_from_sphere(scene.bounds, 400, seed=0)
    # lanes=0 (vmapped loops): the same steps as the lane pool, compiled in 5.5 s cold instead of 10.5 s (load 5).
    tracers = {k: Tracer(k, epsilon=1e-4, t_max=8.0, max_iterations=200, lanes=0) for k in ("sphere", "medial")}
    traces = {k: render_rays_np(field, None, origins, directions, t) for k, t in tracers.items()}
    t_exact = exact_torus(origins, directions)
    exact_hit = np.isfinite(t_exact)
    tol = same_depth_tolerance(scene.bounds)
    m = tracing_metrics(traces["sphere"], traces["medial"], tol, exact_hit=exact_hit)
    assert 0.2 < m["exact_hits"] / m["rays"] < 0.9  # a mix of hits and misses, not a degenerate ray set
    assert m["reference_exact_misses"] <= 0.02 and m["exact_misses"] <= 0.02
    assert m["lost"] <= 0.02 and m["gained"] <= 0.02 and m["same_depth"] >= 0.98
    # Sphere tracing itself against the closed form: its hits at the exact depths.
    closed_form = {"hit": exact_hit, "depth": t_exact, "iterations": np.zeros(len(t_exact))}
    assert tracing_metrics(closed_form, traces["sphere"], tol)["same_depth"] >= 0.98
    # A tracer against itself loses nothing and keeps every depth.
    same = tracing_metrics(traces["medial"], traces["medial"], tol)
    assert same["lost"] == 0.0 and same["same_depth"] == 1.0 and same["ratio_per_hit"] == 1.0


@pytest.mark.parametrize("args, phrase", [
    (["--model", "{tmp}/no_model", "--rays-from-sphere", "8", "--tracer", "medial"], "no_model"),
    (["--scene", "torus", "--rays", "{tmp}/bad.npy", "--tracer", "medial"], "(N, 6)"),
    (["--scene", "torus", "--rays", "{tmp}/missing.npy", "--tracer", "medial"], "not found"),
    (["--scene", "torus", "--rays-from-sphere", "8", "--tracer", "nope"], "--tracer"),
    (["--scene", "torus", "--rays-from-sphere", "8", "--tracer", "medial", "--reference", "nope"], "--reference"),
    (["--scene", "torus", "--rays-from-sphere", "0", "--tracer", "medial"], "--rays-from-sphere"),
    (["--scene", "torus", "--rays-from-sphere", "8", "--tracer", "medial", "--out", "{tmp}/c.txt"], "--out"),
    (["--scene", "torus", "--rays-from-sphere", "8", "--tracer", "medial", "--out", "{tmp}/no/c.json"], "--out"),
    (["--scene", "nowhere", "--rays-from-sphere", "8", "--tracer", "medial"], "nowhere"),
    (["--scene", "torus", "--rays-from-sphere", "8", "--tracer", "medial", "--mesh", "{tmp}/none.ply"], "none.ply"),
])
def test_compare_refuses_bad_input_in_one_line(tmp_path, capsys, args, phrase):
    np.save(tmp_path / "bad.npy", np.zeros((4, 5)))
    before = sorted(tmp_path.iterdir())
    assert main(["compare", *[a.format(tmp=tmp_path) for a in args]]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("dmf: error:") and phrase in err[0], err
    assert sorted(tmp_path.iterdir()) == before  # nothing written
