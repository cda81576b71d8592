"""Two processes on localhost (jax.distributed, gloo collectives, free ports): a group's shapes dealt to the
processes, each process's model bitwise that of its shape trained alone in this process, a killed process resumed
without its peer stopping, and a render shared by two processes equal to one process's."""
import dataclasses
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import OpenImageIO as oiio
import pytest

from dmf import atomic, distributed
from dmf.errors import DmfInputError
from dmf.geometry import load_geometry
from dmf.model import model_io, network, training

# One shape per process: every process then runs the same one-shape program, which this process compiles
# once for its references (the dealing of more shapes than processes: test_owned_shapes_are_dealt_in_turn,
# and K > 1 in one process: tests/test_train_shapes.py).
SCENES = ("torus", "capsule")
STEPS, EVERY = 30, 5
TIMEOUT_S = 600  # generous: a loaded CI machine compiles slowly


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch(args, port, count=2):
    """`dmf ARGS` as processes 0..count-1 of one run, each with one CPU device."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="--xla_force_host_platform_device_count=1")
    return [subprocess.Popen([sys.executable, "-m", "dmf.cli", *map(str, args), "--coordinator", f"127.0.0.1:{port}",
                              "--num-processes", str(count), "--process-id", str(i)],
                             env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE) for i in range(count)]


def _finish(procs):
    """(return codes, stderr texts); every process is killed on the way out, whatever happens."""
    try:
        errs = [p.communicate(timeout=TIMEOUT_S)[1].decode() for p in procs]
        return [p.returncode for p in procs], errs
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()


def _train_args(out):
    return ["train", *SCENES, "--out", out, "--preset", "quick", "--steps", STEPS, "--lbfgs-steps", 0,
            "--checkpoint-every", EVERY, "--quiet", "--no-ao-calibration"]


def test_owned_shapes_are_dealt_in_turn():
    assert distributed.owned(5, distributed.Processes(0, 2)) == [0, 2, 4]
    assert distributed.owned(5, distributed.Processes(1, 2)) == [1, 3]
    assert distributed.owned(1, distributed.ONE_PROCESS) == [0]


def test_a_process_is_named_by_its_process_id():
    """Messages name a process as --process-id does (0-based) and as its checkpoint group-checkpoint-I-of-N is."""
    assert distributed.Processes(0, 2).label == "process 0 of 2"
    assert distributed.Processes(1, 2).label == "process 1 of 2"
    assert distributed.Processes(0, 1).label == ""


@pytest.mark.slow
def test_two_processes_train_their_shapes_and_a_killed_one_resumes(tmp_path):
    out = tmp_path / "group"
    procs = _launch(_train_args(out), _free_port())
    try:
        victim_checkpoint = out / "group-checkpoint-1-of-2.npz"
        deadline = time.monotonic() + TIMEOUT_S
        while not victim_checkpoint.exists() and procs[1].poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        procs[1].send_signal(signal.SIGKILL)
        codes, errs = _finish(procs)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert victim_checkpoint.exists(), f"no checkpoint before the kill: {errs[1][-2000:]}"
    assert not (out / "capsule" / model_io.PARAMS).exists(), "process 1 finished before it was killed"
    killed_at = int(atomic.load_npz(victim_checkpoint)["step"])
    assert 0 < killed_at < STEPS
    # The peer of the killed process trains on to its end: its shape needs nothing from process 1.
    assert codes[0] == 0, errs[0][-2000:]
    assert (out / "torus" / model_io.PARAMS).exists()

    codes, errs = _finish(_launch(_train_args(out), _free_port()))
    assert codes == [0, 0], errs
    assert "nothing to do" in errs[0]
    assert f"resuming step {killed_at} of {STEPS} for 1 shapes" in errs[1]
    assert (out / "capsule" / model_io.PARAMS).exists()

    # Process 0 trained the torus, process 1 the capsule (killed and resumed). On a CPU a group runs each of
    # its shapes through the one-shape program (dmf.model.training.steps, "map"), so each model is bitwise
    # the shape trained alone in this process with the same seed: the dealing, the kill and the resume
    # changed nothing (issue 14 asks for 1e-3 of the size; scenes are normalised to a largest extent of 1).
    config = dataclasses.replace(training.preset("quick", 3), steps=STEPS, lbfgs_steps=0, checkpoint_every=EVERY)
    x = np.random.default_rng(0).uniform(-0.5, 0.5, (512, 3)).astype(np.float32)
    for name in SCENES:
        alone = training.train(load_geometry(name), config, seed=0, show_progress=False)
        params, saved = model_io.load_model(out / name)
        assert saved["source"] == name
        want, got = model_io.flatten_params(alone.params), model_io.flatten_params(params)
        assert set(want) == set(got)
        for k in want:
            np.testing.assert_array_equal(got[k], want[k], err_msg=f"{name} {k}")
    # Different shapes, different fields: a run that trained one shape twice would pass the above.
    torus, capsule = (model_io.load_model(out / s)[0] for s in ("torus", "capsule"))
    assert float(np.max(np.abs(network.sdf(torus, x) - network.sdf(capsule, x)))) > 0.01


@pytest.mark.slow
def test_two_processes_render_one_image(tmp_path):
    base = ["render", "--scene", "torus", "--tracer", "medial", "--res", "40", "32", "--shadows"]
    codes, errs = _finish(_launch(base + ["--out", tmp_path / "two.exr"], _free_port()))
    assert codes == [0, 0], errs
    from dmf.cli import main

    assert main(base + ["--out", str(tmp_path / "one.exr")]) == 0
    a, b = (oiio.ImageBuf(str(tmp_path / f"{n}.exr")) for n in ("one", "two"))
    assert list(a.spec().channelnames) == list(b.spec().channelnames)
    pa, pb = a.get_pixels(oiio.FLOAT), b.get_pixels(oiio.FLOAT)
    np.testing.assert_array_equal(np.isfinite(pa), np.isfinite(pb))
    np.testing.assert_allclose(pa[np.isfinite(pa)], pb[np.isfinite(pb)], atol=1e-5)


@pytest.mark.slow
def test_processes_given_different_arguments_stop_with_one_line(tmp_path):
    port = _free_port()
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="--xla_force_host_platform_device_count=1")
    procs = [subprocess.Popen([sys.executable, "-m", "dmf.cli", "render", "--scene", scene, "--tracer", "sphere",
                               "--res", "8", "--out", str(tmp_path / f"{scene}.exr"), "--coordinator",
                               f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(i)],
                              env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
             for i, scene in enumerate(("torus", "sphere"))]
    codes, errs = _finish(procs)
    assert codes == [2, 2], errs
    for e in errs:
        assert "different arguments" in e and "Traceback" not in e
    assert not list(tmp_path.glob("*.exr"))


def test_distributed_flags_are_checked_before_anything_starts():
    from dmf.cli import distributed_options

    class Args:
        coordinator, num_processes, process_id = "host:12", 2, None
    with pytest.raises(DmfInputError, match="go together"):
        distributed_options.check_arguments(Args())
    Args.process_id = 2
    with pytest.raises(DmfInputError, match="process-id"):
        distributed_options.check_arguments(Args())
    Args.process_id, Args.coordinator = 0, "host"
    with pytest.raises(DmfInputError, match="HOST:PORT"):
        distributed_options.check_arguments(Args())
    # The library's own check, with typed values: the same errors.
    with pytest.raises(DmfInputError, match="join-timeout"):
        distributed.check_layout(timeout_s=0.0)
    with pytest.raises(DmfInputError, match="num-processes"):
        distributed.check_layout("host:12", 0, 0)
    assert distributed.launcher_size({"SLURM_STEP_NUM_TASKS": "4"}) == (4, "srun")
    assert distributed.launcher_size({"SLURM_NTASKS": "4"}) == (1, None)  # an salloc shell: one process
    assert distributed.launcher_size({"OMPI_COMM_WORLD_SIZE": "1"}) == (1, None)


def test_coordinator_addresses_take_ipv6_in_brackets():
    """HOST:PORT or [IPv6]:PORT (issue 25: an IPv6 coordinator was refused)."""
    for good, host in (("[::1]:12355", "::1"), ("[fe80::1:2]:80", "fe80::1:2"), ("node-3.cluster:1", "node-3.cluster"),
                       ("10.0.0.2:65535", "10.0.0.2")):
        distributed.check_layout(good, 2, 0)
        assert distributed.split_address(good)[0] == host
    for bad in ("::1:12355", "[::1]", "host:0", "host:65536", "[::1:12355", "a b:1"):
        with pytest.raises(DmfInputError, match="HOST:PORT"):
            distributed.check_layout(bad, 2, 0)


def test_process_0_refuses_a_peer_given_another_coordinator_address():
    ok = [b"dmf-join", b"1", b"2", b"127.0.0.1:5000"]
    assert distributed.join_refusal(ok, 2, {}, "127.0.0.1:5000") is None
    refusal = distributed.join_refusal([*ok[:3], b"10.1.1.1:5000"], 2, {}, "127.0.0.1:5000")
    assert "--coordinator 10.1.1.1:5000" in refusal and "the same one" in refusal
    assert distributed.join_refusal(ok[:3], 2, {}, "127.0.0.1:5000") == "not a dmf process"


def test_a_process_0_whose_coordinator_is_not_itself_is_one_line(tmp_path, capsys):
    """Process 0 given a host that does not lead back to it (JAX's client then aborted with a C++ check
    failure, exit 134): one line and exit 2, before JAX starts."""
    from dmf.cli import main

    port = _free_port()
    args = ["render", "--scene", "torus", "--tracer", "sphere", "--res", "8", "--out", str(tmp_path / "a.exr"),
            "--coordinator", f"no-such-host.invalid:{port}", "--num-processes", "2", "--process-id", "0",
            "--join-timeout", "5"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "cannot reach its own coordinator address" in err[-1] and not (tmp_path / "a.exr").exists()


@pytest.mark.slow
def test_processes_given_different_coordinator_hosts_stop_with_one_line(tmp_path):
    """Process 0 given 127.0.0.2 (which reaches it here: loopback), process 1 given 127.0.0.1: the join compares
    the addresses, and both stop with one line and exit 2 instead of aborting in JAX (issue 25)."""
    port = _free_port()
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="--xla_force_host_platform_device_count=1")
    procs = [subprocess.Popen([sys.executable, "-m", "dmf.cli", "render", "--scene", "torus", "--tracer", "sphere",
                               "--res", "8", "--out", str(tmp_path / f"{i}.exr"), "--coordinator", f"{host}:{port}",
                               "--num-processes", "2", "--process-id", str(i), "--join-timeout", "20"],
                              env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
             for i, host in enumerate(("127.0.0.2", "127.0.0.1"))]
    codes, errs = _finish(procs)
    assert codes == [2, 2], errs
    for e in errs:
        assert "--coordinator" in e and "the same one" in e and "Traceback" not in e
    assert not list(tmp_path.glob("*.exr"))


def test_a_coordinator_nobody_runs_is_one_line_after_the_join_timeout(tmp_path):
    from dmf.cli import main

    port = _free_port()
    start = time.monotonic()
    assert main(["render", "--scene", "torus", "--tracer", "sphere", "--res", "8", "--out", str(tmp_path / "a.exr"),
                 "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", "1",
                 "--join-timeout", "1"]) == 2
    assert time.monotonic() - start < 60 and not (tmp_path / "a.exr").exists()
    assert main(["render", "--scene", "torus", "--tracer", "sphere", "--out", str(tmp_path / "a.exr"),
                 "--join-timeout", "0"]) == 2


def test_a_process_0_whose_peers_never_join_is_one_line_after_the_join_timeout(tmp_path, capsys):
    from dmf.cli import main

    port = _free_port()
    args = ["render", "--scene", "torus", "--tracer", "sphere", "--res", "8", "--out", str(tmp_path / "a.exr"),
            "--coordinator", f"127.0.0.1:{port}", "--num-processes", "3", "--join-timeout", "1"]
    assert main(args + ["--process-id", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "processes 1, 2 of 3 did not join within 1 s" in err[-1] and not (tmp_path / "a.exr").exists()


def test_processes_started_with_different_counts_stop_before_jax_starts(tmp_path, capsys):
    from dmf.cli import main

    port = _free_port()
    args = ["render", "--scene", "torus", "--tracer", "sphere", "--res", "8", "--out", tmp_path / "a.exr",
            "--join-timeout", "60"]
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="--xla_force_host_platform_device_count=1")
    peer = subprocess.Popen([sys.executable, "-m", "dmf.cli", *map(str, args), "--coordinator", f"127.0.0.1:{port}",
                             "--num-processes", "3", "--process-id", "1"], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    try:
        assert main([*map(str, args), "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                     "--process-id", "0"]) == 2
        assert "a process started with --num-processes 3, process 0 with 2" in capsys.readouterr().err
        _, peer_err = peer.communicate(timeout=60)
        assert peer.returncode == 2, peer_err.decode()
        assert "process 0 refused process 1" in peer_err.decode().strip().splitlines()[-1]
    finally:
        if peer.poll() is None:
            peer.kill()
            peer.wait()
    assert not (tmp_path / "a.exr").exists()


@pytest.mark.slow
@pytest.mark.skipif(not __import__("socket").has_ipv6, reason="this machine has no IPv6")
def test_two_processes_render_over_an_ipv6_coordinator(tmp_path):
    port = _free_port()
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="--xla_force_host_platform_device_count=1")
    procs = [subprocess.Popen([sys.executable, "-m", "dmf.cli", "render", "--scene", "torus", "--tracer", "sphere",
                               "--res", "8", "--out", str(tmp_path / "a.exr"), "--coordinator", f"[::1]:{port}",
                               "--num-processes", "2", "--process-id", str(i), "--join-timeout", "60"],
                              env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
             for i in range(2)]
    codes, errs = _finish(procs)
    assert codes == [0, 0], errs
    assert (tmp_path / "a.exr").is_file()
