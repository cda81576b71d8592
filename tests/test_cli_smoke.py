"""One successful run of every `dmf` command, on a scene or on the run's one tiny model (conftest.tiny_model).

The fast tier's promise: each command works end to end at least once, and each check reads what the command
wrote (not only its exit code). A command added to dmf/cli/commands without a case here fails
`test_every_command_has_a_smoke_run`.
"""
import argparse
import importlib
import json
import pkgutil
import shutil

import numpy as np
import pytest

from dmf import atomic
import dmf.cli.commands as commands
from dmf.cli import main
from dmf.render.exr import read_exr


def _model_copy(tiny_model, tmp_path):
    model, mesh = tiny_model
    copy = tmp_path / "model"
    shutil.copytree(model, copy)
    return copy, mesh


def smoke_train(tiny_model, tmp_path):
    out = tmp_path / "run"
    assert main(["train", "sphere", "--out", str(out), "--preset", "quick", "--steps", "2", "--lbfgs-steps", "0",
                 "--no-ao-calibration", "--quiet"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["steps_done"] == 2 and np.isfinite(metrics["final"]["loss"])


def smoke_eval(tiny_model, tmp_path):
    model, _ = _model_copy(tiny_model, tmp_path)
    assert main(["eval", str(model), "--points", "400", "--resolution", "16"]) == 0  # test_field_safety's sizes: one compile
    report = json.loads((model / "eval.json").read_text())
    assert 0 < report["sdf_mae_near"] < 1


def smoke_fields(tiny_model, tmp_path):
    model, _ = tiny_model
    points = np.random.default_rng(0).uniform(-1, 1, (32, 3))
    np.save(tmp_path / "p.npy", points)
    assert main(["fields", str(model), "--points", str(tmp_path / "p.npy"), "--out", str(tmp_path / "f.npz")]) == 0
    fields = atomic.load_npz(tmp_path / "f.npz")
    assert fields["sdf"].shape == (32,) and fields["grad"].shape == (32, 3) and np.all(np.isfinite(fields["sdf"]))


def smoke_render(tiny_model, tmp_path):
    assert main(["render", "--scene", "torus", "--tracer", "medial", "--res", "16", "--out",
                 str(tmp_path / "r.exr")]) == 0
    channels, _ = read_exr(tmp_path / "r.exr")
    assert channels["trace.hit"].shape == (16, 16) and 0 < channels["trace.hit"].mean() < 1


def smoke_trace(tiny_model, tmp_path):
    rays = np.zeros((4, 6))
    rays[:, 0], rays[:, 3] = -3.0, 1.0  # along +x through the sphere's centre
    np.save(tmp_path / "r.npy", rays)
    assert main(["trace", "--scene", "sphere", "--tracer", "sphere", "--rays", str(tmp_path / "r.npy"),
                 "--out", str(tmp_path / "t.npz")]) == 0
    hits = atomic.load_npz(tmp_path / "t.npz")
    assert np.all(hits["hit"])


def smoke_mesh(tiny_model, tmp_path):
    import trimesh

    model, _ = tiny_model
    assert main(["mesh", str(model), "--res", "16", "--out", str(tmp_path / "m.ply"), "--quiet"]) == 0
    assert len(trimesh.load(tmp_path / "m.ply", process=False).faces) > 0


def smoke_proxies(tiny_model, tmp_path):
    model, mesh = tiny_model
    assert main(["proxies", str(model), "--mesh", str(mesh), "--spheres", "2", "--points", "128", "--out",
                 str(tmp_path / "s.json")]) == 0
    spheres = json.loads((tmp_path / "s.json").read_text())
    assert len(spheres["spheres"]) == 2


def smoke_ao(tiny_model, tmp_path):
    model, mesh = tiny_model
    assert main(["ao", str(model), "--mesh", str(mesh), "--res", "8", "--samples", "4", "--out",
                 str(tmp_path / "ao")]) == 0
    assert any((tmp_path / "ao").glob("*.exr"))


def smoke_compare(tiny_model, tmp_path):
    out = tmp_path / "c.json"
    # On an exact scene the medial tracer is safe (D3): it loses none of sphere tracing's hits, at its depth.
    assert main(["compare", "--scene", "torus", "--rays-from-sphere", "256", "--tracer", "medial", "--out",
                 str(out)]) == 0
    metrics = json.loads(out.read_text())["metrics"]
    assert metrics["rays"] == 256 and metrics["lost"] == 0 and metrics["same_depth"] >= 0.99


SMOKE = {"train": smoke_train, "eval": smoke_eval, "fields": smoke_fields, "render": smoke_render,
         "trace": smoke_trace, "mesh": smoke_mesh, "proxies": smoke_proxies, "ao": smoke_ao,
         "compare": smoke_compare}
# Commands whose smoke run lives in their own test file (a whole-pipeline command with its own fixtures).
ELSEWHERE = {"demo": "tests/test_demo.py::test_demo_writes_metrics_tracing_and_figure"}


class _CommandNames:
    """A stand-in for argparse's subparsers that records the names the command modules register."""

    def __init__(self):
        self.names = []

    def add_parser(self, name, **kwargs):
        self.names.append(name)
        return argparse.ArgumentParser(prog=name, add_help=False)


def test_every_command_has_a_smoke_run():
    recorder = _CommandNames()
    for info in pkgutil.iter_modules(commands.__path__):
        importlib.import_module(f"dmf.cli.commands.{info.name}").register(recorder)
    assert set(recorder.names) == set(SMOKE) | set(ELSEWHERE)


@pytest.mark.parametrize("command", list(SMOKE))
def test_command_smoke_run(command, tiny_model, tmp_path):
    SMOKE[command](tiny_model, tmp_path)
