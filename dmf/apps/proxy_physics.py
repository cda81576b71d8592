"""MuJoCo and MJX scenes of sphere proxies: the proxies as one free body released above a ground plane.

    model = drop_scene_model(centers, radii)                # mujoco.MjModel, compiled on the numpy edge
    mjx_model, mjx_data = mjx_drop_scene(centers, radii)    # the same scene for MJX, built inside JAX

The body frame is the mesh's frame lifted by `drop_height` − (the proxies' lowest point), so a body pose
(xpos, xquat) maps the exact mesh as it maps the spheres; the plane is z = 0, lengths are the mesh's units.

`mjx_drop_scene` never leaves JAX: a template MjModel for K spheres is compiled and `mjx.put_model`-ed once
per (K, timestep) on the numpy edge, and every field that MuJoCo's compiler derives from the spheres is then
replaced by its value computed in JAX from the arrays, so the scene is jit-able and vmap-able over the
centres and radii, one compiled program for every set of K spheres (a gradient would pass through the
inertia's eigendecomposition, which has none where two principal moments are equal, as on a capsule).
Which fields those are was found by diffing compiled models (MuJoCo 4.2), and their formulas are those of
mj_setConst (engine_setconst.c): the geoms' pos/size/rbound/aabb; the body's pos, mass, inertia, ipos,
iquat, subtreemass and invweight0; the free joint's qpos0, qpos_spring, dof_M0 and dof_invweight0; and the
statistics (meaninertia, meanmass, meansize, extent, center). Four static numpy fields keep the template's
values, none of which MJX's JAX implementation reads for spheres on a plane: geom_sameframe, body_sameframe
and body_simple (flags of the C engine's fast paths) and the height-field copy of geom_rbound; that they
stay static is what lets one compiled step serve every set of K spheres.
tests/test_proxy_export.py compares every array leaf, and a few hundred `mjx.step`s, against `mjx.put_model`
of the MjModel compiled from the same spheres.

MuJoCo is imported only here, and only when called: `pip install -e '.[physics]'` provides it.
"""
from __future__ import annotations

import contextlib
import functools
import io

import jax
import jax.numpy as jnp
import numpy as np

from dmf.apps.proxy_export import DENSITY, mjcf_body_string, mjcf_string, union_mass_properties
from dmf.errors import DmfInputError

BODY = "proxies"  # the proxy body's name in the scene (body 1; body 0 is the world)
TIMESTEP = 0.002  # MuJoCo's default
# The release height of the proxies' lowest point above the plane, in units of their size (largest extent).
DROP_HEIGHT = 0.25
INSTALL_HINT = "pip install -e '.[physics]'"


def import_mujoco():
    """The mujoco module, or a one-line DmfInputError saying how to install it."""
    try:
        import mujoco
    except ImportError:
        raise DmfInputError(f"MuJoCo is not installed; {INSTALL_HINT} installs it (mujoco, mujoco-mjx)") from None
    return mujoco


def import_mjx():
    """mujoco.mjx, without the lines it prints when the optional Warp backend is absent."""
    import_mujoco()
    try:
        # MJX prints (not logs) "Failed to import warp" at import when warp-lang is not installed; the JAX
        # implementation this module uses does not need it.
        with contextlib.redirect_stdout(io.StringIO()):
            from mujoco import mjx
    except ImportError:
        raise DmfInputError(f"MJX is not installed; {INSTALL_HINT} installs it (mujoco-mjx)") from None
    return mjx


def _size(centers, radii):
    """The largest extent of the spheres' bounding box (works on numpy and jax arrays alike)."""
    xp = jnp if isinstance(centers, jax.Array) else np
    lo = xp.min(centers - radii[:, None], axis=0)
    hi = xp.max(centers + radii[:, None], axis=0)
    return xp.max(hi - lo)


