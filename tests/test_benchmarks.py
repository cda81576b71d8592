"""Smoke tests of every benchmark, and of the experiment flags that took over three of them (issue 23 item 4).

Each test runs the real entry point, in process, at its smallest sizes. It then reads what the run wrote and
checks that the numbers are measurements: finite, in a sane range, and with the structure the tables print.
Exit code 0 alone would pass a benchmark that measures nothing. The exact values belong to the benchmarks'
own runs (docs/benchmarks.md, BUILD_NOTES.md), not to these tests. All of them are in the slow tier.
"""
from __future__ import annotations

import json
import math
import pathlib

import jax
import numpy as np
import pytest
import trimesh
from conftest import shared_mesh
from training_testing import icosphere_ply

from benchmarks import bdf_speed, exact_fields, lost_rays, medial_trust, memory_bounds, scaling, tracer_steps, tracer_throughput, train_quality
from dmf.model import model_io, network
from dmf.model.training import preset
from experiments import bdf_table, common, mfao, physics_proxies

REPO = pathlib.Path(__file__).resolve().parents[1]


def _json(path):
    return json.loads(pathlib.Path(path).read_text())


def _finite(*values):
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


@pytest.fixture(scope="module")
def sphere_mesh(tmp_path_factory):
    return icosphere_ply(tmp_path_factory.mktemp("mesh"))


@pytest.fixture(scope="module")
def untrained_model(tmp_path_factory):
    """An untrained quick-preset network saved as a model: the benchmarks that only evaluate a model measure
    the cost of evaluating it, which does not depend on training."""
    directory = tmp_path_factory.mktemp("model") / "m"
    params = network.init(jax.random.PRNGKey(0), preset("quick").network)
    model_io.save_model(directory, params, {"dim": 3, "preset": "quick",
                                            "normalization": {"center": [0.0, 0.0, 0.0], "scale": 1.0}})
    return directory


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """One experiments model cache for the module, so that the two experiments on bunny_2k train it once."""
    return tmp_path_factory.mktemp("models")


# ---- benchmarks -------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_tracer_steps(tmp_path):
    out = tmp_path / "ts"
    assert tracer_steps.main(["--scenes", "sphere", "box", "--rays", "64", "--seeds", "0", "--cap", "200",
                              "--out", str(out)]) == 0
    res = _json(out / "results.json")
    runs = {r["scene"]: r["tracers"] for r in res["runs"]}
    # The box has no exact medial field, so the medial tracers are skipped there.
    assert set(runs["sphere"]) == {"sphere", "medial", "backface", "medial_backface"}
    assert set(runs["box"]) == {"sphere", "backface"}
    for rows in runs.values():
        assert rows["sphere"]["over_sphere_common_hits"] == 1.0 and rows["sphere"]["sphere_hits_missed"] == 0
        for r in rows.values():
            assert 1.0 <= r["mean_iterations"] <= 200 and 0 < r["hits"] <= 64
            assert _finite(r["over_sphere_common_hits"], r["max_depth_gap_common_hits"])
    # Every ray is aimed into the unit sphere: all hit, and the combined tracer misses no crossing.
    sphere = runs["sphere"]
    assert sphere["sphere"]["hits"] == 64 and sphere["medial_backface"]["crossings_missed"] == 0
    assert sphere["medial"]["mean_iterations"] < sphere["sphere"]["mean_iterations"]
    assert (out / "results.md").read_text().count("| box |") == 2


@pytest.mark.slow
def test_bdf_speed(tmp_path, sphere_mesh, monkeypatch):
    monkeypatch.chdir(REPO)  # the grid table runs `python -m benchmarks.bdf_speed` children
    out = tmp_path / "bdf_speed.json"
    assert bdf_speed.main(["--mesh", str(sphere_mesh), "--points", "400", "--corners", "4", "--grid", "12",
                           "--rounds", "1", "--brute-points", "50", "--out", str(out)]) == 0
    res = _json(out)
    (r,) = res["ratios"]
    assert r["points"] == 400 + 4 ** 3 and 0 < r["outside"] < r["points"]
    assert r["sdf"] > 0 and r["search"] > 0 and r["brute"] > 0 and _finite(r["search/sdf"], r["brute/sdf"])
    assert r["max |search − brute| / size"] < 1e-5  # the search is exact
    (g,) = res["grids"]
    assert g["grid"] == 12 and g["call"] == 0 and g["outside_cells"] > 0
    assert 0 < g["sdf_s"] <= g["total_s"] and g["relaxed_bdf_s"] >= 0


