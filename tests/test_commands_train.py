"""`dmf train` and `dmf eval`: user errors, 2D training, the files a model directory holds, and no jaxopt
warning on the way."""
import json
import subprocess
import sys

import jax.numpy as jnp

from dmf.cli import main as cli_main
from dmf.geometry import shape2d
from dmf.model import model_io, network, training


def test_cli_user_errors(tmp_path, capsys):
    assert cli_main(["train", str(tmp_path / "missing.ply"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("dmf: error:")
    assert not (tmp_path / "o").exists()
    assert cli_main(["eval", str(tmp_path)]) == 2
    assert "not a model directory" in capsys.readouterr().err
    bad = tmp_path / "bad.ply"
    bad.write_text("not a mesh")
    assert cli_main(["train", str(bad), "--out", str(tmp_path / "o2")]) == 2


def test_train_2d_silhouette(tmp_path):
    png = tmp_path / "disk.png"
    shape2d.write_disk_png(png, size=96, radius_fraction=0.3)
    out = tmp_path / "disk_model"
    assert cli_main(["train", str(png), "--preset", "quick", "--steps", "30", "--out", str(out), "--quiet"]) == 0
    params, config = model_io.load_model(out)
    assert config["dim"] == 2 and config["kind"] == "silhouette" and "normalization" in config
    assert network.apply(params, jnp.zeros((3, 2), jnp.float32)).grad.shape == (3, 2)
    assert (out / "train_log.csv").exists() and (out / "metrics.json").exists()
    assert list(config) == ["network", "preset", "source", "kind", "dim", "normalization", "seed", "train"]
    assert training.load_train_config(out).steps == 30
    metrics = json.loads((out / "metrics.json").read_text())
    assert list(metrics) == ["steps", "steps_done", "param_count", "wall_s", "pool_s", "final"]
    assert metrics["steps_done"] == 30 and metrics["final"]["step"] == 30


def test_importing_training_prints_no_jaxopt_warning():
    # -W default shows the DeprecationWarnings that Python hides by default: jaxopt's must still not appear.
    run = subprocess.run([sys.executable, "-W", "default", "-c", "import dmf.model.training"], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert "JAXopt" not in run.stderr
