"""Field sources, the chunked host-side tracing path and its typed outputs (the CLI's copies of their names
and defaults: tests/test_cli_constants.py)."""
import subprocess
import sys

import jax
import numpy as np
import pytest

from dmf.apps.ambient_occlusion import DEFAULT_CONSTANTS, medial_field_ao
from dmf.apps.sources import MODEL_BOUNDS, FieldSource, framed_orbit, load_field_source, render_metadata, render_source
from dmf.errors import DmfInputError
from dmf.render.camera import framing_distance
from dmf.render import OVERHEAD_LIGHT, Images, RayOutputs, images_from_rays, render, render_rays, trace_in_chunks
from dmf.render.tracers import Tracer


def test_a_scene_source_is_a_typed_pytree():
    source = load_field_source(scene="sphere")
    assert isinstance(source, FieldSource) and source.params is None
    assert source.description == {"kind": "scene", "name": "sphere"}
    x = np.array([[0.1, 0.2, 0.3]])
    np.testing.assert_array_equal(source.to_source(source.to_field(x)), x)
    assert source.ao_constants() == DEFAULT_CONSTANTS  # no model: the defaults fitted across the shared meshes


@pytest.mark.parametrize("kwargs, message", [
    ({}, "exactly one"),
    ({"scene": "sphere", "mesh": "m.ply"}, "exactly one"),
    ({"scene": "sphere", "grid": 16}, "--grid applies only to --mesh"),
    ({"scene": "nosuch"}, "unknown scene"),
    ({"mesh": "m.ply", "grid": 2}, "--grid must be between"),
])
def test_bad_sources_are_one_line_errors(kwargs, message):
    with pytest.raises(DmfInputError, match=message):
        load_field_source(**kwargs)


def test_a_mesh_source_is_traced_as_grids_in_mesh_units(tmp_path):
    import trimesh

    path = tmp_path / "box.obj"
    trimesh.creation.box(extents=(2.0, 1.0, 1.0)).export(path)
    source = load_field_source(mesh=str(path), grid=12, need_bdf=True, progress=False)
    assert source.field.bdf is not None and source.description["grid"] == 12
    assert source.description["bdf"] == "corrected" and source.description["faces"] == 12
    np.testing.assert_allclose(source.bounds, ((-0.5, -0.25, -0.25), (0.5, 0.25, 0.25)), atol=1e-12)
    assert float(source.length_to_source(1.0)) == pytest.approx(2.0)


def test_trace_in_chunks_equals_one_render_rays_call():
    source = load_field_source(scene="torus")
    camera, t_max = framed_orbit(source, 30.0, 20.0, width=9, height=7)
    tracer = Tracer("sphere", t_max=t_max)
    from dmf.render.camera import camera_rays

    o, d = (np.asarray(a) for a in camera_rays(camera))
    chunked, timings = trace_in_chunks(source.field, None, tracer, o, d, chunk=10, shadows=True)  # 63 rays: 7 chunks
    assert isinstance(chunked, RayOutputs) and set(timings) == {"compile_s", "run_s"}
    whole = jax.device_get(jax.jit(render_rays, static_argnames=("shadows", "chunk_size"))(
        source.field, None, o, d, tracer, np.asarray(OVERHEAD_LIGHT, np.float32), shadows=True, chunk_size=63))
    for name in RayOutputs._fields:
        np.testing.assert_allclose(getattr(chunked, name), getattr(whole, name), rtol=1e-6, atol=1e-6)
    without, _ = trace_in_chunks(source.field, None, tracer, o, d, chunk=64)
    assert without.shadow is None and without.shadow_iterations is None


def test_render_returns_images_that_are_pytrees():
    source = load_field_source(scene="sphere")
    camera, t_max = framed_orbit(source, 0.0, 0.0, width=6, height=4)
    images = jax.jit(render)(source.field, None, camera, Tracer("sphere", t_max=t_max))
    assert isinstance(images, Images) and images.rgb.shape == (4, 6, 3) and images.shadow is None
    leaves = jax.tree_util.tree_leaves(images)
    assert len(leaves) == 8  # the two shadow fields are None: no leaves
    np.testing.assert_array_equal(images.alpha, np.asarray(images.hit, np.float32))
    rays = RayOutputs(*(np.zeros(24) for _ in range(6)))
    assert images_from_rays(rays, 4, 6).rgb.shape == (4, 6, 3)


