"""`dmf fields` end to end: a mesh file and an analytic scene, in the source's own units."""
import numpy as np
import trimesh

from dmf.atomic import load_npz
from dmf.cli import main

KEYS = {"sdf": (), "closest": (3,), "medial": (), "medial_center": (3,), "bdf": ()}


def _check_keys(out, n):
    assert set(out) >= set(KEYS)
    for k, tail in KEYS.items():
        assert out[k].shape == (n, *tail), k


def test_fields_mesh_in_mesh_units(tmp_path):
    # A capsule in its own (large, offset) units: outputs must come back in those units, not normalised ones.
    s, t = 40.0, np.array([100.0, -20.0, 5.0])
    tm = trimesh.creation.capsule(height=1.0, radius=0.25, count=[48, 48])
    tm.apply_scale(s)
    tm.apply_translation(t)
    tm.export(tmp_path / "capsule.ply")
    rng = np.random.default_rng(0)
    local = rng.uniform(-0.4, 0.4, (150, 3)) * np.array([1, 1, 2.0])
    np.save(tmp_path / "p.npy", local * s + t)
    rc = main(["fields", str(tmp_path / "capsule.ply"), "--points", str(tmp_path / "p.npy"), "--out", str(tmp_path / "f.npz"), "--cap", "500"])
    assert rc == 0
    out = load_npz(tmp_path / "f.npz")
    _check_keys(out, len(local))
    seg = np.linalg.norm(local - np.clip(local[:, 2:3], -0.5, 0.5) * np.array([0, 0, 1.0]), axis=1) - 0.25
    assert np.max(np.abs(out["sdf"] - s * seg)) < 2e-3 * s
    inside = seg < -0.01
    assert inside.sum() > 10
    assert np.percentile(np.abs(out["medial"][inside] - 0.25 * s), 95) < 1.5e-3 * 1.5 * s
    # A capsule is convex: every exterior spoke is unbounded, so it reads the cap, in mesh units.
    assert np.all(out["medial"][seg > 0.01] == 500.0)
    assert np.all(out["bdf"][out["sdf"] > 0] >= out["sdf"][out["sdf"] > 0] - 1e-9)
    np.testing.assert_allclose(np.linalg.norm(local * s + t - out["closest"], axis=1), np.abs(out["sdf"]), atol=1e-6 * s)


def test_fields_scene_sphere(tmp_path):
    rng = np.random.default_rng(1)
    p = rng.uniform(-2, 2, (200, 3)).astype(np.float64)
    np.save(tmp_path / "p.npy", p)
    assert main(["fields", "sphere", "--points", str(tmp_path / "p.npy"), "--out", str(tmp_path / "f.npz")]) == 0
    out = load_npz(tmp_path / "f.npz")
    _check_keys(out, len(p))
    from dmf.geometry import scenes

    R = float(scenes.get_scene("sphere").bounds[1][0])  # the registered sphere is centred at the origin
    D = np.linalg.norm(p, axis=1)
    np.testing.assert_allclose(out["sdf"], D - R, atol=1e-5)
    inside = D < R
    np.testing.assert_allclose(out["medial"][inside], R, atol=1e-5)
    assert np.all(np.isinf(out["medial"][~inside]))
    np.testing.assert_allclose(out["medial_center"][inside], 0.0, atol=1e-4)
    np.testing.assert_allclose(out["bdf"][~inside], np.sqrt(D[~inside] ** 2 - R**2), atol=1e-4)


def test_fields_unknown_scene_is_one_line_error(tmp_path, capsys):
    np.save(tmp_path / "p.npy", np.zeros((3, 3)))
    assert main(["fields", "teapot", "--points", str(tmp_path / "p.npy"), "--out", str(tmp_path / "f.npz")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown scene" in err[0]
    assert not (tmp_path / "f.npz").exists()


def test_fields_model_dir_in_mesh_units(tmp_path):
    """`dmf fields MODEL_DIR`: the learned field at mesh points equals the network at the normalised points."""
    import jax

    from dmf.geometry.mesh import Normalization
    from dmf.model import network
    from dmf.model.model_io import save_model
    from dmf.model.training import preset

    params = network.init(jax.random.PRNGKey(0), preset("quick").network)
    norm = Normalization(center=np.array([10.0, -2.0, 3.0]), scale=0.25)
    save_model(tmp_path / "m", params, {"normalization": norm.as_dict(), "preset": "quick"})
    p = np.random.default_rng(2).uniform(-4, 4, (50, 3)) + norm.center
    np.save(tmp_path / "p.npy", p)
    assert main(["fields", str(tmp_path / "m"), "--points", str(tmp_path / "p.npy"), "--out", str(tmp_path / "f.npz")]) == 0
    out = load_npz(tmp_path / "f.npz")
    assert set(out) >= {"sdf", "closest", "medial", "medial_center", "grad"} and "bdf" not in out
    q = norm.to_normalized(p).astype(np.float32)
    phi = np.asarray(network.sdf(params, q), np.float64)
    np.testing.assert_allclose(out["sdf"], phi / norm.scale, rtol=1e-4, atol=1e-5)
    assert np.all(out["medial"] >= np.abs(out["sdf"]) * (1 - 1e-5))


def test_fields_of_a_model_with_the_backface_head_give_its_b(tmp_path):
    """`dmf fields` on a `dmf train --bdf` model writes the learned b too, in mesh units (issue 25)."""
    import dataclasses

    import jax

    from dmf.geometry.mesh import Normalization
    from dmf.model import network
    from dmf.model.model_io import save_model
    from dmf.model.training import preset

    config = dataclasses.replace(preset("quick").network, backface_head=True)
    params = network.init(jax.random.PRNGKey(1), config)
    norm = Normalization(center=np.array([1.0, 2.0, -3.0]), scale=0.5)
    save_model(tmp_path / "m", params, {"normalization": norm.as_dict(), "preset": "quick"})
    p = np.random.default_rng(3).uniform(-2, 2, (40, 3)) + norm.center
    np.save(tmp_path / "p.npy", p)
    assert main(["fields", str(tmp_path / "m"), "--points", str(tmp_path / "p.npy"), "--out", str(tmp_path / "f.npz")]) == 0
    out = load_npz(tmp_path / "f.npz")
    b = np.asarray(network.apply(params, norm.to_normalized(p).astype(np.float32)).backface, np.float64)
    np.testing.assert_allclose(out["bdf"], b / norm.scale, rtol=1e-4, atol=1e-5)


def test_fields_out_a_directory_is_one_line(tmp_path, capsys):
    np.save(tmp_path / "p.npy", np.zeros((2, 3)))
    assert main(["fields", "torus", "--points", str(tmp_path / "p.npy"), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "directory" in err[0]
