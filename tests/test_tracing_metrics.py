"""The one depth-agreement metric and the per-view comparison of sphere and medial tracing, in closed form."""
import numpy as np
import pytest

from dmf.render.metrics import DEPTH_TOLERANCE, agreeing_pixels, depth_agreement, view_metrics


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
