"""The `dmf ao` pipeline on whole views: a model loaded with its mesh, the numpy medial and normal functions,
and `ao_images`, end to end through the command (an analytic field stands in for the trained network)."""
import json

import jax
import numpy as np
import pytest
import trimesh

from dmf.apps import ao_views
from dmf.cli import main
from dmf.fields import Field, field_from_scene
from dmf.geometry import scenes
from dmf.model import model_io, network, training
from dmf.render.exr import read_exr


def test_field_medial_numpy_is_the_field_in_chunks():
    field = field_from_scene(scenes.torus(0.35, 0.12))
    medial_at, normal_at = ao_views.field_medial_numpy(field, None, chunk=8)
    x = np.random.default_rng(0).uniform(-0.5, 0.5, (21, 3))  # not a multiple of the chunk
    m, n = medial_at(x), normal_at(x)
    assert m.dtype == n.dtype == np.float64 and m.shape == (21,) and n.shape == (21, 3)
    np.testing.assert_allclose(m, np.asarray(field.medial(None, np.float32(x))[2]), rtol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, rtol=1e-5)


def _stub_model(tmp_path):
    params = network.init(jax.random.PRNGKey(0), training.preset("quick").network)
    model_io.save_model(tmp_path / "model", params, {"dim": 3, "normalization": {"center": [0.0, 0.0, 0.0], "scale": 1.0}})
    return tmp_path / "model"


@pytest.mark.slow
def test_ao_command_writes_images_metrics_and_calibration(tmp_path, monkeypatch, capsys):
    """The command's plumbing on a torus: the analytic field stands in for the trained network."""
    torus = scenes.torus(0.35, 0.12)
    analytic = field_from_scene(torus)
    stub = Field(name="stub", sdf=analytic.sdf, medial=analytic.medial)
    monkeypatch.setattr("dmf.fields.field_from_network", lambda *a: stub)
    model = _stub_model(tmp_path)
    mesh = tmp_path / "torus.ply"
    trimesh.creation.torus(0.35, 0.12, major_sections=32, minor_sections=16).export(mesh)
    out = tmp_path / "ao"
    assert main(["ao", "calibrate", str(model), "--mesh", str(mesh), "--points", "256", "--samples", "32"]) == 0
    stored = json.loads((model / "ao.json").read_text())
    assert set(stored["constants"]) == {"a", "p", "epsilon", "bias", "floor"}
    assert stored["calibrated"]["mse"] <= stored["release"]["mse"] + 1e-9
    assert main(["ao", str(model), "--mesh", str(mesh), "--out", str(out), "--res", "16", "--samples", "16"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["constants"]["which"] == "calibrated"
    assert {"mfao", "ssao"} <= set(metrics["mean"])
    assert (out / "ao.png").is_file()
    channels, _ = read_exr(out / "view0.exr")
    assert {"mfao", "ssao", "reference", "mask"} <= set(channels)
    assert main(["ao", str(model), "--mesh", str(mesh), "--out", str(out), "--res", "4"]) == 2
    assert main(["ao", "calibrate", str(model), str(model), "--mesh", str(mesh)]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "--res must be" in err
