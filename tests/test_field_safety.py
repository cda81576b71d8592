"""dmf.model.evaluate.medial_safety on the analytic torus, whose Φ, ∇Φ and M are exact: the exact medial spheres
are safe, inflated ones are not, by the amounts the inflation's closed form gives. And `dmf eval` reports it."""
import json
import shutil

import jax
import numpy as np
import pytest

from dmf.cli import main
from dmf.geometry import load_geometry, scenes
from dmf.model import evaluate, network

CAP = 3.0  # the network's default exterior cap: where the exact M is infinite the field holds |Φ| + CAP
SMALL = network.NetworkConfig(dim=3, fourier_features=4, fourier_sigma=1.0, fourier_amplitude=1.0, width=16,
                              depth=2, head_width=8, head_depth=1)


@pytest.fixture(scope="module")
def torus():
    geometry = load_geometry("torus")
    truth = evaluate.ground_truth(geometry, n_points=3000, seed=1)
    _, grad = scenes.sdf_and_grad(geometry.scene, truth["points"].astype(np.float32))
    return geometry, truth, np.asarray(grad, np.float64)


def _spheres(truth, grad, medial):
    """The medial spheres of a field with the exact Φ and ∇Φ and the given M (finite M* kept, else capped)."""
    phi = truth["sdf"]
    radius = np.where(np.isfinite(truth["medial"]), medial, np.abs(phi) + CAP)
    center = network.medial_center_from(*(a.astype(np.float32) for a in (truth["points"], phi, grad, radius)))
    return np.asarray(center, np.float64), radius


def _safety(torus, medial):
    geometry, truth, grad = torus
    return evaluate.medial_safety(truth, *_spheres(truth, grad, medial), geometry)


def _tails(side):
    return [f"medial_overestimate_{q}_{side}" for q in ("p95", "p99", "max")]


def _sides(truth):
    phi, finite = truth["sdf"], np.isfinite(truth["medial"])
    return phi < 0, phi > 0, (phi > 0) & finite


def test_the_exact_spheres_are_safe(torus):
    _, truth, _ = torus
    inside, outside, outside_finite = _sides(truth)
    assert inside.sum() > 1000 and outside_finite.sum() > 500 and (outside & ~outside_finite).sum() > 500
    m = _safety(torus, truth["medial"])
    assert m["safety_tolerance"] == pytest.approx(1e-3 * 2.6)  # the torus is 2(R + r) = 2.6 across
    assert m["unsafe_outside"] == 0.0 and m["unsafe_inside"] == 0.0
    assert all(m[k] == 0.0 for k in _tails("inside") + _tails("outside"))


def test_an_additive_inflation_is_unsafe_by_its_closed_form(torus):
    """M' = M* + δ. Inside, the centre moves δ off the core circle: −Φ(c') = r − δ < M' = r + δ, every sphere is
    unsafe. Outside, a finite M* has its centre on the z axis, the sphere touching p and its mirror q; then
    ‖c' − q‖² = (M* + δ)² − 4δM*u_ρ² (u the spoke), so Φ(c') ≤ ‖c' − q‖ bounds the unsafe share from below;
    a capped sphere on an unbounded spoke stays safe, which bounds it from above."""
    geometry, truth, grad = torus
    delta = 0.05
    m_true, phi = truth["medial"], truth["sdf"]
    m = _safety(torus, m_true + delta)
    inside, outside, outside_finite = _sides(truth)
    assert m["unsafe_inside"] == 1.0
    x = truth["points"]
    u = grad / np.linalg.norm(grad, axis=1, keepdims=True)
    u_rho = (u[:, 0] * x[:, 0] + u[:, 1] * x[:, 1]) / np.hypot(x[:, 0], x[:, 1])
    m_finite = np.where(np.isfinite(m_true), m_true, 0.0)  # the bound is only read where M* is finite
    to_mirror = np.sqrt((m_finite + delta) ** 2 - 4 * delta * m_finite * u_rho ** 2)
    lower = np.sum(outside_finite & (to_mirror < m_finite + delta - m["safety_tolerance"])) / outside.sum()
    upper = outside_finite.sum() / outside.sum()
    assert 0.2 < lower - 1 / outside.sum() <= m["unsafe_outside"] <= upper
    for k in _tails("inside") + _tails("outside"):
        assert m[k] == pytest.approx(delta, abs=1e-9)


