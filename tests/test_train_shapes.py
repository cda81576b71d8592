"""Several shapes in one program (dmf.model.training.shapes, `dmf train SOURCE... --out DIR`): each shape of a
group against the same shape trained alone, on one and on two (host) devices, a stopped and resumed group
against an uninterrupted one, and the command's directories, skipped sources and names."""
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from dmf.cli import main
from dmf.cli.commands.train import sources_of
from dmf.errors import DmfInputError
from dmf.geometry import load_geometry
from dmf.model import model_io, network, training
from dmf.model.training import shapes, steps
from dmf.model.training.run_dir import shape_names

SCENES = ("torus", "capsule")


def _config(steps=20, lbfgs=0):
    # Short, and ArmijoSGD only (LBFGS adds a long compile): line searches turn float-reordering differences into different accepted
    # steps after a few dozen iterations (BUILD_NOTES), so a long run compares trajectories, not the engine.
    return dataclasses.replace(training.preset("quick"), steps=steps, lbfgs_steps=lbfgs, pool_surface=2000,
                               pool_volume=2000, pool_medial=500, log_every=5, checkpoint_every=10)


@pytest.fixture(scope="module")
def one_device_group(alone):
    config, geometries, pools, _ = alone
    return shapes.train_shapes(geometries, config, seed=0, show_progress=False, pools=pools,
                               mesh=shapes.shape_mesh(jax.devices()[:1]))


@pytest.fixture(scope="module")
def alone():
    config = _config()
    geometries = [load_geometry(s) for s in SCENES]
    pools = [training.build_pools(g, config, 0) for g in geometries]
    results = [training.train(g, config, seed=0, show_progress=False, pools=p) for g, p in zip(geometries, pools)]
    return config, geometries, pools, results


def _max_sdf_difference(a, b):
    x = jax.random.uniform(jax.random.PRNGKey(7), (4096, 3), jnp.float32, -0.6, 0.6)
    return float(jnp.max(jnp.abs(network.sdf(a, x) - network.sdf(b, x))))


