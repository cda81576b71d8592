"""dmf.model.training.run_dir, the one way a model directory is trained: `dmf train`, the library call and the
experiments' model cache give bitwise the same params for one config and seed; the presets, a table since
issue 23, give the configs of the if-chain they replaced."""
import json
import pathlib

import numpy as np
import pytest
from training_testing import icosphere_ply

from dmf import atomic
from dmf.cli import main as cli_main
from dmf.geometry import load_geometry
from dmf.model import model_io, training
from dmf.model.training import RunOptions, train_model_directory

# Captured from the if-chain `preset()` before it became PRESET_VALUES (every preset in 2D and 3D, as_dict):
# a deliberate change of a preset changes this file with it.
PRESETS_BEFORE = json.loads((pathlib.Path(__file__).parent / "preset_configs.json").read_text())


@pytest.mark.parametrize("name", training.PRESETS)
@pytest.mark.parametrize("dim", [2, 3])
def test_every_preset_is_the_config_it_was(name, dim):
    before = PRESETS_BEFORE[f"{name}/{dim}"]
    config = training.preset(name, dim)
    assert config == training.TrainConfig.from_dict(before)
    assert json.loads(json.dumps(config.as_dict())) == before
    assert set(PRESETS_BEFORE) == {f"{n}/{d}" for n in training.PRESETS for d in (2, 3)}


def _params(directory) -> dict:
    return atomic.load_npz(pathlib.Path(directory) / model_io.PARAMS)


@pytest.mark.slow
def test_dmf_train_the_library_and_the_cache_train_the_same_model(tmp_path, capsys):
    # 5 SGD steps, no LBFGS: the step's compile, shared by the three runs, is most of the time (17 s of
    # the test's 18 s at load 4 on 2 cores; each run after the first takes under 3 s).
    mesh = icosphere_ply(tmp_path)
    steps = {"steps": 5, "lbfgs_steps": 0}
    by_command = tmp_path / "command"
    assert cli_main(["train", str(mesh), "--out", str(by_command), "--preset", "quick", "--steps", "5",
                     "--lbfgs-steps", "0", "--seed", "1", "--quiet", "--no-ao-calibration"]) == 0
    by_library = tmp_path / "library"
    outcome = train_model_directory(mesh, by_library, RunOptions(preset="quick", seed=1, show_progress=False,
                                                                 **steps))
    assert outcome.directories == (by_library,) and outcome.results[0].steps_done == 5
    cached = training.trained_model(load_geometry(mesh), mesh, "quick", tmp_path / "models", seed=1, overrides=steps,
                                    show_progress=False)
    assert not cached.cached

    reference = _params(by_command)
    for directory in (by_library, cached.directory):
        params = _params(directory)
        assert set(params) == set(reference)
        for name, value in reference.items():
            assert np.array_equal(params[name], value), (directory.name, name)
        # One run record and one metrics layout, whichever caller trained it.
        assert training.model_run(model_io.load_config(directory)) == training.model_run(model_io.load_config(by_command))
        metrics = json.loads((directory / training.METRICS).read_text())
        assert list(metrics) == ["steps", "steps_done", "param_count", "wall_s", "pool_s", "final"]
        assert metrics["steps_done"] == 5

    # The same call again finds the finished run and trains nothing.
    again = train_model_directory(mesh, by_library, RunOptions(preset="quick", seed=1, show_progress=False, **steps))
    assert again.results == () and "already holds the finished model of this run" in capsys.readouterr().err
