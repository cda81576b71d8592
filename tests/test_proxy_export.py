"""Sphere proxies out of dmf (dmf.apps.proxy_export, dmf.apps.proxy_physics): the union's mass properties
against closed forms, the four formats read back by MuJoCo, a plain XML reader and trimesh, a drop onto a plane that
must come to rest on the mesh's surface, the JAX-built MJX scene against MuJoCo's own compiler, and
`dmf proxies --out`."""
import json
import math
import re
import sys
from xml.etree import ElementTree

import jax
import jax.numpy as jnp
import mujoco  # the test extra installs the physics extra: a missing MuJoCo fails here, it does not skip
import numpy as np
import pytest
import trimesh

from conftest import shared_mesh
from dmf.apps import proxies, proxy_export, proxy_physics
from dmf.cli import main
from dmf.errors import DmfInputError
from dmf.fields import field_from_scene
from dmf.geometry import scenes
from dmf.geometry.exact import ExactMesh
from dmf.geometry.mesh import mesh_from_trimesh
from dmf.model import model_io, network, training

RHO = 1000.0


def _ball_inertia(mass, radius):
    return 0.4 * mass * radius ** 2 * np.eye(3)


def _shifted(mass, offset):
    """The parallel-axis term m(|d|²·1 − d dᵀ)."""
    offset = np.asarray(offset, np.float64)
    return mass * (offset @ offset * np.eye(3) - np.outer(offset, offset))


def _rotation(quat):
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(quat, np.float64))
    return m.reshape(3, 3)


# ---- mass properties against closed forms -----------------------------------------------------------------

def test_one_sphere_is_the_closed_form_far_from_the_origin():
    """m = ρ·4/3πr³, centre of mass the centre, I = 2/5·m·r², in large units far from the origin (float32
    would lose them to cancellation without the local frame)."""
    c, r = np.array([1000.0, -2000.0, 300.0]), 50.0
    p = proxy_export.union_mass_properties(c[None], np.array([r]), RHO)
    m = RHO * 4 / 3 * math.pi * r ** 3
    np.testing.assert_allclose(float(p.mass), m, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(p.center), c, rtol=0, atol=1e-6 * r + 1e-4)
    np.testing.assert_allclose(np.asarray(p.inertia), _ball_inertia(m, r), rtol=0, atol=2e-5 * 0.4 * m * r ** 2)
    np.testing.assert_allclose(np.asarray(p.moments), np.full(3, 0.4 * m * r ** 2), rtol=2e-5)


def test_disjoint_spheres_follow_the_parallel_axis_theorem():
    c = np.array([[0.0, 0.0, 0.0], [3.0, 1.0, -1.0]])
    r = np.array([1.0, 0.5])
    p = proxy_export.union_mass_properties(c, r, RHO)
    masses = RHO * 4 / 3 * math.pi * r ** 3
    com = (masses[:, None] * c).sum(0) / masses.sum()
    expected = sum(_ball_inertia(m, rr) + _shifted(m, ci - com) for m, rr, ci in zip(masses, r, c))
    np.testing.assert_allclose(float(p.mass), masses.sum(), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(p.center), com, atol=1e-5)
    np.testing.assert_allclose(np.asarray(p.inertia), expected, rtol=0, atol=1e-5 * np.abs(expected).max())


