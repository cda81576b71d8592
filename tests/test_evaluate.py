"""dmf.model.evaluate: the metric definitions, checked against truths built from a network's own field."""
import jax
import numpy as np
import pytest

from dmf.model import evaluate, network

SMALL = network.NetworkConfig(dim=3, fourier_features=4, fourier_sigma=1.0, fourier_amplitude=1.0, width=16,
                              depth=2, head_width=8, head_depth=1)


@pytest.fixture(scope="module")
def params():
    return network.init(jax.random.PRNGKey(0), SMALL)


def _self_truth(params, n_near=300, n_uniform=500):
    points = np.random.default_rng(0).uniform(-0.6, 0.6, (n_near + n_uniform, 3))
    f = evaluate.field_values(params, points)
    return {"points": points, "sdf": f["sdf"].astype(np.float64), "medial": f["medial"].astype(np.float64),
            "n_near": np.asarray(n_near)}, f


def test_metrics_vanish_against_the_networks_own_field(params):
    truth, _ = _self_truth(params)
    m = evaluate.field_metrics(params, truth)
    assert m["sdf_mae_near"] < 1e-6 and m["sdf_mae_uniform"] < 1e-6
    for k in ("medial_mae_inner", "medial_median_outer"):
        assert np.isnan(m[k]) or m[k] < 1e-6
    assert m["maximality_violation"] == 0.0  # M ≥ |Φ| by construction
    assert m["counts"]["near"] == 300 and m["counts"]["uniform"] == 500


def test_metrics_measure_a_known_offset(params):
    truth, f = _self_truth(params)
    delta = 0.01
    shifted = dict(truth, sdf=truth["sdf"] + delta, medial=truth["medial"] + 2 * delta)
    m = evaluate.field_metrics(params, shifted)
    # Φ* + δ flips the side of the points with −δ < Φ < 0; sdf errors are exactly δ everywhere
    np.testing.assert_allclose([m["sdf_mae_near"], m["sdf_mae_uniform"]], delta, rtol=1e-4)
    inside = shifted["sdf"] < 0
    expected_inner = np.abs(f["medial"] - shifted["medial"])[inside].mean() if inside.any() else np.nan
    if inside.any():
        np.testing.assert_allclose(m["medial_mae_inner"], expected_inner, rtol=1e-5)
    # unbounded or capped exact M is left out of the exterior median
    capped = dict(truth, medial=np.full_like(truth["medial"], np.inf))
    assert np.isnan(evaluate.field_metrics(params, capped)["medial_median_outer"])