@pytest.mark.slow
def test_exact_fields(tmp_path, sphere_mesh):
    out = tmp_path / "exact"
    exact_fields.main(["--out", str(out), "--mesh", str(sphere_mesh), "--points", "30", "--repeats", "1",
                       "--grid", "12"])
    res = _json(out / "results.json")
    assert len(res["interior"]) == 3
    for r in res["interior"]:
        # docs/findings.md F2: the bisection ground truth is within a fraction of a per cent of the size.
        assert r["points"] > 0 and r["p95"] < 0.02 and r["p50"] <= r["p95"] <= r["max"] and r["ms_per_point"] > 0
    assert len(res["torus_exterior"]) == 5 and sum(r["points"] for r in res["torus_exterior"]) > 0
    b = res["bdf_grid"]
    assert b["grid"] == 12 and b["points"] == 12 ** 3 and 0 < b["outside_fraction"] < 1
    assert b["median_seconds_sdf_plus_bdf"] >= b["median_seconds_sdf_only"] > 0
    assert b["mean_gain_b_minus_sdf_outside"] >= 0  # b ≥ Φ outside
    assert "grid of sphere.ply" in (out / "results.md").read_text()


@pytest.mark.slow
def test_memory_bounds(tmp_path, untrained_model):
    out = tmp_path / "memory.json"
    assert memory_bounds.main(["--model", str(untrained_model), "--points", "2000", "--res", "16", "--work",
                               str(tmp_path / "work"), "--out", str(out)]) == 0
    runs = _json(out)["runs"]
    assert [r["name"] for r in runs] == ["baseline: fields, 1000 points", "fields, 2,000 points", "render sphere, 16²"]
    for r in runs:
        # A Python process with JAX loaded is over 50 MiB; this tiny run is far under the bound.
        assert r["rc"] == 0 and 50 < r["peak_rss_mib"] < 4096 and r["wall_s"] > 0


@pytest.mark.slow
def test_scaling(tmp_path):
    out = tmp_path / "scaling.json"
    assert scaling.main(["--ks", "1", "--batching", "vmap", "--steps", "10", "--drift-steps", "--out", str(out)]) == 0
    rows = _json(out)["throughput"]
    assert [(r["K"], r["batching"]) for r in rows] == [("sequential", "-"), (1, "vmap")]
    for r in rows:
        assert r["shape_steps_per_s"] > 0 and _finite(r["ratio"])


@pytest.mark.slow
def test_tracer_throughput_network_and_compare(tmp_path, untrained_model):
    out = tmp_path / "throughput.json"
    tracer_throughput.main(["--model", str(untrained_model), "--res", "16", "--repeats", "1", "--lanes", "256",
                            "--chunk", "256", "--grids", "--compare", "1", "--baseline-rays", "256",
                            "--out", str(out)])
    res = _json(out)
    net = res["network"]
    assert set(net["tracers"]) == {"sphere", "relaxed", "enhanced", "medial"} and net["rays"] == 256
    for rec in net["tracers"].values():
        assert rec["march_rays_per_s"] > 0 and 1 <= rec["iterations_mean"] <= 100
        assert 0 <= rec["hit_fraction"] <= 1 and rec["evaluations"] > 0 and rec["speedup_vs_fixed_100_march"] > 0
    assert net["baseline_fixed_100_s"] > 0 and net["matmul_peak_flops"] > 0
    cmp = res["compare"]
    assert set(cmp["rays_per_s"]) == {"sphere", "medial", "fixed 100 steps, Φ only",
                                      "release (all heads + ∇Φ, 100 steps)"}
    assert all(v > 0 for v in cmp["rays_per_s"].values()) and _finite(cmp["medial_over_sphere"])


