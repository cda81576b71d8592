"""dmf.train, dmf.model_io and the train/eval commands on tiny shapes: pools against closed forms,
checkpoints, kill-and-resume equality, CLI errors, 2D training."""
import os
import pathlib
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dmf import atomic, model_io, network, train
from dmf.cli import main as cli_main
from dmf.geometry import load_geometry

RADIUS = 0.5  # a sphere normalised to extent 1


@pytest.fixture(scope="module")
def sphere_path(tmp_path_factory):
    import trimesh

    path = tmp_path_factory.mktemp("mesh") / "sphere.ply"
    trimesh.creation.icosphere(subdivisions=3, radius=1.0).export(path)
    return path


def test_pools_match_the_sphere_closed_form(sphere_path):
    geometry = load_geometry(sphere_path)
    config = train.preset("quick")
    pools = train.build_pools(geometry, config, seed=0)
    assert all(v.dtype in (np.float32, np.bool_) for v in pools.values())
    assert pools["surface"].shape == (config.pool_surface, 3)
    np.testing.assert_allclose(np.linalg.norm(pools["surface"], axis=1), RADIUS, atol=5e-3)
    np.testing.assert_allclose(np.sum(pools["surface"] * pools["normals"], axis=1) / RADIUS, 1.0, atol=2e-2)
    # the icosphere's facets sit up to ~4e-3 inside the sphere
    np.testing.assert_allclose(pools["volume_sdf"], np.linalg.norm(pools["volume"], axis=1) - RADIUS, atol=6e-3)
    inside = pools["medial_inside"]
    assert inside.any() and (~inside).any()
    # M⁻ = R; a few points near the centre, where spokes of a faceted sphere are ill-conditioned, are off
    err = np.abs(pools["medial_target"][inside] - RADIUS)
    assert np.median(err) < 5e-3 and np.quantile(err, 0.8) < 2e-2
    assert not pools["medial_valid"][~inside].any()  # M⁺ = ∞ outside a sphere: stored at the cap, then clipped
    np.testing.assert_allclose(pools["medial_target"][~inside], min(config.network.exterior_cap, config.outer_target_clip))
    jp = {k: jnp.asarray(v) for k, v in pools.items()}
    b1 = train.sample_batch(jp, jax.random.PRNGKey(3), config)
    b2 = train.sample_batch(jp, jax.random.PRNGKey(3), config)
    assert b1["surface"].shape == (config.surface_batch, 3) and b1["medial"].shape == (config.medial_batch, 3)
    for k in b1:
        np.testing.assert_array_equal(np.asarray(b1[k]), np.asarray(b2[k]))


def test_checkpoint_and_model_roundtrip(tmp_path, key):
    params = network.init(key, train.preset("quick").network)
    state = (jnp.arange(3.0), {"a": jnp.int32(7)})
    path = tmp_path / "ck.npz"
    train.save_checkpoint(path, params, state, 42, np.asarray(key), "sgd")
    loaded, st, step, k, phase = train.load_checkpoint(path, state)
    assert step == 42 and phase == "sgd"
    np.testing.assert_array_equal(k, np.asarray(key))
    for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(loaded)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(st[0]), np.arange(3.0))
    model_io.save_model(tmp_path / "m", params, {"preset": "quick"})
    p2, cfg = model_io.load_model(tmp_path / "m")
    assert cfg == {"preset": "quick"}
    x = jnp.full((2, 3), 0.1, jnp.float32)
    np.testing.assert_array_equal(np.asarray(network.apply(p2, x).sdf), np.asarray(network.apply(params, x).sdf))
    assert set(atomic.load_npz(tmp_path / "m" / "params.npz")) >= {"backbone/layer_0/w", "constants/exterior_cap"}
    # fields at mesh-coordinate points: lengths scaled back by the normalisation
    cfg = {"normalization": {"center": [1.0, 2.0, 3.0], "scale": 2.0}}
    pts = np.array([[1.1, 2.0, 3.0], [0.8, 2.2, 2.9]])
    f = model_io.fields_at(p2, cfg, pts)
    xn = jnp.asarray((pts - np.array([1.0, 2.0, 3.0])) * 2.0, jnp.float32)
    np.testing.assert_allclose(f["sdf"], np.asarray(network.apply(params, xn).sdf) / 2.0, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(f["medial"], np.asarray(network.medial(params, xn)) / 2.0, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(f["medial_center"], np.asarray(network.medial_center(params, xn)) / 2.0 + [1.0, 2.0, 3.0],
                               rtol=1e-5, atol=1e-6)


def _dmf(*args):
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="")
    return [sys.executable, "-m", "dmf.cli", *map(str, args)], env


def test_kill_and_resume_gives_the_uninterrupted_params(sphere_path, tmp_path):
    common = ["--preset", "quick", "--steps", "200", "--checkpoint-every", "20", "--quiet", "--seed", "3"]
    cmd_a, env = _dmf("train", sphere_path, "--out", tmp_path / "a", *common)
    cmd_b, _ = _dmf("train", sphere_path, "--out", tmp_path / "b", *common)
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
    assert ref.wait() == 0, ref.stderr.read().decode()[-2000:]
    a = atomic.load_npz(tmp_path / "a" / "params.npz")
    b = atomic.load_npz(tmp_path / "b" / "params.npz")
    assert set(a) == set(b)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    log_a = train.read_log(tmp_path / "a" / "train_log.csv")
    log_b = train.read_log(tmp_path / "b" / "train_log.csv")
    assert [r["step"] for r in log_a] == [r["step"] for r in log_b] == list(range(10, 201, 10))
    np.testing.assert_array_equal([r["loss"] for r in log_a], [r["loss"] for r in log_b])
    # it trains (from step 10 on: the medial heads start near typical radii, so the early drop is small)
    assert log_a[-1]["loss"] < 0.95 * log_a[0]["loss"]
    # and the trained model evaluates
    assert cli_main(["eval", str(tmp_path / "a"), "--points", "400", "--resolution", "24"]) == 0
    metrics = __import__("json").loads((tmp_path / "a" / "eval.json").read_text())
    for k in ("sdf_mae_near", "sdf_mae_uniform", "medial_mae_inner", "medial_median_outer", "maximality_violation",
              "orthogonality_rms", "chamfer", "timings"):
        assert k in metrics
    assert metrics["maximality_violation"] == 0.0  # M = |Φ| + softplus(·) by construction
    # A tiny net after 200 steps: its zero set must be a sphere-like surface (Φ ≡ 0 or a diverged run has
    # no zero crossing: chamfer = inf) and it must beat Φ ≡ 0 away from the surface.
    # 200 quick steps on a sphere: 0.118 at 24³ since the medial heads start at typical radii (below 0.1 before)
    assert metrics["chamfer"] < 0.15
    assert metrics["sdf_mae_near"] < 0.06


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
    from dmf import shape2d

    png = tmp_path / "disk.png"
    shape2d.write_disk_png(png, size=96, radius_fraction=0.3)
    out = tmp_path / "disk_model"
    assert cli_main(["train", str(png), "--preset", "quick", "--steps", "30", "--out", str(out), "--quiet"]) == 0
    params, config = model_io.load_model(out)
    assert config["dim"] == 2 and config["kind"] == "silhouette" and "normalization" in config
    assert network.apply(params, jnp.zeros((3, 2), jnp.float32)).grad.shape == (3, 2)
    assert (out / "train_log.csv").exists() and (out / "metrics.json").exists()
