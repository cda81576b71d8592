"""Pinhole cameras as pytrees: the pose and field of view are traced arrays, the resolution is static.

Pixel (row, col) looks through its centre; row 0 is the top of the image. Directions are unit vectors.
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from dmf.errors import DmfInputError


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Camera:
    eye: jax.Array  # (3,)
    rotation: jax.Array  # (3, 3): rows are right, up, forward (the viewing direction)
    tan_half_fov: jax.Array  # () tangent of half the vertical field of view
    width: int = dataclasses.field(metadata=dict(static=True), default=64)
    height: int = dataclasses.field(metadata=dict(static=True), default=64)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height, self.width)

    def as_dict(self) -> dict:
        """Plain numbers for metadata (EXR attributes, stats JSON)."""
        return {"eye": np.asarray(self.eye).tolist(), "rotation": np.asarray(self.rotation).tolist(),
                "fov_degrees": float(2 * math.degrees(math.atan(float(self.tan_half_fov)))),
                "width": self.width, "height": self.height}


def look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), fov_degrees: float = 40.0,
            width: int = 64, height: int | None = None) -> Camera:
    eye = jnp.asarray(eye, jnp.float32)
    target = jnp.asarray(target, jnp.float32)
    up = jnp.asarray(up, jnp.float32)
    height = width if height is None else height
    if width < 1 or height < 1:
        raise DmfInputError(f"resolution must be positive, got {width}x{height}")
    if not 0 < fov_degrees < 180:
        raise DmfInputError(f"field of view must be in (0, 180) degrees, got {fov_degrees}")
    forward = target - eye
    forward = forward / jnp.linalg.norm(forward)
    right = jnp.cross(forward, up)
    # Looking straight along `up` leaves right undefined; any perpendicular axis will do then.
    alt = jnp.cross(forward, jnp.array([1.0, 0.0, 0.0], jnp.float32))
    right = jnp.where(jnp.linalg.norm(right) > 1e-6, right, alt)
    right = right / jnp.linalg.norm(right)
    true_up = jnp.cross(right, forward)
    rot = jnp.stack([right, true_up, forward])
    return Camera(eye, rot, jnp.float32(math.tan(math.radians(fov_degrees) / 2)), int(width), int(height))


def orbit(azimuth_degrees: float = 30.0, elevation_degrees: float = 20.0, distance: float = 2.5,
          target=(0.0, 0.0, 0.0), fov_degrees: float = 40.0, width: int = 64, height: int | None = None) -> Camera:
    """A camera on a sphere around `target`, y up: azimuth about y from +z, elevation above the xz plane."""
    az, el = math.radians(azimuth_degrees), math.radians(elevation_degrees)
    offset = np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)]) * distance
    eye = np.asarray(target, np.float64) + offset
    return look_at(eye, target, (0.0, 1.0, 0.0), fov_degrees, width, height)


def orbit_views(n: int, elevation_degrees: float = 20.0, first_azimuth_degrees: float = 0.0, **kw) -> list[Camera]:
    """n orbit cameras evenly spaced in azimuth, the first at `first_azimuth_degrees`; `kw` as for `orbit`."""
    return [orbit(360.0 * i / n + first_azimuth_degrees, elevation_degrees, **kw) for i in range(n)]


def framing_distance(bounds, fov_degrees: float, margin: float = 1.1) -> tuple[np.ndarray, float]:
    """Centre of `bounds` and the orbit distance that fits its bounding sphere in the field of view."""
    lo, hi = np.asarray(bounds[0], np.float64), np.asarray(bounds[1], np.float64)
    centre, radius = (lo + hi) / 2, float(np.linalg.norm(hi - lo)) / 2
    return centre, margin * radius / math.sin(math.radians(fov_degrees) / 2)


def pixel_rays(camera: Camera, rows: jax.Array, cols: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Origins and unit directions (..., 3) through the centres of pixels (rows, cols)."""
    aspect = camera.width / camera.height
    v = 1.0 - 2.0 * (rows.astype(jnp.float32) + 0.5) / camera.height
    u = (2.0 * (cols.astype(jnp.float32) + 0.5) / camera.width - 1.0) * aspect
    local = jnp.stack([u * camera.tan_half_fov, v * camera.tan_half_fov, jnp.ones_like(u)], axis=-1)
    d = local @ camera.rotation
    d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
    return jnp.broadcast_to(camera.eye, d.shape), d


def camera_rays(camera: Camera) -> tuple[jax.Array, jax.Array]:
    """All rays, row-major: (H·W, 3) origins and directions."""
    rows, cols = jnp.meshgrid(jnp.arange(camera.height), jnp.arange(camera.width), indexing="ij")
    o, d = pixel_rays(camera, rows.reshape(-1), cols.reshape(-1))
    return o, d