@pytest.mark.slow
def test_tracer_throughput_grids(tmp_path, sphere_mesh):
    out = tmp_path / "grids.json"
    tracer_throughput.main(["--skip-network", "--grids", "12", "--grid-mesh", str(sphere_mesh), "--grid-res", "16",
                            "--repeats", "1", "--out", str(out)])
    rec = _json(out)["grids"]["resolutions"]["12"]
    assert rec["generation"]["total_s"] > 0
    for cap in ("32", "1000"):
        it = rec["caps"][cap]["iterations_mean"]
        assert set(it) == {"sdf", "raw", "raw_band", "corrected"} and all(1 <= v <= int(cap) for v in it.values())
        # Four views of the same sphere: the corrected BDF grid's silhouette is the SDF grid's.
        assert all(0.9 <= q["iou"] <= 1 for q in rec["caps"][cap]["quality"])


@pytest.mark.slow
def test_train_quality(tmp_path):
    mesh = tmp_path / "torus.ply"  # not convex, so the exterior medial metric has finite points
    trimesh.creation.torus(major_radius=1.0, minor_radius=0.35, major_sections=32, minor_sections=16).export(mesh)
    out = tmp_path / "tq"
    assert train_quality.main(["--smoke", "--scenes", str(mesh), "--out", str(out)]) == 0
    (row,) = _json(out / "train_quality_quick.json")["rows"]
    assert row["scene"] == "torus" and row["steps"] == 30 and row["train_wall_s"] > 0
    for k in train_quality.COLUMNS:
        assert _finite(row[k]) and row[k] >= 0, k
    assert row["sdf_mae_near"] < 1 and row["maximality_violation"] <= 1


# ---- the experiment flags that replaced benchmarks -----------------------------------------------------

def _run(module, argv):
    return common.main(module.NAME, module.parser(), module.run, argv)


@pytest.mark.slow
def test_physics_proxies_sweep(tmp_path, models):
    shared_mesh("bunny_2k.ply")
    out = tmp_path / "pp"
    assert _run(physics_proxies, ["--quick", "--quiet", "--sweep", "--scenes", "bunny", "--ks", "8",
                                  "--epsilons", "0.3", "1e-3", "--random-seeds", "1", "--out", str(out),
                                  "--models", str(models)]) == 0
    sw = _json(out / "results.json")["scenes"]["bunny"]["sweep"]
    assert sw["ks"] == [8] and sw["exact_candidates_s"] > 0 and sw["learned_candidates_s"] > 0
    for field in ("exact", "learned"):
        (row,) = sw[field]
        assert row["spheres"] == 8 and row["floats"] == 32
        errors = list(row["furthest"]["points"].values()) + [row["random"]]
        assert len(errors) == 3 and all(0 < e["mae_percent"] < 50 and 0 <= e["iou"] <= 1 for e in errors)
    assert [v["cells"] for v in sw["voxels"]] == [3] and sw["voxels"][0]["floats"] == 27
    assert sw["oriented_box"]["floats"] == 10 and sw["convex_hull"]["floats"] % 3 == 0
    for key in ("convex_hull", "oriented_box", "learned_unshrunk"):
        assert 0 < sw[key]["mae_percent"] < 50 and 0 <= sw[key]["iou"] <= 1
    assert "### Sweep: bunny" in (out / "results.md").read_text()


@pytest.mark.slow
def test_mfao_all_constants(tmp_path, models):
    shared_mesh("bunny_2k.ply")
    out = tmp_path / "ao"
    assert _run(mfao, ["--quick", "--quiet", "--all-constants", "--out", str(out), "--models", str(models)]) == 0
    r = _json(out / "results.json")["scenes"]["bunny"]
    assert set(r["metrics"]) == set(mfao.METHODS + mfao.ALL_CONSTANTS) and len(r["views"]) == 2
    for k, m in r["metrics"].items():
        assert 0 <= m["mae"] <= 1 and 0 <= m["saturated_fraction"] <= 1, k
    # The exact medial field is no crude quick network: its images correlate with the reference.
    for k in ("mfao_exact_release", "mfao_exact_default", "mfao_exact_calibrated"):
        assert _finite(r["metrics"][k]["pearson"]) and r["metrics"][k]["pearson"] > 0, k
        assert _finite(r["view_consistency"][k]["mean_abs_difference"]), k
    exact = r["calibration"]["exact"]
    assert set(exact) == {"calibrated", "release", "default"} and "exact_calibrated" in r["constants"]
    assert all(-1 <= exact[k]["pearson"] <= 1 for k in exact)
    assert "exact M" in (out / "results.md").read_text()