def test_render_source_gives_depth_in_source_units_and_mfao():
    source = load_field_source(scene="sphere")
    camera, t_max = framed_orbit(source, 0.0, 0.0, 3.0, width=8, height=8)
    view = render_source(source, camera, Tracer("medial", t_max=t_max), chunk=64, mfao=True)
    hit = view.images.hit
    assert hit.any() and np.isinf(view.images.depth[~hit]).all()
    assert view.ao.shape == (8, 8) and np.all(view.ao[~hit] == 0.0) and np.all(view.ao[hit] > 0)
    assert view.stats["hit_fraction"] == pytest.approx(hit.mean())
    meta = render_metadata(source, camera, Tracer("medial", t_max=t_max), shadows=False)
    assert meta["field"] == "scene:sphere" and meta["source"]["kind"] == "scene"
    with pytest.raises(DmfInputError, match="distance must be positive"):
        framed_orbit(source, 0.0, 0.0, -1.0)
    with pytest.raises(DmfInputError, match="provides no medial"):
        medial_field_ao(load_field_source(scene="gears").field, None, np.zeros((1, 3)), np.zeros((1, 3)),
                        np.ones(1, bool))


def test_building_the_parser_imports_no_jax():
    code = "import sys; from dmf.cli import build_parser; build_parser(); print('jax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def _box_mesh(tmp_path):
    """A box far from the origin, 40 × 20 × 10 mesh units: the normalised frame is neither the mesh's nor a cube."""
    import trimesh

    box = trimesh.creation.box(extents=(40.0, 20.0, 10.0))
    box.apply_translation((100.0, -50.0, 7.0))
    path = tmp_path / "box.ply"
    box.export(path)
    return path


def _untrained_model_of(mesh_path, directory):
    from dmf.geometry import MeshGeometry
    from dmf.model import model_io, network, training

    config = training.preset("quick")
    geometry = MeshGeometry(mesh_path)
    params = network.init(jax.random.PRNGKey(0), config.network)
    model_io.save_model(directory, params, training.model_config(params, config, preset="quick", source=mesh_path,
                                                                  geometry=geometry, seed=0))
    return directory


def test_a_model_is_framed_as_its_mesh(tmp_path):
    """`--model` and `--mesh` of the same shape give the same camera and t_max: centred on the solid, at the
    distance that frames it (the model used to be framed by the normalised unit cube)."""
    mesh = _box_mesh(tmp_path)
    model = load_field_source(model=_untrained_model_of(mesh, tmp_path / "m"))
    grid = load_field_source(mesh=mesh, grid=8, progress=False)
    np.testing.assert_allclose(model.bounds, grid.bounds, rtol=0, atol=1e-12)
    lo, hi = np.asarray(model.bounds)
    np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-12)  # centred: the normalisation is the box's centre
    for view in [(30.0, 20.0), (-75.0, 60.0)]:
        (cam_a, t_a), (cam_b, t_b) = framed_orbit(model, *view, width=8), framed_orbit(grid, *view, width=8)
        np.testing.assert_allclose(np.asarray(cam_a.eye), np.asarray(cam_b.eye), atol=1e-6)
        np.testing.assert_allclose(np.asarray(cam_a.rotation), np.asarray(cam_b.rotation), atol=1e-6)
        assert t_a == pytest.approx(t_b, rel=1e-12)
    # The box is 4 : 2 : 1, so the unit cube the old framing used is a different view.
    _, cube_distance = framing_distance(MODEL_BOUNDS, 40.0)
    assert np.linalg.norm(np.asarray(framed_orbit(model, 30.0, 20.0, width=8)[0].eye)) < 0.8 * cube_distance


def test_render_metadata_states_one_unit_system(tmp_path):
    """Every length of a render's metadata is in the units of Z and P: the camera's eye, in mesh units, is at
    distance Z from each hit's P along its ray, and ε and t_max are scaled like them."""
    mesh = _box_mesh(tmp_path)
    source = load_field_source(mesh=mesh, grid=16, progress=False)
    camera, t_max = framed_orbit(source, 30.0, 20.0, width=12, height=10)
    tracer = Tracer("sphere", epsilon=1e-3, t_max=t_max)
    view = render_source(source, camera, tracer, chunk=64)
    meta = render_metadata(source, camera, tracer, shadows=False)
    scale = source.normalization.scale
    assert scale == pytest.approx(1 / 40.0)
    assert meta["tracer"]["epsilon"] == pytest.approx(1e-3 / scale) and meta["tracer"]["t_max"] == pytest.approx(t_max / scale)
    assert meta["normalization"] == source.normalization.as_dict() and "source units" in meta["units"]
    hit = view.images.hit
    assert hit.sum() > 20
    eye = np.asarray(meta["camera"]["eye"])
    distance = np.linalg.norm(view.images.position[hit] - eye, axis=-1)
    np.testing.assert_allclose(distance, view.images.depth[hit], rtol=1e-4)
    # and the eye is outside the box, in mesh units, not the normalised frame's
    assert np.linalg.norm(eye - np.array([100.0, -50.0, 7.0])) > 20.0