def test_a_relative_inflation_is_unsafe_by_its_closed_form(torus):
    """M' = |Φ| + 1.5 (M* − |Φ|): inside, with d = M* + Φ the distance to the core circle, the centre lands d/2
    past the core, −Φ(c') = r − d/2 < M' − τ = r + d/2 − τ wherever d > τ; the overestimate is (M* − |Φ|)/2."""
    _, truth, _ = torus
    m_true, phi = truth["medial"], truth["sdf"]
    m = _safety(torus, np.abs(phi) + 1.5 * (m_true - np.abs(phi)))
    inside, outside, outside_finite = _sides(truth)
    d = (m_true + phi)[inside]
    assert m["unsafe_inside"] == pytest.approx(np.mean(d > m["safety_tolerance"]), abs=2 / inside.sum())
    assert 0.2 < m["unsafe_outside"] <= outside_finite.sum() / outside.sum()
    for side, mask in (("inside", inside), ("outside", outside_finite)):
        excess = 0.5 * (m_true - np.abs(phi))[mask]
        expected = [*np.percentile(excess, [95, 99]), excess.max()]
        np.testing.assert_allclose([m[k] for k in _tails(side)], expected, rtol=1e-9)
    assert 0.1 < m["medial_overestimate_p95_inside"] <= 0.15  # at most r/2


def test_a_non_finite_centre_counts_as_unsafe(torus):
    geometry, truth, grad = torus
    center, radius = _spheres(truth, grad, truth["medial"])
    inside, _, _ = _sides(truth)
    first_inside = np.flatnonzero(inside)[:10]
    center[first_inside] = np.nan
    m = evaluate.medial_safety(truth, center, radius, geometry)
    assert m["unsafe_inside"] == pytest.approx(10 / inside.sum()) and m["unsafe_outside"] == 0.0


def test_the_fused_centre_is_the_networks_medial_center():
    params = network.init(jax.random.PRNGKey(0), SMALL)
    points = np.random.default_rng(0).uniform(-0.6, 0.6, (200, 3))
    fused = evaluate.field_values(params, points)["medial_center"]
    by_itself = jax.jit(network.medial_center)(params, points.astype(np.float32))
    np.testing.assert_allclose(fused, by_itself, atol=1e-6)


def test_dmf_eval_reports_the_safety(tiny_model, tmp_path, capsys):
    model, _ = tiny_model
    copy = tmp_path / "m"
    shutil.copytree(model, copy)
    assert main(["eval", str(copy), "--points", "400", "--resolution", "16"]) == 0
    report = json.loads((copy / "eval.json").read_text())
    for k in ("unsafe_outside", "unsafe_inside"):
        assert 0.0 <= report[k] <= 1.0
    counts = report["safety_counts"]
    assert counts["inside"] > 0 and counts["outside"] > 0
    assert counts["inside"] + counts["outside"] <= report["counts"]["near"] + report["counts"]["uniform"]
    for side in ("inside", "outside"):
        tails = [report[k] for k in _tails(side)]
        if counts[f"{side}_finite_medial"] == 0:
            # Outside a sphere M* is infinite everywhere: no overestimate to measure (nan, written null).
            assert tails == [None] * 3
        else:
            assert all(np.isfinite(t) and t >= 0.0 for t in tails) and tails[0] <= tails[1] <= tails[2]
    assert report["safety_tolerance"] == pytest.approx(1e-3, rel=1e-6)  # a mesh is normalised to extent 1
    assert "unsafe_outside=" in capsys.readouterr().err