@pytest.mark.slow
def test_bdf_table_frame_time(tmp_path, models):
    out = tmp_path / "bdf"
    assert _run(bdf_table, ["--quick", "--frame-time", "--out", str(out), "--models", str(models)]) == 0
    res = _json(out / "results.json")
    assert list(res["scenes"]) == ["spheres"]
    (key,) = res["scenes"]["spheres"]["table"]
    e = res["scenes"]["spheres"]["table"][key]
    assert key == "cap1000_noshadows" and set(e) == {"ST", "BDF"}
    # Spheres has the exact BDF: fewer steps than sphere tracing, the same image.
    assert e["BDF"]["iterations"] < e["ST"]["iterations"] and e["BDF"]["agreement"] >= 0.97
    assert e["ST"]["seconds"] > 0 and _finite(e["BDF"]["time_percent"])
    text = (out / "results.md").read_text()
    assert "BDF as % of ST" in text and "| scene | cap | ST | BDF | ST (shadows) | BDF |" in text
    assert np.isclose(e["BDF"]["time_percent"], 100 * e["BDF"]["seconds"] / e["ST"]["seconds"])


@pytest.mark.slow
def test_lost_rays(tmp_path, tiny_model):
    """On the run's tiny model with the medial tracer's back-check off (a 30-step model loses rays), every
    replayed lost ray's first crossing step is described: its cosines are cosines, its M and step are lengths."""
    model, mesh = tiny_model
    out = tmp_path / "lost.json"
    assert lost_rays.main(["--model", str(model), "--mesh", str(mesh), "--rays", "2000", "--limit", "20",
                           "--out", str(out)]) == 0
    result = _json(out)
    assert 0 <= result["lost"] <= result["sphere_hits"] <= result["rays"] == 2000
    assert len(result["steps"]) <= min(20, result["lost"])
    for row in result["steps"]:
        assert -1.0001 <= row["head_cos"] <= 1.0001 and -1.0001 <= row["autodiff_cos"] <= 1.0001
        assert row["step"] > 0 and row["m"] >= 0 and row["phi"] > 0 and row["outside_box"] in (0.0, 1.0)


@pytest.mark.slow
def test_medial_trust(tmp_path, tiny_model):
    """The library's setting reproduces `dmf compare`'s tracer (the same rays, field and defaults), and every
    setting's metrics are shares and a positive ratio."""
    from dmf.cli import main as dmf_main

    model, mesh = tiny_model
    out, compare = tmp_path / "trust.json", tmp_path / "compare.json"
    settings = ["autodiff/box", "head/none/medial_check=0", "autodiff/gradient=0.1"]
    assert medial_trust.main(["--model", str(model), "--mesh", str(mesh), "--rays", "1000", "--settings", *settings,
                              "--out", str(out)]) == 0
    rows = _json(out)["rows"]
    assert [r["setting"] for r in rows] == settings
    for r in rows:
        assert all(0 <= r[k] <= 1 for k in ("lost", "same_depth", "exact_misses")) and r["ratio_per_hit"] > 0
    assert dmf_main(["compare", "--model", str(model), "--rays-from-sphere", "1000", "--tracer", "medial",
                     "--mesh", str(mesh), "--out", str(compare)]) == 0
    library = _json(compare)["metrics"]
    for key in ("lost", "same_depth", "exact_misses", "ratio_per_hit", "hits"):
        assert rows[0][key] == pytest.approx(library[key]), key
    with pytest.raises(SystemExit):
        medial_trust.main(["--model", str(model), "--mesh", str(mesh), "--settings", "sideways/box"])