def _lift(centers, radii, drop_height):
    """The body's height: the mesh frame raised so that the lowest sphere point is `drop_height` above z = 0."""
    if drop_height is None:
        drop_height = DROP_HEIGHT * _size(centers, radii)
    xp = jnp if isinstance(centers, jax.Array) else np
    return drop_height - xp.min(centers[:, 2] - radii)


def _compile_scene(mjcf: str, lift: float, timestep: float):
    """The MJCF body lifted by `lift`, above the ground plane z = 0, compiled."""
    mujoco = import_mujoco()
    spec = mujoco.MjSpec.from_string(mjcf)
    spec.body(BODY).pos = [0.0, 0.0, float(lift)]
    spec.worldbody.add_geom(name="ground", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0.0, 0.0, 1.0])
    spec.option.timestep = float(timestep)
    return spec.compile()


def drop_scene_model(centers, radii, density: float = DENSITY, drop_height: float | None = None,
                     timestep: float = TIMESTEP):
    """The drop scene as a compiled `mujoco.MjModel`: the MJCF body of `proxy_export.mjcf_string` (free joint,
    the union's inertial at `density`) lifted so its lowest point is `drop_height` (default DROP_HEIGHT × the
    proxies' size) above the ground plane z = 0."""
    centers, radii = np.asarray(centers, np.float64), np.asarray(radii, np.float64)
    return _compile_scene(mjcf_string(centers, radii, BODY, density), _lift(centers, radii, drop_height), timestep)


@functools.lru_cache(maxsize=16)
def _template(k: int, timestep: float):
    """put_model of a drop scene of K spheres whose every sphere- and mass-dependent field gets replaced: K
    disjoint spheres and an off-centre, rotated inertial (made up: it is replaced too), the generic case of
    every compiler flag."""
    mjx = import_mjx()
    i = np.arange(k, dtype=np.float64)
    centers = np.stack([3.0 * i + 1.0, np.sin(i) + 0.5, np.cos(i) + 0.25], axis=1)
    mjcf = mjcf_body_string(centers, 0.5 + 0.1 * np.cos(i), BODY, mass=1.0, center=[0.3, 0.2, 0.1],
                            moments=[1.0, 2.0, 2.5], quat=[0.9, 0.1, 0.2, 0.3])
    # The first call may come while a jit traces mjx_drop_scene: the template is a constant of that trace.
    with jax.ensure_compile_time_eval():
        return mjx.put_model(_compile_scene(mjcf, 1.0, timestep))


def _skew(v):
    zero = jnp.zeros((), v.dtype)
    return jnp.stack([jnp.stack([zero, -v[2], v[1]]), jnp.stack([v[2], zero, -v[0]]),
                      jnp.stack([-v[1], v[0], zero])])


