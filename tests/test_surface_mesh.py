"""`dmf mesh` and dmf.apps.surface: the slab-by-slab marching cubes against the closed form of a sphere and
against one whole-grid pass, and the command on a model directory (its vertices on the network's zero set,
in the mesh's units), with its bad input."""
import jax
import numpy as np
import pytest
import trimesh

from dmf.apps.surface import extract_surface
from dmf.cli import main
from dmf.errors import DmfInputError
from dmf.geometry.mesh import Normalization
from dmf.model import model_io, network, training

R = 0.4


def _sphere(points):
    return np.linalg.norm(points, axis=1) - R


@pytest.mark.parametrize("slab", [3, 64])
def test_a_sphere_comes_out_closed_with_its_volume_and_radius(slab):
    vertices, faces = extract_surface(_sphere, (-0.5,) * 3, (0.5,) * 3, 65, slab=slab)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    # Outward faces: a positive volume, within the marching-cubes chord error of the ball's.
    assert mesh.volume == pytest.approx(4 / 3 * np.pi * R**3, rel=2e-3)
    cell = 1.0 / 64
    assert np.max(np.abs(np.linalg.norm(vertices, axis=1) - R)) < 0.02 * cell


def test_slabs_give_the_whole_grid_mesh():
    whole_v, whole_f = extract_surface(_sphere, (-0.5, -0.45, -0.5), (0.5, 0.5, 0.45), 41, slab=40)
    slab_v, slab_f = extract_surface(_sphere, (-0.5, -0.45, -0.5), (0.5, 0.5, 0.45), 41, slab=4)
    assert whole_v.shape == slab_v.shape and whole_f.shape == slab_f.shape
    # Both sorted by np.unique; marching cubes interpolates in float32 within its block, so 1e-6 of the size.
    np.testing.assert_allclose(slab_v, whole_v, atol=1e-6)
    as_sets = [{tuple(sorted(f)) for f in faces.tolist()} for faces in (whole_f, slab_f)]
    assert as_sets[0] == as_sets[1]


def test_a_level_never_crossed_is_an_error():
    with pytest.raises(DmfInputError, match="everywhere"):
        extract_surface(_sphere, (-0.5,) * 3, (0.5,) * 3, 9, level=5.0)


@pytest.mark.slow
def test_mesh_command_writes_the_zero_set_in_mesh_units(tmp_path):
    params = network.init(jax.random.PRNGKey(0), training.preset("quick").network)
    norm = Normalization(center=np.array([0.5, -1.0, 2.0]), scale=3.0)
    model_io.save_model(tmp_path / "m", params, {"normalization": norm.as_dict(), "preset": "quick"})
    out = tmp_path / "surface.ply"
    assert main(["mesh", str(tmp_path / "m"), "--res", "24", "--out", str(out), "--quiet", "--slab", "5"]) == 0
    mesh = trimesh.load(out, process=False)
    assert len(mesh.faces) > 100
    x = norm.to_normalized(mesh.vertices).astype(np.float32)
    # Mesh units: back in the normalised frame the vertices lie in the grid box and on Φ = 0, to the
    # linear interpolation's error within a cell (a random network is smooth at this scale).
    assert np.all(np.abs(x) <= 0.55 + 1e-5)
    cell = 1.1 / 23
    phi = np.asarray(network.sdf(params, x))
    grad = np.linalg.norm(np.asarray(jax.vmap(jax.grad(lambda p: network.sdf(params, p[None])[0]))(x)), axis=1)
    assert np.median(np.abs(phi)) < 0.05 * cell * np.median(grad)
    # Bad input: one line, exit 2, nothing written.
    for argv in (["--res", "4"], ["--res", "24", "--field", "medial"], ["--res", "24", "--level", "nan"]):
        assert main(["mesh", str(tmp_path / "m"), "--out", str(tmp_path / "bad.ply"), *argv]) == 2
    assert main(["mesh", str(tmp_path / "m"), "--out", str(tmp_path / "bad.txt")]) == 2
    assert main(["mesh", str(tmp_path / "nowhere"), "--out", str(tmp_path / "bad.ply")]) == 2
    assert not list(tmp_path.glob("bad*"))


def test_a_level_never_crossed_is_reported_in_the_users_units(tmp_path, capsys):
    params = network.init(jax.random.PRNGKey(0), training.preset("quick").network)
    norm = Normalization(center=np.zeros(3), scale=3.0)
    model_io.save_model(tmp_path / "m", params, {"normalization": norm.as_dict(), "preset": "quick"})
    assert main(["mesh", str(tmp_path / "m"), "--res", "8", "--level", "100", "--out", str(tmp_path / "s.ply"),
                 "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    # 100 mesh units are 300 normalised ones: the line gives the user's 100.
    assert len(err) == 1 and "--level 100 (mesh units)" in err[0] and "300" not in err[0]
    assert not (tmp_path / "s.ply").exists()
