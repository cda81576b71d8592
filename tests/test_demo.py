"""`dmf demo`: a shortened run writes every file, the four quality metrics and the tracing figures, and one
figure of the expected layout; bad arguments are refused in one line with exit 2 before anything is written.

The quick test stands in the network's initial params for the training (as test_readme_snippets does): the
ArmijoSGD step's compile is most of a short run's time (training took 162 s of a 224 s run at load 11),
and `dmf train`'s tests cover it. The slow test runs the demo's own 5-step training."""
import dataclasses
import json
import math
import struct

import jax
import pytest

from dmf.cli import main as cli_main
from dmf.cli.commands import demo
from dmf.geometry import load_geometry
from dmf.model import network, training
from dmf.model.training import run_dir

FILES = ("slice.exr", "slice.png", "torus.ply", "model/params.npz", "model/config.json", "render_sphere.exr",
         "render_medial.exr", "render_sphere.png", "render_medial.png", "demo.png", "summary.json")


def png_size(path) -> tuple[int, int]:
    """(width, height) from a PNG's IHDR chunk, after checking the signature."""
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR"
    return struct.unpack(">II", head[16:24])


@pytest.fixture
def small_quick(monkeypatch):
    """The quick preset with pools and batches an eighth of its own, and fewer evaluation points: the exact
    medial field of the pools and of the evaluation points is most of a short run's time, not what is tested."""
    preset = training.preset

    def smaller(name, dim=3):
        cfg = preset(name, dim)
        return dataclasses.replace(cfg, pool_surface=512, pool_volume=512, pool_medial=128, surface_batch=64,
                                   volume_batch=64, medial_batch=32) if name == "quick" else cfg

    monkeypatch.setattr(training, "preset", smaller)
    monkeypatch.setattr(run_dir, "preset", smaller)  # where the demo's training (dmf train's) reads it
    monkeypatch.setattr(demo, "EVAL_POINTS", 300)


def check_demo_run(out, capsys):
    argv = ["demo", "--out", out, "--steps", 5, "--lbfgs-steps", 0, "--res", 16, "--render-res", 24]
    assert cli_main([str(a) for a in argv]) == 0
    for name in FILES:
        assert (out / name).is_file(), name
    summary = json.loads((out / "summary.json").read_text())
    quality = summary["quality"]
    assert set(quality["metrics"]) == set(demo.TARGETS) == {"sdf_mae_near", "medial_mae_inner",
                                                           "medial_median_outer", "maximality_violation"}
    for key, value in quality["metrics"].items():
        assert isinstance(value, float) and math.isfinite(value) and value >= 0, key
        assert quality["met"][key] == (value <= demo.TARGETS[key])
    assert 0 <= quality["metrics"]["maximality_violation"] <= 1
    tracers = summary["tracers"]
    # The demo renders with `dmf render`'s defaults: the library's medial settings, the CLI's ε and cap.
    from dmf.cli import options
    from dmf.render.tracers import Tracer

    library = Tracer("medial")
    settings = summary["tracer_settings"]
    assert "ratio_hit" in tracers and settings["understep"] == options.UNDERSTEP
    assert settings["epsilon"] == pytest.approx(options.EPSILON) and settings["max_iterations"] == options.MAX_ITERATIONS
    for key in ("medial_check", "medial_scale", "medial_retry", "medial_cap", "cone"):
        assert settings[key] == getattr(library, key), key
    # An untrained or 5-step model may be hit nowhere: then the ratio of the per-hit-pixel means is null (strict JSON), else
    # the quotient of the two means.
    if tracers["sphere"]["hit_fraction"] > 0 and tracers["medial"]["hit_fraction"] > 0:
        assert tracers["ratio_hit"] > 0 and tracers["ratio_hit"] == pytest.approx(
            tracers["medial"]["mean_iterations_hit"] / tracers["sphere"]["mean_iterations_hit"])
    else:
        assert tracers["ratio_hit"] is None
    for name in ("sphere", "medial"):
        assert 0 < tracers[name]["mean_iterations_all"] <= 100  # the cap, demo's and `dmf render`'s
    assert 0 <= tracers["depth_agreement"] <= 1
    # lost and same depth are shares of sphere tracing's hits (None without one); the lost rays are misses and
    # the same-depth ones hits, so the two never sum past 1.
    if tracers["sphere"]["hit_fraction"] > 0:
        assert 0 <= tracers["lost"] <= 1 and 0 <= tracers["same_depth"] <= 1
        assert tracers["lost"] + tracers["same_depth"] <= 1 + 1e-12
    else:
        assert tracers["lost"] is None and tracers["same_depth"] is None
    assert tracers["same_depth_tolerance"] == pytest.approx(1e-3 * 2 * (demo.MAJOR + demo.MINOR), rel=1e-3)
    # 2 rows of 3 panels at the figure's fixed size and dpi.
    w, h = demo.FIGURE_INCHES
    assert png_size(out / "demo.png") == (round(w * demo.FIGURE_DPI), round(h * demo.FIGURE_DPI)) == (1350, 800)
    printed = capsys.readouterr().out
    for label in ("medial / sphere", "depth agreement", "lost", "same depth", *demo.LABELS.values()):
        assert label in printed, label


def untrained_model(mesh_path, model, steps, lbfgs_steps, seed=0):
    """The model directory `train_quick_model` writes, holding the quick network's initial params."""
    geometry = load_geometry(mesh_path)
    config = training.preset("quick", geometry.dim)
    params = network.init(jax.random.PRNGKey(seed), config.network)
    config_dict = training.model_config(params, config, preset="quick", source=mesh_path, geometry=geometry, seed=seed)
    model.mkdir(parents=True, exist_ok=True)
    training.save_trained_model(model, params, config_dict, [], {"steps_done": 0})


def test_demo_writes_metrics_tracing_and_figure(tmp_path, capsys, small_quick, monkeypatch):
    monkeypatch.setattr(demo, "train_quick_model", untrained_model)
    check_demo_run(tmp_path / "demo", capsys)


@pytest.mark.slow
def test_demo_with_its_own_training(tmp_path, capsys, small_quick):
    check_demo_run(tmp_path / "demo", capsys)
    assert json.loads((tmp_path / "demo" / "model" / "metrics.json").read_text())["steps_done"] == 5


@pytest.mark.parametrize("extra, phrase", [
    (["--render-res", "5"], "--render-res"),
    (["--res", "4"], "--res"),
    (["--steps", "-1"], "--steps"),
    (["--steps", "0", "--lbfgs-steps", "0"], "not both 0"),
])
def test_demo_refuses_bad_arguments_and_writes_nothing(tmp_path, capsys, extra, phrase):
    out = tmp_path / "demo"
    assert cli_main(["demo", "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("dmf: error:") and phrase in err[0]
    assert list(tmp_path.iterdir()) == []


def test_demo_refuses_an_out_that_is_a_file(tmp_path, capsys):
    out = tmp_path / "taken"
    out.write_text("mine")
    assert cli_main(["demo", "--out", str(out), "--render-res", "16"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--out" in err[0] and "file" in err[0]
    assert out.read_text() == "mine" and [p.name for p in tmp_path.iterdir()] == ["taken"]