@pytest.mark.parametrize("axis", [(1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (1.0, 2.0, 3.0)])
@pytest.mark.parametrize("d", [0.1, 2.0, 3.9])
def test_overlapping_spheres_count_their_lens_once(axis, d):
    """Two equal spheres d apart (nearly coincident, a radius apart, barely touching): the union's volume is
    2·4/3πr³ − the lens π(4r + d)(2r − d)²/12, exactly (a ball less one cap is closed-form); the centre of
    mass is the midpoint, the smallest principal axis the line of centres and the other two moments equal."""
    r = 2.0
    u = np.asarray(axis) / np.linalg.norm(axis)
    c = np.stack([np.array([0.5, -1.0, 2.0]), np.array([0.5, -1.0, 2.0]) + d * u])
    p = proxy_export.union_mass_properties(c, np.array([r, r]), RHO)
    lens = math.pi * (4 * r + d) * (2 * r - d) ** 2 / 12
    volume = 2 * 4 / 3 * math.pi * r ** 3 - lens
    np.testing.assert_allclose(float(p.mass), RHO * volume, rtol=2e-6)
    np.testing.assert_allclose(np.asarray(p.center), c.mean(0), atol=1e-5)
    smallest_axis = _rotation(p.quat)[:, 0]
    assert abs(abs(smallest_axis @ u) - 1) < 1e-5
    np.testing.assert_allclose(float(p.moments[1]), float(p.moments[2]), rtol=1e-5)


def _grid_mass_properties(centers, radii, density, cells):
    """Brute force: the midpoint rule on a cells³ grid of the bounding box, in numpy float64."""
    lo, hi = (centers - radii[:, None]).min(0), (centers + radii[:, None]).max(0)
    h = (hi - lo) / cells
    axes = [lo[i] + (np.arange(cells) + 0.5) * h[i] for i in range(3)]
    mass, first, second = 0.0, np.zeros(3), np.zeros((3, 3))
    for x0 in axes[0]:  # one slab at a time
        x = np.stack(np.meshgrid([x0], axes[1], axes[2], indexing="ij"), -1).reshape(-1, 3)
        x = x[np.any(np.sum((x[:, None] - centers[None]) ** 2, -1) < radii[None] ** 2, axis=1)]
        mass += len(x)
        first += x.sum(0)
        second += x.T @ x
    cell = density * np.prod(h)
    com = first / mass
    central = second / mass - np.outer(com, com)
    return mass * cell, com, mass * cell * (np.trace(central) * np.eye(3) - central)


def test_three_overlapping_spheres_match_a_brute_force_grid():
    """Where caps overlap (three mutually overlapping spheres) the excess is the quadrature's: within 1e-3 of
    a 160³ midpoint grid (whose own error is a few 1e-4)."""
    c = np.array([[0.0, 0.0, 0.0], [1.2, 0.0, 0.0], [0.5, 1.0, 0.3]])
    r = np.array([1.0, 0.9, 0.8])
    p = proxy_export.union_mass_properties(c, r, RHO)
    mass, com, inertia = _grid_mass_properties(c, r, RHO, 160)
    np.testing.assert_allclose(float(p.mass), mass, rtol=1e-3)
    np.testing.assert_allclose(np.asarray(p.center), com, atol=1e-3)
    np.testing.assert_allclose(np.asarray(p.inertia), inertia, rtol=0, atol=1e-3 * np.abs(inertia).max())


def test_duplicate_and_nested_spheres_add_no_mass():
    c, r = np.array([[1.0, 2.0, 3.0]]), np.array([0.7])
    one = proxy_export.union_mass_properties(c, r, RHO)
    twice = proxy_export.union_mass_properties(np.concatenate([c, c]), np.concatenate([r, r]), RHO)
    nested = proxy_export.union_mass_properties(np.concatenate([c, c + 0.1]), np.array([0.7, 0.3]), RHO)
    for p in (twice, nested):
        np.testing.assert_allclose(float(p.mass), float(one.mass), rtol=1e-5)
        np.testing.assert_allclose(np.asarray(p.inertia), np.asarray(one.inertia), rtol=0,
                                   atol=1e-5 * float(one.moments[2]))


def test_principal_axes_are_a_proper_rotation_of_the_tensor(key):
    kc, kr = jax.random.split(key)
    c = jax.random.uniform(kc, (12, 3), jnp.float32, -1.0, 1.0)
    r = jax.random.uniform(kr, (12,), jnp.float32, 0.1, 0.5)
    p = proxy_export.union_mass_properties(c, r, RHO)
    rot = _rotation(p.quat)  # MuJoCo's (w, x, y, z) convention
    assert abs(float(jnp.linalg.norm(p.quat)) - 1) < 1e-6 and float(p.quat[0]) >= 0
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-5)
    inertia = np.asarray(p.inertia, np.float64)
    np.testing.assert_allclose(rot @ np.diag(np.asarray(p.moments, np.float64)) @ rot.T, inertia,
                               atol=1e-5 * np.abs(inertia).max())
    assert np.all(np.diff(np.asarray(p.moments)) >= 0)