def _bitwise_equal(a, b) -> bool:
    return all(np.array_equal(np.asarray(u), np.asarray(v))
               for u, v in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


@pytest.mark.slow
@pytest.mark.parametrize("devices", [1, 2])
def test_a_group_trains_each_shape_as_it_trains_alone(alone, one_device_group, devices):
    config, geometries, pools, results = alone
    assert len(jax.devices()) >= devices
    if devices == 1:
        # On a CPU the group maps its shapes through the one-shape program (steps.resolve_batching), so each
        # shape is bitwise the shape trained alone.
        assert steps.resolve_batching("auto", shapes.shape_mesh(jax.devices()[:1])) == "map"
        group = one_device_group
        for g, a in zip(group, results):
            assert _bitwise_equal(g.params, a.params)
            assert [r["loss"] for r in g.log] == [r["loss"] for r in a.log]
    else:
        # Three shapes on two devices, vmapped (the batching a GPU gets): the last fills the fourth slot, and
        # its copy is dropped.
        mesh = shapes.shape_mesh(jax.devices()[:devices])
        assert shapes.padded_count(3, mesh) == 4 and shapes.padded_count(2, mesh) == 2
        group = shapes.train_shapes(geometries + geometries[:1], config, seed=0, show_progress=False,
                                    pools=pools + pools[:1], mesh=mesh, batching="vmap")
        assert len(group) == 3
    for g, a in zip(group, results + results[:1]):
        # The same start and batches, so only float reordering in the batched kernels separates them
        # (scenes are normalised to a largest extent of 1: the bound is 1e-3 of the size).
        assert _max_sdf_difference(g.params, a.params) <= 1e-3
        assert [r["step"] for r in g.log] == [r["step"] for r in a.log]
        np.testing.assert_allclose([r["loss"] for r in g.log], [r["loss"] for r in a.log], rtol=1e-3)
    # Different shapes give different fields: the test would see a group that trained one shape K times.
    assert _max_sdf_difference(group[0].params, group[1].params) > 0.01


def test_an_unknown_batching_is_an_input_error():
    with pytest.raises(DmfInputError, match="unknown batching"):
        steps.resolve_batching("pmap", shapes.shape_mesh(jax.devices()[:1]))


@pytest.mark.slow
def test_data_parallel_training_of_one_shape_matches_one_device(alone):
    config, geometries, pools, results = alone
    mesh = training.data_parallel_mesh(jax.devices()[:2])
    assert mesh.devices.size == 2
    parallel = training.train(geometries[0], config, seed=0, show_progress=False, pools=pools[0], mesh=mesh)
    assert _max_sdf_difference(parallel.params, results[0].params) <= 1e-3
    np.testing.assert_allclose([r["loss"] for r in parallel.log], [r["loss"] for r in results[0].log], rtol=1e-3)


@pytest.mark.slow
def test_a_stopped_group_resumes_bitwise(alone, one_device_group, tmp_path):
    config, geometries, pools, _ = alone
    run = shapes.group_run_record([training.run_record(s, config, 0) for s in SCENES], list(SCENES))
    mesh = shapes.shape_mesh(jax.devices()[:1])
    ckpt = tmp_path / shapes.GROUP_CHECKPOINT
    logs = [[], []]
    shapes.train_shapes(geometries, config, seed=0, show_progress=False, pools=pools, checkpoint_path=ckpt,
                        stop_after=10, logs=logs, run=run, log_dirs=[tmp_path / "a", tmp_path / "b"], mesh=mesh)
    assert training.checkpoint_info(ckpt)[0] == 10 and (tmp_path / "a" / training.LOG).is_file()
    other = shapes.group_run_record([training.run_record(s, config, 1) for s in SCENES], list(SCENES))
    with pytest.raises(DmfInputError, match="another group"):
        shapes.train_shapes(geometries, config, seed=0, show_progress=False, pools=pools,
                            checkpoint_path=ckpt, run=other, mesh=mesh)
    rest = shapes.train_shapes(geometries, config, seed=0, show_progress=False, pools=pools,
                               checkpoint_path=ckpt, logs=logs, run=run, mesh=mesh)
    for w, r in zip(one_device_group, rest):
        for a, b in zip(jax.tree_util.tree_leaves(w.params), jax.tree_util.tree_leaves(r.params)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert [row["loss"] for row in w.log] == [row["loss"] for row in r.log]


def test_shape_names_and_the_list_file(tmp_path):
    assert shape_names(["a/bunny.ply", "b/bunny.ply", "torus", "c/bunny-2.ply"]) == ["bunny", "bunny-2", "torus",
                                                                                     "bunny-2-2"]
    (tmp_path / "m.ply").write_text("x")
    listing = tmp_path / "shapes.txt"
    listing.write_text("# meshes\nm.ply\n\n  torus  \n")

    class Args:
        source = ["sphere"]
        list = str(listing)
    assert sources_of(Args()) == ["sphere", str(tmp_path / "m.ply"), "torus"]
    Args.list = str(tmp_path / "missing.txt")
    with pytest.raises(DmfInputError, match="cannot read it"):
        sources_of(Args())


@pytest.mark.slow
def test_train_command_with_several_meshes(tmp_path, capsys):
    trimesh.creation.icosphere(2, 0.5).export(tmp_path / "ball.ply")
    trimesh.creation.box((0.8, 0.5, 0.4)).export(tmp_path / "box.ply")
    (tmp_path / "sub").mkdir()
    trimesh.creation.box((0.3, 0.5, 0.4)).export(tmp_path / "sub" / "box.ply")
    (tmp_path / "broken.ply").write_text("ply\nnot a mesh")
    out = tmp_path / "group"
    # A broken file, a scene that cannot be trained (no closed-form M) and a file given twice (spelled two ways)
    # are each skipped with one line; the group then exits 3, not 0, after a summary line (issue 25).
    argv = ["train", str(tmp_path / "ball.ply"), str(tmp_path / "broken.ply"), str(tmp_path / "box.ply"),
            str(tmp_path / "sub" / "box.ply"), "gears", str(tmp_path / "sub" / ".." / "ball.ply"), "--out", str(out),
            "--preset", "quick", "--steps", "10", "--lbfgs-steps", "0", "--quiet", "--no-ao-calibration"]
    assert main(argv) == 3
    err = capsys.readouterr().err
    skips = [line for line in err.splitlines() if "skipping" in line]
    assert len(skips) == 3 and "broken.ply" in skips[0] and "gears" in skips[1] and "closed-form" in skips[1]
    assert "the same source as source 1" in skips[2]
    assert "3 of 6 sources trained, 3 skipped" in err.splitlines()[-1]
    assert sorted(p.name for p in out.iterdir() if p.is_dir() and not p.name.startswith(".")) == ["ball", "box", "box-2"]
    for name, mesh in (("ball", "ball.ply"), ("box", "box.ply"), ("box-2", "sub/box.ply")):
        params, config = model_io.load_model(out / name)
        assert config["source_sha256"] == training.file_sha256(tmp_path / mesh)
        assert json.loads((out / name / training.METRICS).read_text())["group"]["shapes"] == 3
        assert (out / name / training.LOG).is_file()
    # The rerun finds the finished models; a bad --list and no --out are one-line errors.
    assert main(argv) == 3 and "nothing to do" in capsys.readouterr().err
    assert main(argv[:1] + argv[1:2] + argv[3:5] + argv[7:]) == 0
    assert "all 3 sources trained" in capsys.readouterr().err.splitlines()[-1]
    assert main(["train", str(tmp_path / "ball.ply"), str(tmp_path / "box.ply")]) == 2
    assert main(["train", "--list", str(tmp_path / "nope.txt"), "--out", str(tmp_path / "x")]) == 2
    assert main(argv + ["--data-parallel"]) == 2
    assert not (tmp_path / "x").exists()
