"""dmf.model.training.loop: kill-and-resume equality through `dmf train`, SIGINT/SIGTERM writing a final
checkpoint, in-process stop and resume, the log."""
import dataclasses
import json
import os
import re
import signal
import subprocess
import threading
import time

import jax.numpy as jnp
import numpy as np
import pytest
from training_testing import dmf_command, icosphere_ply

from dmf import atomic
from dmf.cli import main as cli_main
from dmf.model.training.run_dir import LOCK
from dmf.errors import DmfInputError
from dmf.geometry import load_geometry
from dmf.model import losses, training
from dmf.model.model_io import flatten_params


@pytest.fixture(scope="module")
def sphere_path(tmp_path_factory):
    return icosphere_ply(tmp_path_factory.mktemp("mesh"))


@pytest.mark.slow
def test_kill_and_resume_gives_the_uninterrupted_params(sphere_path, tmp_path):
    common = ["--preset", "quick", "--steps", "200", "--lbfgs-steps", "0", "--checkpoint-every", "20", "--quiet", "--seed", "3"]
    cmd_a, env = dmf_command("train", sphere_path, "--out", tmp_path / "a", *common)
    cmd_b, _ = dmf_command("train", sphere_path, "--out", tmp_path / "b", *common)
    ref = subprocess.Popen(cmd_a, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    victim = subprocess.Popen(cmd_b, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    checkpoint = tmp_path / "b" / "checkpoint.npz"
    deadline = time.monotonic() + 600  # generous: a loaded shared CI machine compiles slowly
    while not checkpoint.exists() and victim.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    victim.send_signal(signal.SIGKILL)
    victim.wait()
    assert checkpoint.exists(), "no checkpoint before the kill"
    assert not (tmp_path / "b" / "params.npz").exists(), "the run finished before it was killed"
    killed_at = int(atomic.load_npz(checkpoint)["step"])
    assert 0 < killed_at < 200
    resumed = subprocess.run(cmd_b, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    assert resumed.returncode == 0, resumed.stderr.decode()[-2000:]
    assert f"dmf train: resuming step {killed_at} of 200 from {checkpoint}\n" in resumed.stderr.decode()
    assert ref.wait() == 0, ref.stderr.read().decode()[-2000:]
    a = atomic.load_npz(tmp_path / "a" / "params.npz")
    b = atomic.load_npz(tmp_path / "b" / "params.npz")
    assert set(a) == set(b)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    log_a = training.read_log(tmp_path / "a" / "train_log.csv")
    log_b = training.read_log(tmp_path / "b" / "train_log.csv")
    assert [r["step"] for r in log_a] == [r["step"] for r in log_b] == list(range(10, 201, 10))
    np.testing.assert_array_equal([r["loss"] for r in log_a], [r["loss"] for r in log_b])
    # it trains (from step 10 on: the medial heads start near typical radii, so the early drop is small, and
    # the quick preset's far volume samples (σ 0.2) keep a large SDF term: 56.7 → 54.4 measured)
    assert log_a[-1]["loss"] < 0.98 * log_a[0]["loss"]
    # and the trained model evaluates
    assert cli_main(["eval", str(tmp_path / "a"), "--points", "400", "--resolution", "24"]) == 0
    metrics = json.loads((tmp_path / "a" / "eval.json").read_text())
    for k in ("sdf_mae_near", "sdf_mae_uniform", "medial_mae_inner", "medial_median_outer", "maximality_violation",
              "orthogonality_rms", "chamfer", "timings"):
        assert k in metrics
    assert metrics["maximality_violation"] == 0.0  # M = |Φ| + softplus(·) by construction
    # A tiny net after 200 steps: its zero set must be a sphere-like surface (Φ ≡ 0 or a diverged run has
    # no zero crossing: chamfer = inf) and it must beat Φ ≡ 0 away from the surface.
    # 200 quick steps on a sphere: 0.118 at 24³ since the medial heads start at typical radii (below 0.1 before)
    assert metrics["chamfer"] < 0.15
    assert metrics["sdf_mae_near"] < 0.06


def _collect(stream, chunks):
    for chunk in iter(lambda: os.read(stream.fileno(), 65536), b""):
        chunks.append(chunk)


@pytest.mark.slow
def test_sigint_and_sigterm_write_a_checkpoint_and_resume_bitwise(sphere_path, tmp_path):
    # One periodic checkpoint, at 60 of 120; the signal goes once the progress bar shows a step past it, so
    # the interrupt's checkpoint is a later one, whatever the machine's load.
    common = ["--preset", "quick", "--steps", "120", "--lbfgs-steps", "0", "--checkpoint-every", "60", "--seed", "3"]
    ref_cmd, env = dmf_command("train", sphere_path, "--out", tmp_path / "ref", *common, "--quiet")
    ref = subprocess.Popen(ref_cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    runs = {}
    # Under a background job SIGINT is ignored, children inherit that, and Python then installs no
    # KeyboardInterrupt handler: give the children SIGINT as an interactive shell would.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        for sig, code in ((signal.SIGINT, 130), (signal.SIGTERM, 143)):
            cmd, _ = dmf_command("train", sphere_path, "--out", tmp_path / sig.name, *common)
            proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
            chunks = []
            reader = threading.Thread(target=_collect, args=(proc.stderr, chunks), daemon=True)
            reader.start()
            runs[sig] = (cmd, code, proc, chunks, reader)
    finally:
        signal.signal(signal.SIGINT, previous)
    deadline = time.monotonic() + 600
    pending = dict(runs)
    while pending and time.monotonic() < deadline:
        for sig, (_, _, proc, chunks, _) in list(pending.items()):
            shown = [int(n) for n in re.findall(rb"(\d+)/120", b"".join(chunks))]
            if (shown and max(shown) > 60) or proc.poll() is not None:
                proc.send_signal(sig)
                del pending[sig]
        time.sleep(0.01)
    for sig, (cmd, code, proc, chunks, reader) in runs.items():
        out = tmp_path / sig.name
        proc.wait()
        reader.join()
        err = b"".join(chunks).decode()
        assert proc.returncode == code, (sig.name, err[-2000:])
        assert "Traceback" not in err
        match = re.fullmatch(r"dmf train: interrupted at step (\d+) of 120; checkpoint written, rerun the same "
                             r"command to resume", err.splitlines()[-1])
        assert match, (sig.name, err[-2000:])
        step = int(match.group(1))
        assert 60 < step < 120 and int(atomic.load_npz(out / "checkpoint.npz")["step"]) == step
        assert not (out / "params.npz").exists() and not (out / LOCK).exists()
        # the log holds exactly the rows an uninterrupted run has logged by then
        assert [r["step"] for r in training.read_log(out / training.LOG)] == list(range(10, step + 1, 10))
    reruns = {sig: subprocess.Popen(cmd + ["--quiet"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                    text=True)
              for sig, (cmd, *_) in runs.items()}
    assert ref.wait() == 0, ref.stderr.read().decode()[-2000:]
    a = atomic.load_npz(tmp_path / "ref" / "params.npz")
    log_a = training.read_log(tmp_path / "ref" / training.LOG)
    for sig, proc in reruns.items():
        out = tmp_path / sig.name
        err = proc.communicate()[1]
        assert proc.returncode == 0, (sig.name, err[-2000:])
        assert "dmf train: resuming step " in err
        b = atomic.load_npz(out / "params.npz")
        assert set(a) == set(b)
        for name in a:
            assert np.array_equal(a[name], b[name]), (sig.name, name)
        log_b = training.read_log(out / training.LOG)
        assert [r["step"] for r in log_b] == [r["step"] for r in log_a]
        assert [r["loss"] for r in log_b] == [r["loss"] for r in log_a]
        assert not (out / LOCK).exists()


@pytest.mark.slow  # the fast tier keeps the oracles; the slow tier also kills and resumes a real process
def test_stop_after_then_resume_in_process(sphere_path, tmp_path):
    geometry = load_geometry(sphere_path)
    config = dataclasses.replace(training.preset("quick"), steps=30, lbfgs_steps=0, checkpoint_every=25)
    pools = training.build_pools(geometry, config, 0)
    whole = training.train(geometry, config, seed=0, show_progress=False, pools=pools)
    assert isinstance(whole, training.TrainResult) and whole.steps_done == 30
    assert [r["step"] for r in whole.log] == [10, 20, 30]
    checkpoint = tmp_path / "checkpoint.npz"
    first = training.train(geometry, config, seed=0, checkpoint_path=checkpoint, show_progress=False, pools=pools,
                           stop_after=13, run=training.run_record(sphere_path, config, 0))
    # the stop step is logged and checkpointed, and the log is written beside the checkpoint
    assert first.steps_done == 13 and [r["step"] for r in first.log] == [10, 13]
    assert int(atomic.load_npz(checkpoint)["step"]) == 13
    assert [r["step"] for r in training.read_log(tmp_path / training.LOG)] == [10, 13]
    # A run killed between writing the log and the checkpoint has logged past the checkpoint: the resumed
    # run drops those rows and logs them again.
    logged_past = training.read_log(tmp_path / training.LOG) + [{"step": 20, "loss": -1.0, "seconds": 9.0}]
    # A checkpoint continues only its own run.
    run = training.run_record(sphere_path, config, 0)
    with pytest.raises(DmfInputError, match="another run: seed"):
        training.train(geometry, config, seed=1, checkpoint_path=checkpoint, show_progress=False, pools=pools,
                       run={**run, "seed": 1})
    rest = training.train(geometry, config, seed=0, checkpoint_path=checkpoint, show_progress=False, pools=pools,
                          log=logged_past, run=run)
    assert rest.steps_done == 17 and [r["step"] for r in rest.log] == [10, 13, 20, 30]
    assert rest.log[2]["loss"] == whole.log[1]["loss"]
    assert rest.log[-1]["loss"] == whole.log[-1]["loss"]
    fa, fb = flatten_params(whole.params), flatten_params(rest.params)
    for name in fa:
        np.testing.assert_array_equal(fa[name], fb[name], err_msg=name)


def test_log_round_trip_keeps_the_known_columns(tmp_path):
    log = [{"step": 10, "loss": 1.5, "eikonal": 0.25, "seconds": 0.5}, {"step": 20, "loss": 1.0, "seconds": 1.0}]
    training.write_log(tmp_path / "log.csv", log)
    header = (tmp_path / "log.csv").read_text().splitlines()[0]
    assert header == "step,loss,eikonal,seconds"  # LOG_COLUMNS' order, only the columns a row has
    assert training.read_log(tmp_path / "log.csv") == log
    assert training.read_log(tmp_path / "missing.csv") == []
    training.write_log(tmp_path / "empty.csv", [])
    assert (tmp_path / "empty.csv").read_text().strip() == "step,loss,seconds"


@pytest.mark.slow
def test_plain_gradient_descent_logs_its_loss_as_the_weighted_sum_of_its_terms():
    # jaxopt.GradientDescent's state keeps no value: its loss rides in the aux (solvers.make_solver), from the
    # evaluation its terms come from. (ArmijoSGD's value and aux come from different evaluations.)
    config = dataclasses.replace(training.preset("quick"), solver="gd", steps=6, lbfgs_steps=0, log_every=3,
                                 pool_surface=500, pool_volume=500, pool_medial=200,
                                 learning_rate=1e-6)  # the zero-set weight of 1e4 makes plain GD diverge at 1e-3
    result = training.train(load_geometry("sphere"), config, seed=0, show_progress=False)
    assert [row["step"] for row in result.log] == [3, 6]
    for row in result.log:
        progress = jnp.float32(row["step"] - 1) / jnp.float32(6)
        weighted = sum(float(losses.curvature_weight(config.weights.curvature, progress)) * v if name == "curvature"
                       else getattr(config.weights, name) * v for name, v in row.items() if name in losses.TERMS)
        assert np.isfinite(row["loss"])
        np.testing.assert_allclose(row["loss"], weighted, rtol=1e-4)


def test_a_diverging_run_is_one_line_and_exit_1(monkeypatch, capsys):
    from dmf import cli

    args = cli.build_parser().parse_args(["train", "torus"])

    def diverge(args):
        raise FloatingPointError("loss became nan at step 10")  # what training.run_loop raises

    args.func = diverge
    monkeypatch.setattr(cli, "build_parser", lambda: type("Parser", (), {"parse_args": lambda self, argv: args})())
    assert cli.main(["train", "torus"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["dmf: error: training diverged: loss became nan at step 10"]