# ---- the formats, read back -------------------------------------------------------------------------------

CENTERS = np.array([[0.0, 0.0, 0.0], [1.5, 0.2, -0.3], [0.4, 1.1, 0.6], [-0.9, -0.4, 0.2]]) * 5 + 5
RADII = np.array([6.0, 4.0, 3.0, 2.5])


def test_every_format_round_trips(tmp_path):
    metadata = {"K": 4, "model": "/some--model", "error": {"iou": 0.9}}
    paths = {s: tmp_path / f"p{s}" for s in proxy_export.FORMATS}
    for path in paths.values():
        proxy_export.write_proxies(path, CENTERS, RADII, metadata, density=RHO)
    props = proxy_export.union_mass_properties(CENTERS, RADII, RHO)

    saved = json.loads(paths[".json"].read_text())
    np.testing.assert_array_equal(np.asarray(saved["spheres"]), np.concatenate([CENTERS, RADII[:, None]], 1))
    assert saved["error"] == {"iou": 0.9} and saved["model"] == "/some--model"

    mjcf = mujoco.MjModel.from_xml_path(str(paths[".xml"]))
    spheres = mjcf.geom_type == mujoco.mjtGeom.mjGEOM_SPHERE
    assert mjcf.ngeom == 4 and spheres.all() and mjcf.nbody == 2 and mjcf.njnt == 1
    assert mjcf.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE
    np.testing.assert_allclose(mjcf.geom_size[:, 0], RADII)
    np.testing.assert_allclose(mjcf.geom_pos, CENTERS)  # the body frame is the mesh frame
    # MuJoCo took the explicit inertial, not the geoms' (which would count the overlaps twice).
    np.testing.assert_allclose(mjcf.body_mass[1], float(props.mass), rtol=1e-6)
    assert mjcf.body_mass[1] < RHO * 4 / 3 * math.pi * np.sum(RADII ** 3) * 0.97
    np.testing.assert_allclose(mjcf.body_ipos[1], np.asarray(props.center), rtol=1e-6)
    tensor = _rotation(mjcf.body_iquat[1]) @ np.diag(mjcf.body_inertia[1]) @ _rotation(mjcf.body_iquat[1]).T
    np.testing.assert_allclose(tensor, np.asarray(props.inertia), rtol=0, atol=1e-5 * float(props.moments[2]))
    text = paths[".xml"].read_text()
    comment = json.loads(re.search(r"<!-- dmf proxies: (.*) -->", text)[1].replace("- -", "--"))
    assert comment["density"] == RHO and comment["error"] == {"iou": 0.9}

    urdf = mujoco.MjModel.from_xml_path(str(paths[".urdf"]))
    spheres = urdf.geom_type == mujoco.mjtGeom.mjGEOM_SPHERE
    assert spheres.sum() == 4
    world_pos = urdf.body_pos[urdf.geom_bodyid[spheres]] + urdf.geom_pos[spheres]
    np.testing.assert_allclose(np.sort(urdf.geom_size[spheres, 0]), np.sort(RADII))
    np.testing.assert_allclose(world_pos[np.argsort(urdf.geom_size[spheres, 0])], CENTERS[np.argsort(RADII)])
    # The URDF as any URDF reader sees it (the schema's elements, read with the standard library): one link,
    # a collision sphere with its origin each, and the inertial about the centre of mass in the link frame.
    robot = ElementTree.parse(paths[".urdf"]).getroot()
    assert robot.tag == "robot" and [link.get("name") for link in robot.findall("link")] == ["p"]
    link = robot.find("link")
    collisions = link.findall("collision")
    assert len(collisions) == 4
    np.testing.assert_allclose([float(c.find("geometry/sphere").get("radius")) for c in collisions], RADII)
    np.testing.assert_allclose([[float(v) for v in c.find("origin").get("xyz").split()] for c in collisions], CENTERS)
    inertial = link.find("inertial")
    np.testing.assert_allclose(float(inertial.find("mass").get("value")), float(props.mass), rtol=1e-6)
    np.testing.assert_allclose([float(v) for v in inertial.find("origin").get("xyz").split()], np.asarray(props.center),
                               rtol=1e-6)
    i = {k: float(v) for k, v in inertial.find("inertia").attrib.items()}
    tensor = np.array([[i["ixx"], i["ixy"], i["ixz"]], [i["ixy"], i["iyy"], i["iyz"]], [i["ixz"], i["iyz"], i["izz"]]])
    np.testing.assert_allclose(tensor, np.asarray(props.inertia), rtol=1e-6)

    data = paths[".ply"].read_bytes()
    assert proxy_export.read_ply_comment(data)["error"] == {"iou": 0.9}
    mesh = trimesh.load(paths[".ply"], process=False)
    parts = mesh.split(only_watertight=False)
    assert len(parts) == 4 and all(part.is_watertight for part in parts)
    for part in parts:
        distances = np.linalg.norm(part.vertices[:, None, :] - CENTERS[None], axis=2) - RADII[None]
        k = np.argmin(np.abs(distances).mean(0))  # the sphere this icosphere was made of
        # PLY holds float32 vertices.
        np.testing.assert_allclose(distances[:, k], 0.0, atol=1e-6 * np.max(np.abs(CENTERS)))


