"""`dmf train` and `dmf eval`: user errors, 2D training, the files a model directory holds, no jaxopt
warning on the way, one run per model directory (resume the same run only; --overwrite) and one writer at a
time (the lock in --out)."""
import dataclasses
import json
import os
import pathlib
import shutil
import signal
import socket
import subprocess
import sys
import time

import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from dmf import atomic
from dmf.cli import main as cli_main
from dmf.model.training.run_dir import LOCK, Terminated, default_out, out_lock, sigterm_raises
from dmf.errors import DmfInputError
from dmf.geometry import shape2d
from dmf.model import model_io, network, training
from dmf.model.training import run_dir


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


@pytest.mark.slow
def test_train_2d_silhouette(tmp_path):
    png = tmp_path / "disk.png"
    shape2d.write_disk_png(png, size=96, radius_fraction=0.3)
    out = tmp_path / "disk_model"
    assert cli_main(["train", str(png), "--preset", "quick", "--steps", "30", "--lbfgs-steps", "0", "--out", str(out), "--quiet"]) == 0
    params, config = model_io.load_model(out)
    assert config["dim"] == 2 and config["kind"] == "silhouette" and "normalization" in config
    assert network.apply(params, jnp.zeros((3, 2), jnp.float32)).grad.shape == (3, 2)
    assert (out / "train_log.csv").exists() and (out / "metrics.json").exists()
    assert list(config) == ["network", "preset", "source", "source_sha256", "kind", "dim", "normalization", "bounds",
                            "seed", "train"]
    assert len(config["bounds"]["lo"]) == len(config["bounds"]["hi"]) == 2
    assert training.load_train_config(out).steps == 30
    metrics = json.loads((out / "metrics.json").read_text())
    assert list(metrics) == ["steps", "steps_done", "param_count", "wall_s", "pool_s", "final"]
    assert metrics["steps_done"] == 30 and metrics["final"]["step"] == 30


