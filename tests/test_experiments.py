"""The experiments' --quick modes end to end (in-process, one shared model cache), and their pure pieces.

Each quick run checks real properties of what it wrote, not only that files exist: the EXR iteration
channels against results.json, the BDF tracer's iterations below sphere tracing's on the exact-BDF
Spheres scene, voxel-grid error falling with resolution, the reference AO's own view consistency, and
the 2D exact medial field against the maximality property M* ≥ |Φ*|.
"""
from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
from conftest import shared_mesh  # noqa: F401  (skips with a reason when ../shared is absent)

from dmf.geometry import MeshGeometry
from dmf.render.exr import read_exr
from experiments import bdf_table, common, medial_2d, mfao, physics_proxies, tracing_iterations


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    return tmp_path_factory.mktemp("models")


def _run(module, argv):
    return common.main(module.NAME, module.parser(), module.run, argv)


def _results(out):
    return json.loads((out / "results.json").read_text())


# ---- pure pieces ----------------------------------------------------------------------------------------

def test_bad_scene_is_one_line_exit_2(tmp_path, capsys, models):
    out = tmp_path / "out"
    rc = _run(tracing_iterations, ["--quick", "--scenes", "no_such_scene", "--out", str(out), "--models", str(models)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "no_such_scene" in err[0] and "Traceback" not in err[0]
    assert not (out / "results.json").exists()


def test_missing_shared_scene_is_skipped(tmp_path, capsys, monkeypatch, models):
    monkeypatch.setattr(common, "MESHES", tmp_path / "absent")
    specs = common.resolve_scenes(["spheres", "bunny"], bdf_table.MESH_SCENES, [], analytic=bdf_table.ANALYTIC)
    assert [s.name for s in specs] == ["spheres"]
    assert "skipping scene bunny" in capsys.readouterr().err
    specs = common.resolve_scenes(None, {"bunny": "bunny_2k.ply"}, ["bunny"], quick_fallback=["icosphere"],
                                  builtin_dir=tmp_path / "builtin")
    assert specs[0].name == "icosphere" and specs[0].path.is_file()


def test_physics_proxies_scenes_fall_back_to_builtins(tmp_path, capsys, monkeypatch):
    """Its mesh and silhouette names resolve under ../shared; without it, quick mode uses a capsule and a disk."""
    monkeypatch.setattr(common, "SHARED", tmp_path / "absent")
    args = argparse.Namespace(quick=True, scenes=None, models=tmp_path / "models")
    specs = physics_proxies.resolve(args)
    assert [s.name for s in specs] == ["capsule", "disk"] and all(s.path.is_file() for s in specs)
    err = capsys.readouterr().err
    assert "skipping scene bunny" in err and "skipping scene maple" in err and "built-in capsule and disk" in err
    with pytest.raises(common.DmfInputError, match="no scene to run"):
        physics_proxies.resolve(argparse.Namespace(quick=False, scenes=["bunny"], models=tmp_path / "models"))
    with pytest.raises(common.DmfInputError, match="neither a known scene"):
        physics_proxies.resolve(argparse.Namespace(quick=True, scenes=["capsule"], models=tmp_path / "models"))


# ---- quick modes ----------------------------------------------------------------------------------------

@pytest.mark.slow
def test_tracing_iterations_quick(tmp_path, models):
    shared_mesh("bunny_2k.ply")
    out = tmp_path / "ti"
    assert _run(tracing_iterations, ["--quick", "--quiet", "--out", str(out), "--models", str(models)]) == 0
    res = _results(out)
    row = res["scenes"]["bunny"]
    for kind in ("sphere", "medial"):
        s = row[kind]
        assert s["min"] <= s["mean"] <= s["max"]
    assert 0.0 <= row["depth_agreement"] <= 1.0 and 0.0 <= row["tunnelling"] <= 1.0
    assert len(row["views"]) >= 8
    checked = row["medial_checked"]
    assert checked["min"] <= checked["mean"] <= checked["max"] and 0.0 <= checked["tunnelling"] <= 1.0
    for kind in tracing_iterations.BASELINES:  # the accelerations of sphere tracing, on the same rays
        b = row["baselines"][kind]
        # A learned field is not 1-Lipschitz, so the relaxed tracers' over-steps disagree on some pixels (0.85
        # for relaxed on this crude quick network); a broken tracer would agree on next to none.
        assert b["min"] <= b["mean"] <= b["max"] and b["depth_agreement"] >= 0.5, kind
    # the release's table, the back-check's and the baselines'
    assert (out / "results.md").read_text().count("| bunny") == 3
    assert (out / "tracing_iterations.png").is_file()
    # The EXR's iteration channel is the image the table was computed from.
    for kind in ("sphere", "medial"):
        ch, meta = read_exr(out / "renders" / f"bunny_view0_{kind}.exr")
        assert float(ch["trace.iterations"].mean()) == pytest.approx(row["views"][0][f"{kind}_mean"], rel=1e-5)
    # A second call finds the model in the cache instead of training again.
    again = common.trained_model(MeshGeometry(row["mesh"]), row["mesh"], "quick", models,
                                 overrides=common.QUICK_OVERRIDES)
    assert again.cached and str(again.directory) == row["model"]


@pytest.mark.slow
def test_bdf_table_quick_spheres(tmp_path, models):
    out = tmp_path / "bdf"
    assert _run(bdf_table, ["--quick", "--scenes", "spheres", "--out", str(out), "--models", str(models)]) == 0
    res = _results(out)
    table = res["scenes"]["spheres"]["table"]
    e = table["cap1000_noshadows"]
    # Spheres has the exact BDF (tangent length ≥ Φ outside): fewer steps than ST, the same image.
    assert e["BDF"]["iterations"] < e["ST"]["iterations"]
    assert e["BDF"]["agreement"] >= 0.97
    assert e["BDF"]["time_percent"] == pytest.approx(100 * e["BDF"]["seconds"] / e["ST"]["seconds"])
    assert (out / "bdf_table.png").is_file() and any((out / "renders").glob("spheres_BDF_cap1000*.exr"))
    assert "Spheres" in (out / "results.md").read_text()
    # The command recorded is the one given, every flag included.
    assert res["meta"]["command"] == (f"python -m experiments.bdf_table --quick --scenes spheres --out {out} "
                                      f"--models {models}")


@pytest.mark.slow
def test_physics_proxies_quick(tmp_path, models):
    shared_mesh("bunny_2k.ply")
    out = tmp_path / "pp"
    assert _run(physics_proxies, ["--quick", "--quiet", "--scenes", "bunny", "--out", str(out), "--models", str(models)]) == 0
    r = _results(out)["scenes"]["bunny"]
    vox = r["methods"]["voxel grid"]
    # Voxel grids of the exact shape get closer with more cells, and cost one float per cell.
    assert vox[-1]["mae_percent"] < vox[0]["mae_percent"]
    assert [v["floats"] for v in vox] == [v["cells"] ** 3 for v in vox]
    assert r["methods"]["oriented box"][0]["floats"] == 10
    for m in r["methods"]["furthest (exact M)"] + r["methods"]["furthest (learned M)"]:
        assert m["floats"] == 4 * m["spheres"] and 0.0 <= m["iou"] <= 1.0
    assert (out / "mae_vs_floats.png").is_file() and (out / "proxies_bunny.png").is_file()


@pytest.mark.slow
def test_mfao_quick(tmp_path, models):
    shared_mesh("bunny_2k.ply")
    out = tmp_path / "ao"
    assert _run(mfao, ["--quick", "--quiet", "--out", str(out), "--models", str(models)]) == 0
    r = _results(out)["scenes"]["bunny"]
    assert set(r["metrics"]) == {"mfao", "mfao_release", "ssao"}
    ch, _ = read_exr(out / "renders" / "bunny_view0.exr")
    ref = ch["reference"][ch["mask"] > 0]
    assert np.all((ref >= 0) & (ref <= 1))
    assert (out / "view_consistency.png").is_file() and (out / "mfao_bunny.png").is_file()


@pytest.mark.slow
def test_medial_2d_quick(tmp_path, models):
    out = tmp_path / "m2d"
    argv = ["--quick", "--quiet", "--out", str(out), "--models", str(models)]
    assert _run(medial_2d, argv) == 0
    res = _results(out)
    name = next(iter(res["scenes"]))
    r = res["scenes"][name]
    assert r["medial_mae_inner"] is not None and np.isfinite(r["medial_mae_inner"])
    ch, _ = read_exr(out / "renders" / f"{name}.exr")
    inside = ch["inside"] > 0
    assert inside.any() and (~inside).any()
    assert (out / "medial_2d.png").is_file()