def test_unknown_suffixes_and_2d_spheres_are_refused_before_writing(tmp_path):
    with pytest.raises(DmfInputError, match=r"must end in \.json or \.xml or \.urdf or \.ply"):
        proxy_export.write_proxies(tmp_path / "p.txt", CENTERS, RADII)
    for suffix in proxy_export.FORMATS_3D:
        with pytest.raises(DmfInputError, match="3D spheres; a 2D model's proxies can only be written as .json"):
            proxy_export.write_proxies(tmp_path / f"p{suffix}", CENTERS[:, :2], RADII)
    with pytest.raises(DmfInputError, match="positive, finite radii"):
        proxy_export.write_proxies(tmp_path / "p.xml", CENTERS, -RADII)
    proxy_export.write_proxies(tmp_path / "p.json", CENTERS[:, :2], RADII)  # 2D: .json only
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.json"]


# ---- physics ----------------------------------------------------------------------------------------------

def test_without_mujoco_the_error_says_how_to_install_it(monkeypatch):
    """MuJoCo is an extra: without it, one line naming the install command, not an ImportError."""
    monkeypatch.setitem(sys.modules, "mujoco", None)  # what `import mujoco` sees when it is not installed
    for build in (lambda: proxy_physics.drop_scene_model(CENTERS, RADII),
                  lambda: proxy_physics.mjx_drop_scene(jnp.asarray(CENTERS, jnp.float32),
                                                       jnp.asarray(RADII, jnp.float32))):
        with pytest.raises(DmfInputError, match=re.escape("pip install -e '.[physics]'")) as error:
            build()
        assert "\n" not in str(error.value)


SCALE = 100.0  # the capsule's mesh units: a 90-unit capsule, so nothing may assume a unit-sized shape


