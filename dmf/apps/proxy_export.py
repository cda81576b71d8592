"""Sphere proxies in the formats physics engines and viewers read, and the mass properties of their union.

    props = union_mass_properties(centers, radii, density)          # JAX: mass, centre of mass, inertia
    text = mjcf_string(centers, radii, "bunny")                     # MuJoCo: one free body, a geom per sphere
    text = urdf_string(centers, radii, "bunny")                     # one link, a collision sphere each
    mesh = spheres_mesh(centers, radii)                             # trimesh: an icosphere per sphere
    write_proxies("bunny.xml", centers, radii, metadata)            # the format the suffix names, atomically

Everything is in the mesh's units: a length of 1 is whatever the mesh's unit is, and MuJoCo reads it as a
metre; the density is mass per unit³ (default 1000, water in kg/m³ for a mesh in metres).

Overlapping spheres must not count their common volume twice, so the MJCF and URDF carry an explicit
inertial of the *union*. It is integrated over the power diagram of the spheres: the union is the disjoint
union of the pieces B_k ∩ P_k, ball k cut by its power cell (a convex polyhedron whose planes are the
radical planes of k's neighbours). Each plane cuts a cap off ball k; ball − Σ caps has closed-form volume,
first and second moments, and it is exact unless two caps of one ball overlap, where their common part was
removed twice. Only that excess is left to quadrature: along a ray from c_k every cap is an interval, so
the radial integrals of 1, x and xxᵀ are closed-form, and the directions are a Gauss-Legendre (cos θ) ×
uniform (φ) product rule. One sphere, two overlapping ones, disjoint ones: exact up to float32 rounding
(~1e-7). Three or more overlapping: ≈ 1e-4 of the mass and inertia even on dense random sets (measured
against four times the directions; tests/test_proxy_export.py checks a brute-force grid).
"""
from __future__ import annotations

import functools
import io
import json
import math
import pathlib
from typing import Any, Mapping, NamedTuple
from xml.sax.saxutils import quoteattr

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

from dmf.atomic import atomic_path, save_json, save_text
from dmf.errors import DmfInputError

DENSITY = 1000.0
FORMATS = (".json", ".xml", ".urdf", ".ply")
FORMATS_3D = (".xml", ".urdf", ".ply")  # the engines' and viewers' formats: 3D spheres only
# Gauss-Legendre nodes in cos θ (and twice as many uniform φ): 1152 directions per sphere.
POLAR_NODES = 24
ICOSPHERE_SUBDIVISIONS = 2  # 320 faces per sphere in the .ply


class MassProperties(NamedTuple):
    """The rigid body of a union of spheres at a uniform density, in the mesh's frame and units."""
    mass: jax.Array  # ()
    center: jax.Array  # (3,) centre of mass
    inertia: jax.Array  # (3, 3) inertia tensor about the centre of mass, mesh axes
    moments: jax.Array  # (3,) principal moments, ascending
    quat: jax.Array  # (4,) w, x, y, z: the rotation whose columns are the principal axes (the inertial frame)


# ---- mass properties of a union of spheres (JAX) ---------------------------------------------------------

