"""MFAO defaults that work (issue 13 item 5): a model without ao.json gets DEFAULT_CONSTANTS, which vary on a
shape with occlusion where the release's saturate; `dmf train` calibrates and stores ao.json, and a failing
calibration leaves a valid model on the defaults."""
import json

import numpy as np
import pytest
import trimesh

from dmf.apps import ambient_occlusion as ao
from dmf.atomic import load_npz
from dmf.cli import main
from dmf.geometry.exact import ExactMesh
from dmf.geometry.mesh import Mesh, normalize_mesh
from dmf.model import model_io


def _plates() -> trimesh.Trimesh:
    """Four parallel 1 x 1 plates 0.17 apart (48 faces): the faces between them are occluded, the outer ones open."""
    plates = []
    for k in range(4):
        p = trimesh.creation.box(extents=(1.0, 1.0, 0.08))
        p.apply_translation((0.0, 0.0, 0.25 * k))
        plates.append(p)
    return trimesh.util.concatenate(plates)


def _mfao_vs_reference(constants, exact, points, faces, reference) -> dict:
    m = exact.medial_field(points + constants.epsilon * exact.face_normals[faces])[0]
    v = np.asarray(ao.mfao(np.minimum(m, 1e6).astype(np.float32), constants.a, constants.p, constants.bias,
                           constants.floor))
    return {"saturated": float(np.mean(v >= 1.0)), "pearson": ao.pearson(v, reference)}


def test_uncalibrated_model_gets_default_constants_that_do_not_saturate(tmp_path):
    # No ao.json: the defaults, never the release's.
    assert ao.load_constants(tmp_path) == (ao.DEFAULT_CONSTANTS, "default")
    t = _plates()
    mesh, _ = normalize_mesh(Mesh(np.asarray(t.vertices, np.float64), np.asarray(t.faces, np.int64)))
    exact = ExactMesh(mesh)
    points, faces = ao.calibration_points(exact, 512, 0)
    reference = ao.reference_ao(exact, points, faces, 64)
    assert reference.std() > 0.1  # the shape does occlude
    default = _mfao_vs_reference(ao.DEFAULT_CONSTANTS, exact, points, faces, reference)
    assert default["saturated"] < 0.5
    assert np.isfinite(default["pearson"]) and default["pearson"] > 0.5
    # Why the default changed: the release's constants reach 1 at M > 0.047 (half the gap here), so they say
    # "open" everywhere at our normalisation (largest extent 1).
    release = _mfao_vs_reference(ao.RELEASE_CONSTANTS, exact, points, faces, reference)
    assert release["saturated"] > 0.9


# `dmf train` runs a few steps only: a network that short is no surface to trace (its SDF is < 0 nearly
# everywhere after 20 steps) and LBFGS takes minutes to compile on this CPU. So, as in test_ao_views, the
# analytic torus stands in for the trained network wherever the commands look the field up (the end-of-training
# calibration and `dmf trace`): what is tested is the plumbing (train → ao.json → trace uses it), on a field whose
# AO varies. The torus mesh is 0.94 wide; dmf normalises it to 1, so the stand-in is the torus scaled by 1/0.94.
TRAIN = ["--preset", "quick", "--steps", "3", "--lbfgs-steps", "0", "--seed", "0", "--quiet"]
R, r = 0.35, 0.12


@pytest.fixture
def torus_stands_in(monkeypatch):
    from dmf.fields import Field, field_from_scene
    from dmf.geometry import scenes

    s = 1.0 / (2 * (R + r))
    analytic = field_from_scene(scenes.torus(R * s, r * s))
    stub = Field(name="stub", sdf=analytic.sdf, medial=analytic.medial)
    monkeypatch.setattr("dmf.fields.field_from_network", lambda *a: stub)
    monkeypatch.setattr("dmf.apps.sources.field_from_network", lambda *a: stub)


@pytest.fixture(scope="module")
def torus_mesh(tmp_path_factory):
    mesh = tmp_path_factory.mktemp("ao_defaults") / "torus.ply"
    trimesh.creation.torus(R, r, major_sections=32, minor_sections=16).export(mesh)
    return mesh


def _trace_mfao(model, tmp_path) -> dict:
    """`dmf trace --ao mfao` of rays straight down onto the ring (mesh units: the torus's axis is z)."""
    g = np.linspace(-0.45, 0.45, 10)
    x, y = (v.ravel() for v in np.meshgrid(g, g))
    rays = np.stack([x, y, np.full_like(x, 2.0), 0 * x, 0 * x, -np.ones_like(x)], axis=1)
    np.save(tmp_path / "rays.npy", rays)
    assert main(["trace", "--model", str(model), "--tracer", "sphere", "--rays", str(tmp_path / "rays.npy"),
                 "--ao", "mfao", "--out", str(tmp_path / "t.npz")]) == 0
    return load_npz(tmp_path / "t.npz")


@pytest.mark.slow
def test_train_writes_calibrated_constants_and_trace_mfao_varies(torus_mesh, torus_stands_in, tmp_path, capsys):
    model = tmp_path / "model"
    assert main(["train", str(torus_mesh), "--out", str(model), *TRAIN]) == 0
    assert "dmf train: calibrating MFAO" in capsys.readouterr().err
    stored = json.loads((model / ao.AO_FILE).read_text())
    constants, which = ao.load_constants(model)
    assert which == "calibrated" and all(np.isfinite(constants))
    assert stored["points"] > 0 and stored["calibrated"]["mse"] <= stored["default"]["mse"] + 1e-9
    assert stored["calibrated"]["saturated_fraction"] < 0.9 and stored["calibrated"]["pearson"] > 0.3
    t = _trace_mfao(model, tmp_path)
    hit_ao = t["ao"][t["hit"]]
    assert t["hit"].sum() >= 20 and hit_ao.std() > 1e-3  # not all 1.0 (nor any other constant)
    assert np.mean(hit_ao >= 1.0) < 0.9


@pytest.mark.slow
def test_failing_calibration_leaves_a_valid_model_on_the_defaults(torus_mesh, torus_stands_in, tmp_path, monkeypatch,
                                                                  capsys):
    out = tmp_path / "model"
    out.mkdir()
    # An ao.json of an older run here: stale once a new model is written, whatever the calibration does.
    ao.save_constants(out, ao.RELEASE_CONSTANTS, {})

    def broken(*args, **kwargs):
        raise RuntimeError("embree is unavailable\nsecond line")

    monkeypatch.setattr(ao, "calibrate_on_mesh", broken)
    capsys.readouterr()
    assert main(["train", str(torus_mesh), "--out", str(out), *TRAIN]) == 0
    err = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert len(err) == 1 and "MFAO calibration failed (RuntimeError: embree is unavailable)" in err[0]
    assert model_io.is_model_directory(out) and model_io.load_model(out)[1]["train"]["steps"] == 3
    assert not (out / ao.AO_FILE).exists()
    assert ao.load_constants(out) == (ao.DEFAULT_CONSTANTS, "default")


@pytest.mark.slow
def test_no_ao_calibration_flag(torus_mesh, tmp_path, capsys):
    out = tmp_path / "model"
    capsys.readouterr()
    assert main(["train", str(torus_mesh), "--out", str(out), "--no-ao-calibration", *TRAIN]) == 0
    assert model_io.is_model_directory(out) and not (out / ao.AO_FILE).exists()
    assert "calibrating MFAO" not in capsys.readouterr().err