@pytest.fixture(scope="module")
def capsule_proxies():
    """(exact mesh, proxies) of a capsule lying on its side along x, 100× in size and off the origin: 8
    furthest spheres of its exact medial candidates (uniform interior points), shrunk into the mesh."""
    tm = trimesh.creation.capsule(height=0.6, radius=0.15, count=[24, 24])
    tm.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    tm.apply_scale(SCALE)
    tm.apply_translation([30.0, -20.0, 50.0])
    exact = ExactMesh(mesh_from_trimesh(tm))
    lo, hi = tm.bounds
    x = np.random.default_rng(0).uniform(lo, hi, (3000, 3))
    x = x[exact.signed_distance(x)[0] < 0][:1024]
    centers, radii = proxies.exact_candidates(exact, x)
    size = float(np.max(hi - lo))
    spheres = proxies.select_proxies(x, centers, radii, 8, inside_sdf=lambda q: exact.signed_distance(q)[0],
                                     epsilon=proxies.SEPARATION_EPSILON * size, separation="centers")
    return tm, spheres


def _drop(model, data, vertices, size, seconds):
    """Step the drop scene for `seconds`: (how far the centre of mass fell, the exact mesh's lowest point in the
    body's final pose above the plane, the centre of mass's largest move over the last 0.5 s), the last two
    per unit of size."""
    steps, window = int(seconds / model.opt.timestep), int(0.5 / model.opt.timestep)
    com = np.empty((steps, 3))
    for i in range(steps):
        mujoco.mj_step(model, data)
        com[i] = data.xipos[1]
    world = np.asarray(vertices) @ data.xmat[1].reshape(3, 3).T + data.xpos[1]
    return (com[0, 2] - com[-1, 2], abs(world[:, 2].min()) / size,
            np.max(np.linalg.norm(com[-window:] - com[-1], axis=1)) / size)


def test_dropped_proxies_come_to_rest_on_the_mesh_surface(capsule_proxies):
    """Released tilted by 15° above the plane, the capsule's proxies land on one end, fall flat and rest:
    the exact mesh, moved by the body's final pose, touches the plane (its lowest point within 2 % of the size:
    the proxies lie inside the mesh and reach its surface), and the centre of mass moves less than 1 % of the
    size over the last 0.5 s."""
    tm, spheres = capsule_proxies
    size = float(np.max(tm.extents))
    model = proxy_physics.drop_scene_model(spheres.centers, spheres.radii, drop_height=0.05 * size)
    data = mujoco.MjData(model)
    tilt = np.deg2rad(15.0)
    quat = np.array([np.cos(tilt / 2), 0.0, np.sin(tilt / 2), 0.0])
    lowest = np.min((spheres.centers @ _rotation(quat).T)[:, 2] - spheres.radii)
    data.qpos[:3] = [0.0, 0.0, 0.05 * size - lowest]
    data.qpos[3:7] = quat
    fell, height_error, drift = _drop(model, data, tm.vertices, size, 6.0)
    print(f"rest height error / size {height_error:.2e}, COM drift over 0.5 s / size {drift:.2e}")
    assert fell > 0.04 * size
    assert height_error < 0.02
    assert drift < 0.01


@pytest.mark.slow
@pytest.mark.shared
def test_fitted_bunny_proxies_rest_on_the_mesh_surface():
    """The product's path on a real shape: 64 furthest spheres of bunny_2k's exact medial candidates, fitted to
    its Φ (`fit_proxies`, so some reach slightly out of it), in the mesh's own units (the bunny is 0.16 units
    long), dropped upright: the exact mesh in the body's final pose touches the plane within 2 % of the size,
    and the centre of mass moves less than 1 % of the size over the last 0.5 s."""
    tm = trimesh.load(shared_mesh("bunny_2k.ply"), force="mesh")
    exact = ExactMesh(mesh_from_trimesh(tm))
    sdf = lambda q: exact.signed_distance(np.ascontiguousarray(q, np.float64))[0]  # noqa: E731
    lo, hi = tm.bounds
    size = float(np.max(hi - lo))
    rng = np.random.default_rng(0)
    x = rng.uniform(lo, hi, (20000, 3))
    x = x[sdf(x) < 0][:4096]
    centers, radii = proxies.exact_candidates(exact, x)
    picked = proxies.select_proxies(x, centers, radii, 64, inside_sdf=sdf, epsilon=proxies.SEPARATION_EPSILON * size)
    box = rng.uniform(lo - 0.1 * size, hi + 0.1 * size, (8192, 3))
    fit_at = np.concatenate([box, x])
    spheres = proxies.fit_proxies(picked, fit_at, sdf(fit_at))
    model = proxy_physics.drop_scene_model(spheres.centers, spheres.radii, drop_height=0.05 * size)
    fell, height_error, drift = _drop(model, mujoco.MjData(model), tm.vertices, size, 4.0)
    print(f"bunny: rest height error / size {height_error:.2e}, COM drift over 0.5 s / size {drift:.2e}")
    assert fell > 0.03 * size
    assert height_error < 0.02 and drift < 0.01