def test_importing_training_prints_no_jaxopt_warning():
    # -W default shows the DeprecationWarnings that Python hides by default: jaxopt's must still not appear.
    run = subprocess.run([sys.executable, "-W", "default", "-c", "import dmf.model.training"], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert "JAXopt" not in run.stderr


# ---- one run per model directory (issue 12): resume the same run only, refuse another, --overwrite ----

TINY = ["--preset", "quick", "--steps", "4", "--lbfgs-steps", "0", "--checkpoint-every", "2", "--seed", "1", "--quiet",
        "--no-ao-calibration"]  # the MFAO calibration has its own tests (test_ao_defaults)


def _files(directory):
    return {p.name: p.read_bytes() for p in sorted(pathlib.Path(directory).iterdir())}


def _one_error_line(capsys):
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and err[0].startswith("dmf: error: "), err
    return err[0]


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    """Two different meshes with the same file name in two folders (x/mesh.ply, y/mesh.ply)."""
    root = tmp_path_factory.mktemp("meshes")
    a, b = root / "x" / "mesh.ply", root / "y" / "mesh.ply"
    a.parent.mkdir()
    b.parent.mkdir()
    trimesh.creation.icosphere(subdivisions=2, radius=1.0).export(a)
    trimesh.creation.box(extents=(1.0, 0.8, 0.6)).export(b)
    return a, b


@pytest.fixture(scope="module")
def model_a(meshes, tmp_path_factory):
    """A finished tiny model of mesh A (trained once for the module; tests copy it)."""
    out = tmp_path_factory.mktemp("runs") / "a"
    assert cli_main(["train", str(meshes[0]), "--out", str(out), *TINY]) == 0
    return out


@pytest.fixture
def model_dir(model_a, tmp_path):
    out = tmp_path / "d"
    shutil.copytree(model_a, out)
    return out


def test_training_mesh_b_into_mesh_as_model_is_refused_and_changes_nothing(meshes, model_dir, capsys):
    # The reproduction: before, this "resumed" A's finished run, ran 0 steps and exited 0 with A's
    # weights under B's config.json.
    before = _files(model_dir)
    capsys.readouterr()
    assert cli_main(["train", str(meshes[1]), "--out", str(model_dir), *TINY]) == 2
    line = _one_error_line(capsys)
    assert "another run" in line and "source (sha256" in line and "--overwrite" in line
    assert _files(model_dir) == before
    # Nor may B continue A's checkpoint when the model files are gone.
    for name in (model_io.PARAMS, model_io.CONFIG):
        (model_dir / name).unlink()
    before = _files(model_dir)
    assert cli_main(["train", str(meshes[1]), "--out", str(model_dir), *TINY]) == 2
    assert "holds a checkpoint of another run" in _one_error_line(capsys)
    assert _files(model_dir) == before


@pytest.mark.parametrize("change, named", [
    (["--seed", "2"], "seed (1, this run 2)"),
    (["--steps", "5"], "steps 4, this run 5"),
    (["--checkpoint-every", "3"], "checkpoint_every 2, this run 3"),
    (["--preset", "default", "--lbfgs-steps", "3", "--steps", "4"], "config ("),
])
def test_another_seed_or_config_is_refused(meshes, model_dir, capsys, change, named):
    before = _files(model_dir)
    capsys.readouterr()
    args = TINY + change  # argparse: the last value of an option wins
    assert cli_main(["train", str(meshes[0]), "--out", str(model_dir), *args]) == 2
    line = _one_error_line(capsys)
    assert named in line and "source" not in line.split("differing in")[1], line
    assert _files(model_dir) == before


def test_the_same_finished_run_is_complete_and_not_retrained(meshes, model_dir, capsys):
    before = _files(model_dir)
    capsys.readouterr()
    assert cli_main(["train", str(meshes[0]), "--out", str(model_dir), *TINY]) == 0
    assert "already holds the finished model of this run" in capsys.readouterr().err
    assert _files(model_dir) == before


def test_the_same_run_resumes_its_checkpoint_and_says_so(meshes, model_dir, capsys):
    params = atomic.load_npz(model_dir / model_io.PARAMS)
    for name in (model_io.PARAMS, model_io.CONFIG, training.METRICS):
        (model_dir / name).unlink()
    capsys.readouterr()
    assert cli_main(["train", str(meshes[0]), "--out", str(model_dir), *TINY]) == 0
    err = capsys.readouterr().err
    assert f"dmf train: resuming step 4 of 4 from {model_dir / training.CHECKPOINT}\n" in err
    resumed = atomic.load_npz(model_dir / model_io.PARAMS)
    assert set(resumed) == set(params)
    for name in params:
        np.testing.assert_array_equal(resumed[name], params[name], err_msg=name)


def test_old_format_and_corrupt_checkpoints_are_refused_with_the_way_out(meshes, model_dir, capsys):
    for name in (model_io.PARAMS, model_io.CONFIG, training.METRICS):
        (model_dir / name).unlink()
    checkpoint = model_dir / training.CHECKPOINT
    original = atomic.load_npz(checkpoint)
    # Written by an older dmf: no run record, no checksum.
    atomic.save_npz(checkpoint, {k: v for k, v in original.items() if k != "run" and not k.startswith("__")})
    capsys.readouterr()
    assert cli_main(["train", str(meshes[0]), "--out", str(model_dir), *TINY]) == 2
    line = _one_error_line(capsys)
    assert "an older dmf wrote it" in line and "--overwrite" in line
    # One weight changed after it was written, everything else intact: the checksum sees it.
    edited = dict(original)
    name = next(k for k in edited if k.startswith("params/"))
    edited[name] = edited[name] + np.float32(1e-3)
    atomic.save_npz(checkpoint, edited)
    assert cli_main(["train", str(meshes[0]), "--out", str(model_dir), *TINY]) == 2
    line = _one_error_line(capsys)
    assert "do not match their checksum" in line and "--overwrite" in line
    checkpoint.write_bytes(b"PK\x03\x04 not a zip")
    assert cli_main(["train", str(meshes[0]), "--out", str(model_dir), *TINY]) == 2
    line = _one_error_line(capsys)
    assert "not a readable checkpoint" in line and "--overwrite" in line
    assert checkpoint.read_bytes() == b"PK\x03\x04 not a zip"


def test_overwrite_trains_the_new_run(meshes, model_dir, monkeypatch):
    (model_dir / training.EVAL).write_text("{}")  # an eval of A must not survive under B's model
    seen = []
    discard = training.discard_model

    def recording_discard(directory):
        # What the directory holds when the old model goes: B's first checkpoint, and still A's model.
        seen.append((training.checkpoint_info(directory / training.CHECKPOINT),
                     model_io.is_model_directory(directory)))
        discard(directory)

    monkeypatch.setattr(run_dir, "discard_model", recording_discard)
    assert cli_main(["train", str(meshes[1]), "--out", str(model_dir), *TINY, "--overwrite"]) == 0
    (first_step, first_run), had_model = seen[0]
    assert first_step == 2 and first_run["source"]["sha256"] == training.file_sha256(meshes[1]) and had_model
    config = model_io.load_config(model_dir)
    assert config["source_sha256"] == training.file_sha256(meshes[1])
    assert training.model_run(config) == training.run_record(meshes[1], training.load_train_config(model_dir), 1)
    assert not (model_dir / training.EVAL).exists()
    step, run = training.checkpoint_info(model_dir / training.CHECKPOINT)
    assert step == 4 and run["source"] == {"sha256": training.file_sha256(meshes[1])}


def test_default_out_tells_meshes_with_one_name_apart(meshes):
    config = training.preset("quick")
    outs = [default_out(m, "quick", training.run_record(m, config, 0)) for m in meshes]
    assert outs[0] != outs[1] and all(o.parent == pathlib.Path("runs") for o in outs)
    assert outs[0].name == f"mesh-{training.file_sha256(meshes[0])[:8]}_quick"
    assert default_out("torus", "quick", training.run_record("torus", config, 0)) == pathlib.Path("runs/torus_quick")


def test_config_json_round_trips_the_config_that_trained(model_a):
    config = model_io.load_config(model_a)
    used = dataclasses.replace(training.preset("quick", 3), steps=4, lbfgs_steps=0, checkpoint_every=2)
    assert training.TrainConfig.from_dict(config["train"]) == used
    # config.json's network was the params' shapes with NetworkConfig's default σ: 16.0 for a 2.0 run.
    assert config["network"] == used.network.as_dict() and config["network"]["fourier_sigma"] == 2.0
    assert network.NetworkConfig.from_dict(config["network"]) == used.network
    assert config["seed"] == 1
    assert training.model_run(config) == training.run_record(config["source"], used, 1)


def _existing_file(tmp_path):
    (tmp_path / "f").write_text("x")
    return tmp_path / "f"


BAD_ARGUMENTS = [
    (["--steps", "-1"], "--steps"),
    (["--steps", "0", "--lbfgs-steps", "0"], "--steps"),  # 0 + 0 steps
    (["--lbfgs-steps", "-3"], "--lbfgs-steps"),
    (["--time-budget", "-1"], "--time-budget"),
    (["--time-budget", "0"], "--time-budget"),
    (["--time-budget", "nan"], "--time-budget"),
    (["--time-budget", "inf"], "--time-budget"),
    (["--checkpoint-every", "0"], "--checkpoint-every"),
    (["--seed", "-1"], "--seed"),
    (["--seed", str(2**32)], "--seed"),
]


@pytest.mark.parametrize("bad, named", BAD_ARGUMENTS, ids=[" ".join(b) for b, _ in BAD_ARGUMENTS])
def test_bad_train_arguments_are_one_line_and_write_nothing(tmp_path, capsys, bad, named):
    out = tmp_path / "o"
    assert cli_main(["train", "sphere", "--out", str(out), "--preset", "quick", "--quiet", *bad]) == 2
    assert named in _one_error_line(capsys)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("where", ["a file", "inside a file", "read-only folder"])
def test_an_out_that_cannot_be_written_is_refused_before_training(tmp_path, capsys, where):
    if where == "read-only folder" and os.geteuid() == 0:
        pytest.skip("root writes into a read-only folder: the inside-a-file case covers a failing folder")
    target = _existing_file(tmp_path)
    if where == "a file":
        out = target
    elif where == "inside a file":
        out = target / "sub" / "model"
    else:
        folder = tmp_path / "ro"
        folder.mkdir(mode=0o500)
        out = folder / "model"
    before = sorted(p.name for p in tmp_path.rglob("*"))
    assert cli_main(["train", "sphere", "--out", str(out), "--preset", "quick", "--quiet"]) == 2
    assert "--out" in _one_error_line(capsys)
    assert sorted(p.name for p in tmp_path.rglob("*")) == before and target.read_text() == "x"


def test_a_time_budget_spent_before_the_first_step_writes_no_model(tmp_path, capsys):
    out = tmp_path / "o"
    assert cli_main(["train", "sphere", "--out", str(out), "--preset", "quick", "--quiet", "--time-budget", "1e-9"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert [line.startswith("dmf: error: ") for line in err] == [False] * (len(err) - 1) + [True]  # progress, then it
    assert "--time-budget" in err[-1] and "before the first step" in err[-1]
    assert not out.exists()


# ---- one writer per --out (issue 12): a lock file naming the running pid; a dead owner's lock is taken over ----

def _write_lock(out, pid, host=None):
    out.mkdir(parents=True, exist_ok=True)
    (out / LOCK).write_text(f"{pid} {host or socket.gethostname()}\n")


def _dead_pid():
    proc = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    return int(proc.stdout)  # exited: no process has this pid unless the system reused it since


@pytest.mark.parametrize("host, named", [(None, "in use by dmf train pid {pid} (lock"),
                                         ("elsewhere", "in use by dmf train pid {pid} on host elsewhere")])
def test_a_held_lock_refuses_a_second_run(model_dir, meshes, capsys, host, named):
    # The test's own pid is alive; so is the run it stands for. The finished model would otherwise be
    # reported complete: the lock is checked first.
    before = _files(model_dir)
    _write_lock(model_dir, os.getpid(), host)
    assert cli_main(["train", str(meshes[0]), "--out", str(model_dir), *TINY]) == 2
    assert named.format(pid=os.getpid()) in _one_error_line(capsys)
    assert _files(model_dir) == {**before, LOCK: (model_dir / LOCK).read_bytes()}  # the lock is the owner's


def test_a_stale_lock_is_taken_over_and_every_run_removes_its_lock(meshes, tmp_path, capsys):
    out = tmp_path / "m"
    pid = _dead_pid()
    _write_lock(out, pid)
    assert cli_main(["train", str(meshes[0]), "--out", str(out), *TINY]) == 0
    err = capsys.readouterr().err
    assert f"dmf train: taking over the stale lock {out / LOCK} of pid {pid}, which is no longer running\n" in err
    assert (out / "params.npz").exists() and not (out / LOCK).exists()
    # refused (another run's seed) and complete runs leave no lock either
    assert cli_main(["train", str(meshes[0]), "--out", str(out), *TINY, "--seed", "2"]) == 2
    assert cli_main(["train", str(meshes[0]), "--out", str(out), *TINY]) == 0
    assert not (out / LOCK).exists()


def test_the_lock_and_the_sigterm_handler_are_put_back(tmp_path):
    previous = signal.getsignal(signal.SIGTERM)
    with pytest.raises(RuntimeError), out_lock(tmp_path), sigterm_raises():
        assert (tmp_path / LOCK).read_text() == f"{os.getpid()} {socket.gethostname()}\n"
        with pytest.raises(Terminated):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler raises at the next bytecode; this is never reached in full
        raise RuntimeError("an error in the run")
    assert signal.getsignal(signal.SIGTERM) is previous and not (tmp_path / LOCK).exists()
    (tmp_path / LOCK).write_text("")  # a lock whose owner died before writing its pid is not guessed at
    with pytest.raises(DmfInputError, match="names no pid"), out_lock(tmp_path):
        pass


def test_a_groups_processes_compare_every_training_argument():
    """Two processes of one group given different training flags must refuse together (issue 25: --bdf was
    left out of the comparison, and a group trained with and without the backface head). Every `dmf train`
    argument outside the per-process ones changes what the processes compare."""
    from dmf.cli import build_parser
    from dmf.cli.commands import train

    parser = build_parser()
    base = parser.parse_args(["train", "a.ply", "b.ply", "--out", "g"])
    reference = train.group_arguments(base, ["a.ply", "b.ply"])
    changed = {"out": "h", "preset": "quick", "steps": 3, "lbfgs_steps": 4, "seed": 5, "checkpoint_every": 6,
               "overwrite": True, "time_budget": 7.0, "data_parallel": True, "bdf": 10.0, "ao_calibration": False,
               "coordinator": "localhost:1234", "num_processes": 2}
    dests = set(vars(base)) - {"command"}  # every argument of `dmf train`, as parsed
    assert dests - set(train.PER_PROCESS_ARGUMENTS) == set(changed)  # a new flag must be added here
    for key, value in changed.items():
        args = type(base)(**{**vars(base), key: value})
        assert train.group_arguments(args, ["a.ply", "b.ply"]) != reference, key
    same = type(base)(**{**vars(base), "process_id": 1, "quiet": True})
    assert train.group_arguments(same, ["a.ply", "b.ply"]) == reference


def test_a_scene_without_a_closed_form_medial_field_is_refused_before_any_work(tmp_path, capsys):
    """`dmf train box`: one line naming the trainable scenes, exit 2, before the pools and with nothing written."""
    from dmf.geometry.scenes import TRAINABLE_SCENE_NAMES

    out = tmp_path / "m"
    assert cli_main(["train", "box", "--out", str(out), *TINY]) == 2
    err = capsys.readouterr().err
    line = [x for x in err.splitlines() if x.strip()]
    assert len(line) == 1 and "no closed-form medial field" in line[0] and "pools" not in err
    assert all(name in line[0] for name in TRAINABLE_SCENE_NAMES) and not out.exists()


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["sigint", "sigterm"])
def test_a_signal_during_the_first_lbfgs_compile_waits_for_the_step_and_checkpoints(tmp_path, monkeypatch, signum):
    """Issue 25: Ctrl-C or SIGTERM while LBFGS compiled printed "interrupted", then the process died with SIGSEGV
    (a KeyboardInterrupt raised inside XLA's compilation). Now the loop records the signal and acts on it after
    the step: the run leaves as RunInterrupted with a checkpoint at step 1, which resumes."""
    from training_testing import icosphere_ply

    from dmf.model.training import RunInterrupted, RunOptions, steps as training_steps, train_model_directory

    mesh = icosphere_ply(tmp_path)
    real_update = training_steps.lbfgs_update
    calls = []

    def signalled_first_step(*args, **kwargs):
        # The signal lands while the first step is in flight (its dispatch and compile follow), whatever the
        # compilation cache holds; a handler that raised would raise here, before the step.
        if not calls:
            calls.append(1)
            os.kill(os.getpid(), signum)
        return real_update(*args, **kwargs)

    monkeypatch.setattr(training_steps, "lbfgs_update", signalled_first_step)
    out = tmp_path / "m"
    options = RunOptions(preset="quick", steps=0, lbfgs_steps=20, checkpoint_every=10, show_progress=False)
    with run_dir.sigterm_raises(), pytest.raises(RunInterrupted) as caught:
        train_model_directory(mesh, out, options)
    assert caught.value.terminated == (signum == signal.SIGTERM)
    assert "interrupted at step 1 of 20; checkpoint written" in caught.value.line
    assert training.checkpoint_info(out / training.CHECKPOINT)[0] == 1
    monkeypatch.setattr(training_steps, "lbfgs_update", real_update)
    outcome = train_model_directory(mesh, out, options)  # resumes from step 1 and finishes
    assert outcome.results and outcome.results[0].steps_done == 19


def test_a_single_run_and_a_group_cannot_share_one_out(tmp_path, capsys):
    """Issue 25: a group's --out holds DIR/<stem>/ and its checkpoints, a single run's its model files; each
    refuses the other's folder with one line (exit 2) before any work."""
    single, group = tmp_path / "single", tmp_path / "group"
    single.mkdir()
    (single / model_io.PARAMS).write_bytes(b"")
    assert cli_main(["train", "torus", "sphere", "--out", str(single), *TINY]) == 2
    assert "holds a single run's model" in _one_error_line(capsys)
    (group / "torus").mkdir(parents=True)
    (group / "torus" / model_io.PARAMS).write_bytes(b"")
    assert cli_main(["train", "torus", "--out", str(group), *TINY]) == 2
    assert "holds a group of shapes" in _one_error_line(capsys)
    assert sorted(p.name for p in single.iterdir()) == [model_io.PARAMS]
