"""Mesh loading (dmf.geometry.mesh): formats, normalisation, and every bad input with its one-line error and exit code 2."""
import os
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from dmf.cli import main
from dmf.errors import MeshError
from dmf.geometry.mesh import MeshWarning, load_mesh, load_normalized_mesh, normalization_of, normalize_mesh

BAD_FILES = {
    "garbage.ply": (b"garbage\x00\x01 not a ply", "cannot read mesh"),
    "empty.obj": (b"", "is empty"),
    "points.obj": (b"v 0 0 0\nv 1 0 0\nv 0 1 0\n", "not made of triangles"),
    "lines.obj": (b"v 0 0 0\nv 1 0 0\nv 0 1 0\nl 1 2\nl 2 3\n", "not made of triangles"),
    "cloud.ply": (
        b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n",
        "not made of triangles",
    ),
    "nan.obj": (b"v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n", "non-finite coordinates"),
    "inf.off": (b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 inf 0\n3 0 1 2\n", "non-finite coordinates"),
    "degenerate.obj": (b"v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\nf 1 3 2\n", "degenerate faces only"),
    "solid.stl": (b"solid x\nendsolid x\n", "is empty"),
    "mesh.xyz": (b"1 2 3\n", "unknown mesh format"),
}


@pytest.mark.parametrize("name", sorted(BAD_FILES))
def test_bad_mesh_raises_one_line_reason(tmp_path, name):
    content, reason = BAD_FILES[name]
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(MeshError, match=reason) as e:
        load_mesh(path)
    assert "\n" not in str(e.value)


def test_missing_and_directory(tmp_path):
    with pytest.raises(MeshError, match="not found"):
        load_mesh(tmp_path / "nope.ply")
    with pytest.raises(MeshError, match="directory"):
        load_mesh(tmp_path)


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads files whatever their mode")
def test_unreadable(tmp_path):
    path = tmp_path / "locked.ply"
    trimesh.creation.box().export(path)
    path.chmod(0)
    with pytest.raises(MeshError, match="not readable"):
        load_mesh(path)


@pytest.mark.parametrize("name", ["nan.obj", "degenerate.obj", "garbage.ply", "mesh.xyz"])
def test_cli_bad_mesh_exit_2_one_line_nothing_written(tmp_path, capsys, name):
    content, reason = BAD_FILES[name]
    path = tmp_path / name
    path.write_bytes(content)
    np.save(tmp_path / "p.npy", np.zeros((4, 3)))
    out = tmp_path / "f.npz"
    rc = main(["fields", str(path), "--points", str(tmp_path / "p.npy"), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("dmf: error:") and reason in err[0]
    assert not out.exists() and not any(p.name.startswith(".f.") for p in tmp_path.iterdir())


def test_cli_subprocess_no_traceback(tmp_path):
    np.save(tmp_path / "p.npy", np.zeros((4, 3)))
    r = subprocess.run(
        [sys.executable, "-m", "dmf.cli", "fields", str(tmp_path / "missing.obj"), "--points", str(tmp_path / "p.npy"), "--out", str(tmp_path / "f.npz")],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and r.stderr.strip().count("\n") == 0 and "not found" in r.stderr


@pytest.mark.parametrize("bad", [np.zeros((4, 2)), np.zeros(5), np.array([[0, 0, np.nan]])])
def test_cli_bad_points(tmp_path, capsys, bad):
    trimesh.creation.box().export(tmp_path / "box.ply")
    np.save(tmp_path / "p.npy", bad)
    rc = main(["fields", str(tmp_path / "box.ply"), "--points", str(tmp_path / "p.npy"), "--out", str(tmp_path / "f.npz")])
    assert rc == 2 and "points" in capsys.readouterr().err


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".stl", ".off"])
def test_formats_load_the_same_shape(tmp_path, suffix):
    tm = trimesh.creation.annulus(r_min=0.3, r_max=1.0, height=0.5, sections=24)
    path = tmp_path / f"shape{suffix}"
    tm.export(path)
    mesh = load_mesh(path)
    assert mesh.vertices.dtype == np.float64 and mesh.faces.dtype == np.int64
    assert mesh.vertices.flags.c_contiguous and mesh.faces.flags.c_contiguous
    assert len(mesh.faces) == len(tm.faces)
    np.testing.assert_allclose(trimesh.Trimesh(mesh.vertices, mesh.faces).volume, tm.volume, rtol=1e-5)


def test_inverted_mesh_is_reoriented(tmp_path):
    tm = trimesh.creation.icosphere(subdivisions=2)
    path = tmp_path / "inverted.ply"
    trimesh.Trimesh(tm.vertices, tm.faces[:, ::-1], process=False).export(path)
    with pytest.warns(MeshWarning, match="inward-facing"):
        mesh = load_mesh(path)
    assert trimesh.Trimesh(mesh.vertices, mesh.faces).volume > 0


def test_normalisation_median_centre_unit_extent_and_inverse():
    tm = trimesh.creation.box(extents=(2.0, 4.0, 1.0))
    tm.apply_translation([10.0, -3.0, 7.0])
    from dmf.geometry.mesh import mesh_from_trimesh

    mesh = mesh_from_trimesh(tm)
    norm = normalization_of(mesh)
    np.testing.assert_allclose(norm.center, np.median(mesh.vertices, axis=0))
    unit, _ = normalize_mesh(mesh)
    assert np.isclose(unit.extent, 1.0)
    x = np.random.default_rng(0).normal(size=(10, 3))
    np.testing.assert_allclose(norm.to_mesh(norm.to_normalized(x)), x, atol=1e-12)
    np.testing.assert_allclose(norm.length_to_mesh(norm.length_to_normalized(3.0)), 3.0)
    again = type(norm).from_dict(norm.as_dict())
    np.testing.assert_allclose(again.to_normalized(x), norm.to_normalized(x))


def test_load_normalized_mesh(tmp_path):
    trimesh.creation.capsule(height=3.0, radius=0.5).export(tmp_path / "c.obj")
    mesh, norm = load_normalized_mesh(tmp_path / "c.obj")
    assert np.isclose(mesh.extent, 1.0) and np.isclose(norm.scale, 1.0 / 4.0)