def _leaves(model):
    flat, _ = jax.tree_util.tree_flatten_with_path(model)
    return {jax.tree_util.keystr(path): np.asarray(leaf) for path, leaf in flat}


def _reference_and_fast(spheres, drop_height):
    """(mjx.put_model of the scene MuJoCo compiles, the scene mjx_drop_scene builds in JAX under jit), from
    the same float32 spheres."""
    mjx = proxy_physics.import_mjx()
    centers = jnp.asarray(spheres.centers, jnp.float32)
    radii = jnp.asarray(spheres.radii, jnp.float32)
    compiled = proxy_physics.drop_scene_model(np.asarray(centers, np.float64), np.asarray(radii, np.float64),
                                              drop_height=drop_height)
    reference = mjx.put_model(compiled)
    fast, fast_data = jax.jit(lambda c, r: proxy_physics.mjx_drop_scene(c, r, drop_height=drop_height))(centers, radii)
    return mjx, reference, fast, fast_data


def test_the_jax_built_mjx_scene_has_every_field_of_the_compiled_one(capsule_proxies):
    """Every array leaf of the mjx.Model built in JAX equals put_model's of the MjModel compiled from the same
    spheres (MuJoCo's compiler and mj_setConst are the brute force), and both scenes are one pytree."""
    _, reference, fast, fast_data = _reference_and_fast(capsule_proxies[1], 0.05 * SCALE)
    ref, got = _leaves(reference), _leaves(fast)
    assert ref.keys() == got.keys()
    wrong = [k for k in ref if ref[k].shape != got[k].shape
             or not np.allclose(got[k], ref[k], rtol=2e-6, atol=1e-6 * max(1.0, float(np.abs(ref[k]).max(initial=0))))]
    assert wrong == []
    np.testing.assert_array_equal(np.asarray(fast_data.qpos), ref[".qpos0"])


@pytest.mark.slow
def test_mjx_steps_of_the_jax_built_scene_match_the_compiled_scene(capsule_proxies):
    """Three hundred jitted mjx.steps (the fall, the landing, the first bounces) give the same body pose from
    both models, to float32 rounding amplified by the contacts."""
    size = float(np.max(capsule_proxies[0].extents))
    # Released 1 % of the size above the plane, it lands within the 0.6 s.
    mjx, reference, fast, fast_data = _reference_and_fast(capsule_proxies[1], 0.01 * size)

    def run(model, data):
        return jax.lax.fori_loop(0, 300, lambda i, d: mjx.step(model, d), data).qpos

    # MJX's own code mixes dtypes and ranks implicitly; the strict modes are for dmf's code.
    with jax.numpy_dtype_promotion("standard"), jax.numpy_rank_promotion("allow"):
        got = np.asarray(jax.jit(run)(fast, fast_data))
        want = np.asarray(jax.jit(run)(reference, mjx.make_data(reference)))
    print(f"after 300 steps: |Δ position| / size {np.abs(got[:3] - want[:3]).max() / size:.1e}, "
          f"|Δ quaternion| {np.abs(got[3:] - want[3:]).max():.1e}")
    assert want[2] < float(reference.qpos0[2]) - 0.01 * size  # it fell onto the plane
    np.testing.assert_allclose(got[:3], want[:3], rtol=0, atol=1e-5 * size)
    np.testing.assert_allclose(got[3:], want[3:], rtol=0, atol=1e-5)


