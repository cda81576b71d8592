"""dmf.geometry: the one ground-truth interface, on shapes with closed forms (mesh, scene, silhouette)."""
import numpy as np
import pytest
import trimesh

from dmf.errors import DmfInputError
from dmf.geometry import Geometry, MeshGeometry, Reframed, SceneGeometry, load_geometry, scenes, shared_dir
from dmf.geometry.mesh import Normalization
from dmf.geometry.shape2d import Silhouette, write_disk_png


@pytest.fixture(scope="module")
def sphere_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("geometry") / "sphere.ply"
    trimesh.creation.icosphere(subdivisions=4, radius=2.0).export(path)
    return path


def test_every_implementation_satisfies_the_protocol(sphere_path, tmp_path):
    png = tmp_path / "disk.png"
    write_disk_png(png)
    for g in (load_geometry(sphere_path), load_geometry("torus"), load_geometry(png),
              Reframed(load_geometry("sphere"), Normalization(np.ones(3), 2.0))):
        assert isinstance(g, Geometry), type(g)
    assert isinstance(load_geometry(png), Silhouette)
    assert isinstance(load_geometry("torus"), SceneGeometry)
    assert isinstance(load_geometry(sphere_path), MeshGeometry)


def test_loader_rejects_what_it_cannot_load(tmp_path):
    with pytest.raises(DmfInputError, match="no such file"):
        load_geometry(tmp_path / "missing.ply")
    with pytest.raises(DmfInputError, match="no such file"):
        load_geometry("not-a-scene")


def test_mesh_geometry_is_the_normalised_sphere(sphere_path):
    g = load_geometry(sphere_path)
    rng = np.random.default_rng(0)
    x = rng.uniform(-0.8, 0.8, (2000, 3))
    # Radius 0.5 after normalisation (extent 1); the facets sit up to ~1e-3 inside at subdivision 4.
    np.testing.assert_allclose(g.signed_distance(x), np.linalg.norm(x, axis=1) - 0.5, atol=2e-3)
    m, inside = g.medial_field(x[np.linalg.norm(x, axis=1) < 0.45])
    np.testing.assert_allclose(m, 0.5, atol=5e-3)  # every interior spoke meets the centre
    assert inside.all()
    far = np.array([[0.9, 0.0, 0.0]])
    assert np.isinf(g.medial_field(far)[0]).all() and g.medial_field(far, cap=3.0)[0][0] == 3.0
    # The nearest backfacing points form the horizon circle, at the tangent length sqrt(0.9² − 0.5²); the faceted
    # horizon lets a few facets a little closer.
    np.testing.assert_allclose(g.backface_distance(far), np.sqrt(0.9**2 - 0.5**2), atol=0.03)


def test_scene_surface_samples_are_on_the_surface_and_area_uniform():
    g = SceneGeometry(scenes.get_scene("sphere"))
    points, normals = g.sample_surface(20000, seed=3)
    r = np.linalg.norm(points, axis=1)
    np.testing.assert_allclose(r, 1.0, atol=1e-5)
    np.testing.assert_allclose(np.sum(points * normals, axis=1), 1.0, atol=1e-5)
    # Archimedes: z is uniform on [−1, 1] for area-uniform points on the unit sphere.
    counts, _ = np.histogram(points[:, 2], bins=10, range=(-1.0, 1.0))
    assert np.all(np.abs(counts / 2000.0 - 1.0) < 0.1), counts


def test_scene_geometry_torus_closed_forms():
    g = load_geometry("torus")
    rng = np.random.default_rng(1)
    x = rng.uniform(*g.bounds(0.2), (3000, 3))
    q = np.stack([np.hypot(x[:, 0], x[:, 1]) - 1.0, x[:, 2]], axis=1)  # a ring around the z axis
    np.testing.assert_allclose(g.signed_distance(x), np.linalg.norm(q, axis=1) - 0.3, atol=1e-5)
    points, normals = g.sample_surface(500, seed=0)
    np.testing.assert_allclose(g.signed_distance(points), 0.0, atol=1e-5)
    m, inside = g.medial_field(x)
    np.testing.assert_allclose(m[inside], 0.3, atol=1e-5)  # the tube's core circle
    with pytest.raises(DmfInputError, match="closed-form medial"):
        load_geometry("gears").medial_field(x)


def test_reframed_equals_loading_in_that_frame(sphere_path):
    frame = Normalization(center=np.array([0.3, -0.2, 0.1]), scale=0.7)
    direct = MeshGeometry(sphere_path, frame)
    reframed = Reframed(MeshGeometry(sphere_path), frame)
    x = np.random.default_rng(2).uniform(-1.0, 1.0, (500, 3))
    np.testing.assert_allclose(reframed.signed_distance(x), direct.signed_distance(x), atol=1e-9)
    for a, b in zip(reframed.bounds(0.1), direct.bounds(0.1)):
        np.testing.assert_allclose(a, b, atol=1e-9)
    m1, _ = reframed.medial_field(x[:50])
    m2, _ = direct.medial_field(x[:50])
    np.testing.assert_allclose(m1, m2, rtol=1e-3)


def test_silhouette_has_no_backface(tmp_path):
    png = tmp_path / "disk.png"
    write_disk_png(png)
    g = load_geometry(png)
    assert not g.has_backface
    with pytest.raises(DmfInputError):
        g.backface_distance(np.zeros((1, 2)))


def test_shared_dir_honours_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("DMF_SHARED", str(tmp_path))
    assert shared_dir() == tmp_path
    monkeypatch.delenv("DMF_SHARED")
    assert shared_dir().name == "shared"