def mjx_drop_scene(centers, radii, density: float = DENSITY, drop_height: float | None = None,
                   timestep: float = TIMESTEP):
    """(mjx.Model, mjx.Data) of `drop_scene_model`'s scene, built from jax arrays (centers (K, 3), radii (K,))
    without leaving JAX: the cached template's sphere- and mass-dependent fields replaced (module docstring).
    Jit-able (`timestep`, a Python float, picks the template: static under jit); the data is at qpos0, the body
    upright and at rest. Step it with `mjx.step`."""
    mjx = import_mjx()
    centers = jnp.asarray(centers, jnp.float32)
    radii = jnp.asarray(radii, jnp.float32)
    k = radii.shape[0]
    template = _template(k, float(timestep))
    f32 = jnp.float32
    props = union_mass_properties(centers, radii, density)
    mass = props.mass
    lift = jnp.asarray(_lift(centers, radii, drop_height), f32)
    body_pos = jnp.stack([jnp.zeros((), f32), jnp.zeros((), f32), lift])
    ipos = props.center  # the centre of mass in the body frame (the mesh frame)
    identity_quat = jnp.array([1.0, 0.0, 0.0, 0.0], f32)
    zeros3 = jnp.zeros((1, 3), f32)

    # Geom 0 is the ground plane (a world geom), geoms 1..K the spheres.
    geom_pos = template.geom_pos.at[1:].set(centers)
    geom_size = template.geom_size.at[1:].set(jnp.stack([radii, jnp.zeros_like(radii), jnp.zeros_like(radii)], 1))
    geom_rbound = template.geom_rbound.at[1:].set(radii)
    geom_aabb = template.geom_aabb.at[1:].set(
        jnp.concatenate([jnp.zeros((k, 3), f32), jnp.broadcast_to(radii[:, None], (k, 3))], axis=1))

    # The free joint at qpos0: linear dofs in the world frame at the body origin, angular ones in the body
    # frame (= world, upright). With r the centre of mass's offset and I_c its inertia (world axes):
    # M = [[m·1, −m[r]×], [m[r]×, I_c + m([r]×ᵀ[r]×)]]; its inverse has the diagonal blocks
    # (1/m)·1 − [r]× I_c⁻¹ [r]× and I_c⁻¹ (engine_setconst.c averages the diagonal of each block, and of
    # J M⁻¹ Jᵀ at the COM, whose blocks are (1/m)·1 and I_c⁻¹).
    rx = _skew(ipos)
    inertia_world = props.inertia
    inv_inertia = jnp.linalg.inv(inertia_world)
    rotational_m0 = jnp.diagonal(inertia_world + mass * (rx.T @ rx))
    dof_m0 = jnp.concatenate([jnp.broadcast_to(mass, (3,)), rotational_m0])
    linear_inv = jnp.trace(jnp.eye(3, dtype=f32) / mass - rx @ inv_inertia @ rx) / 3.0
    angular_inv = jnp.trace(inv_inertia) / 3.0
    dof_invweight0 = jnp.concatenate([jnp.broadcast_to(linear_inv, (3,)), jnp.broadcast_to(angular_inv, (3,))])
    body_invweight0 = jnp.stack([jnp.zeros((2,), f32), jnp.stack([1.0 / mass, angular_inv])])
    qpos0 = jnp.concatenate([body_pos, identity_quat])

    # setStat: the bounding box of the body origin, COM, joint anchor (the origin) and geoms (the infinite
    # plane counts as a 0.01 ball at the origin); the body's size is its largest COM-joint or COM-geom reach.
    com = body_pos + ipos
    sphere_pos = body_pos[None, :] + centers
    frames = jnp.stack([body_pos, com])
    box_lo = jnp.min(jnp.concatenate([frames, jnp.full((1, 3), -0.01, f32), sphere_pos - radii[:, None]]), axis=0)
    box_hi = jnp.max(jnp.concatenate([frames, jnp.full((1, 3), 0.01, f32), sphere_pos + radii[:, None]]), axis=0)
    reach = jnp.maximum(jnp.linalg.norm(ipos),
                        jnp.max(radii + jnp.linalg.norm(sphere_pos - com[None, :], axis=1)))
    meansize = jnp.maximum(reach, 1e-5)
    extent = jnp.maximum(jnp.maximum(1e-5, jnp.max(box_hi - box_lo)), 2.0 * meansize)
    stat = template.stat.replace(meaninertia=jnp.mean(dof_m0), meanmass=mass, meansize=meansize, extent=extent,
                                 center=0.5 * (box_lo + box_hi))

    model = template.replace(
        geom_pos=geom_pos, geom_size=geom_size, geom_rbound=geom_rbound, geom_aabb=geom_aabb,
        body_pos=template.body_pos.at[1].set(body_pos),
        body_mass=template.body_mass.at[1].set(mass),
        body_subtreemass=jnp.stack([mass, mass]),
        body_inertia=jnp.concatenate([zeros3, props.moments[None]]),
        body_ipos=jnp.concatenate([zeros3, ipos[None]]),
        body_iquat=template.body_iquat.at[1].set(props.quat),
        body_invweight0=body_invweight0,
        dof_M0=dof_m0, dof_invweight0=dof_invweight0,
        qpos0=qpos0, qpos_spring=qpos0, stat=stat)
    return model, mjx.make_data(model)