# ---- the command ------------------------------------------------------------------------------------------

def _capsule_model(tmp_path, monkeypatch, dim=3):
    """A model directory whose network is replaced by the closed-form capsule field (as in
    tests/test_proxies.py::test_proxies_command), with a normalisation, so that mesh units are checked."""
    sc = scenes.capsule(half_length=0.3, radius=0.15)
    sdf = lambda x: np.asarray(sc.sdf(jnp.asarray(x, jnp.float32)), np.float64)  # noqa: E731
    monkeypatch.setattr(proxies, "network_functions", lambda params: (sdf, field_from_scene(sc)))
    center, scale = np.array([1.0, 2.0, 3.0])[:dim], 0.5
    params = network.init(jax.random.PRNGKey(0), training.preset("quick", dim).network)
    model = tmp_path / f"m{dim}"
    model_io.save_model(model, params, {"dim": dim, "normalization": {"center": center.tolist(), "scale": scale}})
    return model, center, scale


def test_the_command_writes_mjcf_urdf_and_ply(tmp_path, monkeypatch, capsys):
    model, center, scale = _capsule_model(tmp_path, monkeypatch)
    args = ["--spheres", "4", "--points", "256", "--separation", "centers", "--fit-iterations", "0"]
    for suffix in (".xml", ".urdf", ".ply"):
        assert main(["proxies", str(model), "--out", str(tmp_path / f"c{suffix}"), *args]) == 0
    mjcf = mujoco.MjModel.from_xml_path(str(tmp_path / "c.xml"))
    urdf = mujoco.MjModel.from_xml_path(str(tmp_path / "c.urdf"))
    assert mjcf.ngeom == 4 and (urdf.geom_type == mujoco.mjtGeom.mjGEOM_SPHERE).sum() == 4
    # Mesh units: centres on the capsule's axis through `center`, radii ≤ 0.15 / scale (learned-Φ shrinking).
    np.testing.assert_allclose(mjcf.geom_pos[:, :2], np.broadcast_to(center[:2], (4, 2)), atol=2e-3)
    assert np.all(mjcf.geom_size[:, 0] <= 0.15 / scale + 1e-3) and np.all(mjcf.geom_size[:, 0] > 0.2)
    union = proxy_export.union_mass_properties(mjcf.geom_pos, mjcf.geom_size[:, 0], proxy_export.DENSITY)
    np.testing.assert_allclose(mjcf.body_mass[1], float(union.mass), rtol=1e-6)
    mesh = trimesh.load(tmp_path / "c.ply", process=False)
    assert len(mesh.split(only_watertight=False)) == 4
    assert proxy_export.read_ply_comment((tmp_path / "c.ply").read_bytes())["K"] == 4
    assert "Traceback" not in capsys.readouterr().err


def test_the_command_refuses_a_bad_suffix_and_a_2d_model_with_one_line(tmp_path, monkeypatch, capsys):
    model, _, _ = _capsule_model(tmp_path, monkeypatch)
    model2, _, _ = _capsule_model(tmp_path, monkeypatch, dim=2)
    capsys.readouterr()
    for directory, out in ((model, "p.txt"), (model2, "p.xml"), (model2, "p.ply")):
        assert main(["proxies", str(directory), "--spheres", "4", "--out", str(tmp_path / out)]) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err and out in err
        assert not (tmp_path / out).exists()
    assert main(["proxies", str(model), "--spheres", "4", "--out", str(tmp_path / "p.xml"), "--density", "0"]) == 2
    assert not any(p.suffix in (".txt", ".xml", ".ply") for p in tmp_path.iterdir())