def _direction_rule(polar_nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit directions (D, 3) and weights (D,) summing to 4π, exact for spherical polynomials of degree
    < 2·polar_nodes."""
    z, wz = np.polynomial.legendre.leggauss(polar_nodes)
    azimuths = 2 * polar_nodes
    phi = (np.arange(azimuths) + 0.5) * 2 * np.pi / azimuths
    s = np.sqrt(1 - z * z)
    u = np.stack([s[:, None] * np.cos(phi)[None], s[:, None] * np.sin(phi)[None],
                  np.broadcast_to(z[:, None], (polar_nodes, azimuths))], axis=-1).reshape(-1, 3)
    w = np.broadcast_to(wz[:, None] * (2 * np.pi / azimuths), (polar_nodes, azimuths)).reshape(-1)
    return u, w


def _cap_integrals(h, r):
    """∫ over the cap {y·n > h} of the ball |y| ≤ r, by slices s = y·n from h to r: the volume, the first
    moment along n, and the second moments along n and across it (per unit of n nᵀ and of 1 − n nᵀ)."""
    def between(f):
        return f(r) - f(h)
    volume = between(lambda s: jnp.pi * (r * r * s - s ** 3 / 3))
    along = between(lambda s: jnp.pi * (r * r * s * s / 2 - s ** 4 / 4))
    normal = between(lambda s: jnp.pi * (r * r * s ** 3 / 3 - s ** 5 / 5))
    across = between(lambda s: jnp.pi / 4 * (r ** 4 * s - 2 * r * r * s ** 3 / 3 + s ** 5 / 5))
    return volume, along, normal, across


def _piece_moments(k, centers, radii, directions, weights):
    """∫ 1, ∫ y, ∫ yyᵀ (y = x − c_k) over ball k cut by its power cell: the part of the union k owns.

    The cell's planes cut caps off the ball. ball − Σ caps is closed-form and exact where the caps do not
    overlap; where they do it removed their common part more than once, and that excess is the only thing
    integrated by the direction rule (along each ray, every cap and the piece are intervals)."""
    c, r = centers[k], radii[k]
    offset = centers - c[None, :]
    distance = jnp.sqrt(jnp.sum(offset * offset, axis=1))
    # |x−c_k|² − r_k² ≤ |x−c_j|² − r_j²  ⇔  y·n_j ≤ h_j, n_j the unit vector towards c_j.
    power = jnp.sum(offset * offset, axis=1) - radii * radii + r * r
    index = jnp.arange(radii.shape[0])
    coincident = distance == 0
    safe_distance = jnp.where(coincident, 1.0, distance)
    normals = offset / safe_distance[:, None]
    # A concentric sphere has no plane: the larger one owns the ball, and of duplicates the lowest index.
    owned_by_other = (power < 0) | ((power == 0) & (index < k))
    h = jnp.where(coincident, jnp.where(owned_by_other, -jnp.inf, jnp.inf), power / (2.0 * safe_distance))
    h = jnp.clip(jnp.where(index == k, jnp.inf, h), -r, r)

    cap_volume, cap_along, cap_normal, cap_across = _cap_integrals(h, r)
    nn = normals[:, :, None] * normals[:, None, :]
    eye = jnp.eye(3, dtype=centers.dtype)
    volume = 4.0 / 3.0 * jnp.pi * r ** 3 - jnp.sum(cap_volume)
    first = -jnp.sum(normals * cap_along[:, None], axis=0)
    second = (4.0 / 15.0 * jnp.pi * r ** 5 - jnp.sum(cap_across)) * eye \
        - jnp.sum(nn * (cap_normal - cap_across)[:, None, None], axis=0)

    # On the ray y = t·u, cap j is a prefix [0, P_j] (u·n_j < 0) or a suffix [S_j, r] (u·n_j > 0) of [0, r],
    # and the piece is what they leave, [t_lo, t_hi].
    un = directions @ normals.T  # (D, K)
    crossing = h[None, :] / jnp.where(un == 0, 1.0, un)
    parallel_inside = (un == 0) & (h[None, :] < 0)
    prefix_end = jnp.where(un < 0, jnp.clip(crossing, 0.0, r), jnp.where(parallel_inside, r, 0.0))
    suffix_start = jnp.where(un > 0, jnp.clip(crossing, 0.0, r), r)
    t_lo = jnp.max(prefix_end, axis=1)
    t_hi = jnp.maximum(t_lo, jnp.min(suffix_start, axis=1))

    def excess(n):
        """Σ_j ∫_{cap j} t^n dt − ∫_{caps' union} t^n dt on each ray."""
        g = lambda t: t ** (n + 1) / (n + 1)  # noqa: E731
        caps = jnp.sum(g(prefix_end) + g(r) - g(suffix_start), axis=1)
        return weights * (caps - g(t_lo) - g(r) + g(t_hi))

    e2, e3, e4 = excess(2), excess(3), excess(4)
    volume = volume + jnp.sum(e2)
    first = first + jnp.sum(directions * e3[:, None], axis=0)
    second = second + directions.T @ (directions * e4[:, None])
    # From y = x − c_k back to x: ∫x = c·V + ∫y, ∫xxᵀ = ccᵀV + c(∫y)ᵀ + (∫y)cᵀ + ∫yyᵀ.
    return (volume, c * volume + first,
            jnp.outer(c, c) * volume + jnp.outer(c, first) + jnp.outer(first, c) + second)


@functools.partial(jax.jit, static_argnames=("polar_nodes",))
def union_mass_properties(centers, radii, density=DENSITY, polar_nodes: int = POLAR_NODES) -> MassProperties:
    """Mass, centre of mass and inertia of the union of the spheres (centers (K, 3), radii (K,)) at a uniform
    `density`; pure and jitted, float32. Module docstring: the quadrature and its accuracy."""
    centers = jnp.asarray(centers, jnp.float32)
    radii = jnp.asarray(radii, jnp.float32)
    density = jnp.asarray(density, jnp.float32)
    # Integrated about the volume-weighted mean centre and in units of the largest radius, so that neither
    # a mesh far from its origin nor one in large units loses float32 digits to cancellation or range.
    volume_weights = radii ** 3
    origin = jnp.sum(centers * volume_weights[:, None], axis=0) / jnp.sum(volume_weights)
    scale = jnp.max(radii)
    local_centers = (centers - origin[None, :]) / scale
    local_radii = radii / scale
    u, w = _direction_rule(polar_nodes)
    u, w = jnp.asarray(u, jnp.float32), jnp.asarray(w, jnp.float32)
    piece = functools.partial(_piece_moments, centers=local_centers, radii=local_radii, directions=u, weights=w)
    volumes, firsts, seconds = jax.lax.map(piece, jnp.arange(radii.shape[0]), batch_size=16)
    volume, first, second = jnp.sum(volumes), jnp.sum(firsts, axis=0), jnp.sum(seconds, axis=0)
    local_com = first / volume
    central = second - volume * jnp.outer(local_com, local_com)  # ∫ (x − com)(x − com)ᵀ
    inertia = (jnp.trace(central) * jnp.eye(3, dtype=jnp.float32) - central) * (density * scale ** 5)
    inertia = 0.5 * (inertia + inertia.T)
    moments, quat = principal_axes(inertia)
    return MassProperties(density * volume * scale ** 3, origin + local_com * scale, inertia, moments, quat)


def principal_axes(inertia) -> tuple[jax.Array, jax.Array]:
    """Principal moments (ascending) of a symmetric 3 × 3 inertia tensor and the unit quaternion (w, x, y, z)
    of the proper rotation whose columns are the principal axes: inertia = R·diag(moments)·Rᵀ."""
    moments, axes = jnp.linalg.eigh(inertia)
    # eigh may return a reflection; flipping one axis makes it a rotation without changing R·D·Rᵀ.
    axes = axes.at[:, 2].multiply(jnp.sign(jnp.linalg.det(axes)))
    return moments, rotation_to_quat(axes)


def rotation_to_quat(rotation) -> jax.Array:
    """The unit quaternion (w, x, y, z), w ≥ 0, of a rotation matrix, from its largest-magnitude component
    (Shepperd's method, stable for every rotation)."""
    m = rotation
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    candidates = jnp.stack([
        jnp.stack([1 + trace, m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]]),
        jnp.stack([m[2, 1] - m[1, 2], 1 + m[0, 0] - m[1, 1] - m[2, 2], m[0, 1] + m[1, 0], m[0, 2] + m[2, 0]]),
        jnp.stack([m[0, 2] - m[2, 0], m[0, 1] + m[1, 0], 1 - m[0, 0] + m[1, 1] - m[2, 2], m[1, 2] + m[2, 1]]),
        jnp.stack([m[1, 0] - m[0, 1], m[0, 2] + m[2, 0], m[1, 2] + m[2, 1], 1 - m[0, 0] - m[1, 1] + m[2, 2]]),
    ])
    # Row i is 4·q_i·q; the row with the largest diagonal entry 4·q_i² divides best.
    best = jnp.argmax(jnp.diagonal(candidates))
    q = candidates[best] / jnp.linalg.norm(candidates[best])
    return q * jnp.where(q[0] < 0, -1.0, 1.0)


# ---- the file formats (numpy edge) ---------------------------------------------------------------------

def _spheres(centers, radii, dim: int = 3) -> tuple[np.ndarray, np.ndarray]:
    centers = np.asarray(centers, np.float64)
    radii = np.asarray(radii, np.float64)
    if centers.ndim != 2 or centers.shape[1] != dim or radii.shape != centers.shape[:1] or len(radii) == 0:
        raise DmfInputError(f"sphere proxies must be centres (K, {dim}) and radii (K,), K ≥ 1; got "
                            f"{centers.shape} and {radii.shape}")
    if not (np.all(np.isfinite(centers)) and np.all(np.isfinite(radii)) and np.all(radii > 0)):
        raise DmfInputError("sphere proxies must have finite centres and positive, finite radii")
    return centers, radii


def _numbers(values) -> str:
    """Space-separated shortest round-trip decimals: the file holds exactly the floats computed."""
    return " ".join(repr(float(v)) for v in np.ravel(values))


def _mass_numbers(centers, radii, density: float) -> dict[str, np.ndarray]:
    props = union_mass_properties(centers, radii, density)
    return {name: np.asarray(value, np.float64) for name, value in props._asdict().items()}


def _xml_comment(metadata: Mapping[str, Any] | None) -> str:
    if not metadata:
        return ""
    text = json.dumps(metadata, sort_keys=False, default=str)
    # "--" may not appear inside an XML comment.
    while "--" in text:
        text = text.replace("--", "- -")
    return f"  <!-- dmf proxies: {text} -->\n"


def mjcf_string(centers, radii, name: str = "proxies", density: float = DENSITY,
                metadata: Mapping[str, Any] | None = None) -> str:
    """MJCF: one body `name` with a free joint (so it can fall), a sphere geom per proxy, and the explicit
    inertial of the union at `density`; in the mesh's units, the body frame at the mesh's origin."""
    centers, radii = _spheres(centers, radii)
    props = _mass_numbers(centers, radii, density)
    return mjcf_body_string(centers, radii, name, props["mass"], props["center"], props["moments"], props["quat"],
                            metadata)


def mjcf_body_string(centers, radii, name, mass, center, moments, quat,
                     metadata: Mapping[str, Any] | None = None) -> str:
    """`mjcf_string` with a given inertial: mass, centre of mass (3,), principal moments (3,) and the
    inertial frame's quaternion (w, x, y, z)."""
    centers, radii = _spheres(centers, radii)
    geoms = "".join(f'      <geom name={quoteattr(f"{name}_{i}")} type="sphere" pos="{_numbers(c)}" '
                    f'size="{_numbers([r])}"/>\n' for i, (c, r) in enumerate(zip(centers, radii)))
    return (f"<mujoco model={quoteattr(name)}>\n{_xml_comment(metadata)}"
            "  <worldbody>\n"
            f"    <body name={quoteattr(name)}>\n"
            f"      <freejoint name={quoteattr(f'{name}_free')}/>\n"
            f'      <inertial pos="{_numbers(center)}" quat="{_numbers(quat)}" '
            f'mass="{_numbers([mass])}" diaginertia="{_numbers(moments)}"/>\n'
            f"{geoms}"
            "    </body>\n"
            "  </worldbody>\n"
            "</mujoco>\n")


def urdf_string(centers, radii, name: str = "proxies", density: float = DENSITY,
                metadata: Mapping[str, Any] | None = None) -> str:
    """URDF: one link `name` with a collision sphere per proxy (origin xyz = its centre) and the inertial of
    the union at `density` (URDF's full tensor about the centre of mass); in the mesh's units."""
    centers, radii = _spheres(centers, radii)
    props = _mass_numbers(centers, radii, density)
    i = props["inertia"]
    tensor = (f'ixx="{_numbers([i[0, 0]])}" ixy="{_numbers([i[0, 1]])}" ixz="{_numbers([i[0, 2]])}" '
              f'iyy="{_numbers([i[1, 1]])}" iyz="{_numbers([i[1, 2]])}" izz="{_numbers([i[2, 2]])}"')
    collisions = "".join(f'    <collision name={quoteattr(f"{name}_{k}")}>\n'
                         f'      <origin xyz="{_numbers(c)}" rpy="0 0 0"/>\n'
                         f'      <geometry><sphere radius="{_numbers([r])}"/></geometry>\n'
                         "    </collision>\n" for k, (c, r) in enumerate(zip(centers, radii)))
    return ('<?xml version="1.0"?>\n'
            f"<robot name={quoteattr(name)}>\n{_xml_comment(metadata)}"
            f"  <link name={quoteattr(name)}>\n"
            "    <inertial>\n"
            f'      <origin xyz="{_numbers(props["center"])}" rpy="0 0 0"/>\n'
            f'      <mass value="{_numbers([props["mass"]])}"/>\n'
            f"      <inertia {tensor}/>\n"
            "    </inertial>\n"
            f"{collisions}"
            "  </link>\n"
            "</robot>\n")


def spheres_mesh(centers, radii, subdivisions: int = ICOSPHERE_SUBDIVISIONS) -> trimesh.Trimesh:
    """The spheres as one triangle mesh, an icosphere each (vertices on the sphere), for viewing."""
    centers, radii = _spheres(centers, radii)
    unit = trimesh.creation.icosphere(subdivisions=subdivisions)
    vertices = centers[:, None, :] + radii[:, None, None] * np.asarray(unit.vertices)[None]
    faces = np.asarray(unit.faces)[None] + (np.arange(len(radii)) * len(unit.vertices))[:, None, None]
    return trimesh.Trimesh(vertices.reshape(-1, 3), faces.reshape(-1, 3), process=False)


def ply_bytes(centers, radii, metadata: Mapping[str, Any] | None = None) -> bytes:
    """`spheres_mesh` as binary PLY, the metadata as one JSON header comment."""
    data = trimesh.exchange.ply.export_ply(spheres_mesh(centers, radii), encoding="binary")
    if not metadata:
        return data
    end = data.index(b"\n") + 1
    end = data.index(b"\n", end) + 1  # after "ply" and "format ...": where PLY's comments go
    comment = "comment dmf proxies: " + json.dumps(metadata, default=str).replace("\n", " ") + "\n"
    return data[:end] + comment.encode("utf-8") + data[end:]


def check_proxy_output(path, dim: int) -> None:
    """A one-line DmfInputError unless the suffix of `path` names a proxy format for a `dim`-D model."""
    suffix = pathlib.Path(path).suffix.lower()
    if suffix not in FORMATS:
        raise DmfInputError(f"{path} must end in {' or '.join(FORMATS)}")
    if suffix in FORMATS_3D and dim != 3:
        raise DmfInputError(f"{path}: {suffix} holds 3D spheres; a {dim}D model's proxies can only be written as .json")


def write_proxies(path, centers, radii, metadata: Mapping[str, Any] | None = None, name: str | None = None,
                  density: float = DENSITY) -> None:
    """Write the spheres in the format the suffix of `path` names, atomically: .json {"spheres": [[x, y, (z,)
    r], ...], **metadata}; .xml MJCF and .urdf (`name`, default the file's stem, at `density`) and .ply
    (`spheres_mesh`), each with the metadata in a comment."""
    centers = np.asarray(centers, np.float64)
    check_proxy_output(path, centers.shape[-1] if centers.ndim == 2 else 0)
    suffix = pathlib.Path(path).suffix.lower()
    metadata = dict(metadata or {})
    if suffix == ".json":
        radii = np.asarray(radii, np.float64)
        save_json(path, {"spheres": np.concatenate([centers, radii[:, None]], axis=1).tolist(), **metadata})
        return
    if not (math.isfinite(density) and density > 0):
        raise DmfInputError(f"the density must be positive and finite, got {density}")
    name = name or pathlib.Path(path).stem
    if suffix == ".ply":
        data = ply_bytes(centers, radii, metadata)
        with atomic_path(path, suffix=".ply") as tmp:
            tmp.write_bytes(data)
        return
    metadata["density"] = float(density)
    writer = mjcf_string if suffix == ".xml" else urdf_string
    save_text(path, writer(centers, radii, name, density, metadata))


def read_ply_comment(data: bytes) -> dict | None:
    """The metadata `ply_bytes` put in a PLY header, or None."""
    header = data[:data.index(b"end_header")].decode("ascii", "replace")
    for line in io.StringIO(header):
        if line.startswith("comment dmf proxies: "):
            return json.loads(line[len("comment dmf proxies: "):])
    return None
