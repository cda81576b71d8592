"""One interface for "a shape with exact ground truth", whatever it is made of.

Training, evaluation, the proxies command and the experiments need the same few queries of the shape they
work on, in the normalised frame (the release's: median-vertex centre, largest extent 1):

- ``dim``, ``normalization`` (source units → normalised), ``name``;
- ``bounds(pad)`` of the solid;
- ``sample_surface(n, seed)`` → points and outward unit normals;
- ``signed_distance(points)`` → Φ (< 0 inside);
- ``medial_field(points, cap)`` → (M, inside), M = cap where the spoke never meets the medial axis;
- ``backface_distance(points)`` → b, where the shape has one (``has_backface``).

Three implementations: `MeshGeometry` (a triangle mesh, queried through libigl by `dmf.geometry.exact.ExactMesh`),
`dmf.geometry.shape2d.Silhouette` (a PNG silhouette; it satisfies the protocol itself) and `SceneGeometry` (an analytic
`dmf.geometry.scenes` scene). `Reframed` shows any of them in another normalised frame (a model trained on the same
file keeps its own normalisation). `load_geometry` builds the right one from a path or a scene name.

Everything here is the numpy edge: float64 in and out, outside jit.
"""
from __future__ import annotations

import os
import pathlib
from typing import Protocol, runtime_checkable

import jax.numpy as jnp
import numpy as np

import dmf
from dmf.errors import DmfInputError
from dmf.geometry import scenes
from dmf.geometry.exact import ExactMesh
from dmf.geometry.mesh import Mesh, Normalization, load_mesh, normalize_mesh
from dmf.geometry.shape2d import Silhouette


@runtime_checkable
class Geometry(Protocol):
    """What every consumer of exact ground truth may ask of a shape (normalised units, numpy float64)."""

    dim: int
    name: str
    normalization: Normalization
    has_backface: bool

    def bounds(self, pad: float = 0.0) -> tuple[np.ndarray, np.ndarray]: ...

    def sample_surface(self, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]: ...

    def signed_distance(self, points) -> np.ndarray: ...

    def medial_field(self, points, cap: float = np.inf) -> tuple[np.ndarray, np.ndarray]: ...

    def backface_distance(self, points) -> np.ndarray: ...


# ---- meshes --------------------------------------------------------------------------------------------

class MeshGeometry:
    """A triangle mesh in normalised units (its own normalisation, or the one given)."""

    dim = 3
    has_backface = True

    def __init__(self, path, normalization: Normalization | None = None):
        self.path = str(path)
        self.name = pathlib.Path(path).stem
        mesh, self.normalization = normalize_mesh(load_mesh(path), normalization)
        self._init_mesh(mesh)

    @classmethod
    def from_mesh(cls, mesh: Mesh, normalization: Normalization, name: str = "mesh") -> "MeshGeometry":
        """A mesh already in normalised units (e.g. built in code), with the normalisation that made it."""
        self = cls.__new__(cls)
        self.path, self.name, self.normalization = None, name, normalization
        self._init_mesh(mesh)
        return self

    def _init_mesh(self, mesh: Mesh) -> None:
        self.mesh = mesh
        self.exact = ExactMesh(mesh)
        self.lo = mesh.vertices.min(axis=0)
        self.hi = mesh.vertices.max(axis=0)

    def bounds(self, pad: float = 0.0):
        return self.lo - pad, self.hi + pad

    def sample_surface(self, n: int, seed: int):
        return self.exact.sample_surface(n, seed)

    def signed_distance(self, points):
        return self.exact.signed_distance(np.ascontiguousarray(points, np.float64))[0]

    def medial_field(self, points, cap: float = np.inf):
        m, _, inside = self.exact.medial_field(np.ascontiguousarray(points, np.float64), cap=cap)
        return m, inside

    def backface_distance(self, points):
        return self.exact.backface_distance(np.ascontiguousarray(points, np.float64))


# ---- analytic scenes -----------------------------------------------------------------------------------

# Surface samples of a scene are points of a thin band |Φ| < SCENE_BAND·size projected onto Φ = 0; the band
# is thin enough that its density is area-uniform to O(band · curvature).
SCENE_BAND = 0.01
SCENE_PROJECTION_STEPS = 6


class SceneGeometry:
    """An analytic `dmf.geometry.scenes.Scene` (already in its own units: the normalisation is the identity)."""

    dim = 3

    def __init__(self, scene: scenes.Scene):
        self.scene = scene
        self.name = scene.name
        self.path = None
        self.normalization = Normalization.identity()
        self.has_backface = scene.bdf is not None
        self.lo = np.asarray(scene.bounds[0], np.float64)
        self.hi = np.asarray(scene.bounds[1], np.float64)

    def bounds(self, pad: float = 0.0):
        return self.lo - pad, self.hi + pad

    def _eval(self, fn, points) -> np.ndarray:
        return np.asarray(fn(jnp.asarray(np.asarray(points, np.float64).reshape(-1, 3), jnp.float32)), np.float64)

    def signed_distance(self, points):
        return self._eval(self.scene.sdf, points)

    def medial_field(self, points, cap: float = np.inf):
        if self.scene.medial is None:
            raise DmfInputError(f"scene '{self.name}' has no closed-form medial field")
        m = self._eval(self.scene.medial, points)
        return np.where(np.isfinite(m), m, cap), self.signed_distance(points) < 0

    def backface_distance(self, points):
        if not self.has_backface:
            raise DmfInputError(f"scene '{self.name}' has no backface distance")
        return self._eval(self.scene.bdf, points)

    def sample_surface(self, n: int, seed: int):
        """n points on Φ = 0 (band samples moved by Newton steps x ← x − Φ∇Φ/‖∇Φ‖²) and their unit normals."""
        rng = np.random.default_rng(seed)
        size = float(np.max(self.hi - self.lo))
        band = SCENE_BAND * size
        lo, hi = self.bounds(2 * band)
        kept: list[np.ndarray] = []
        count = 0
        while count < n:
            x = rng.uniform(lo, hi, (max(4 * n, 1 << 16), 3))
            x = x[np.abs(self.signed_distance(x)) < band]
            kept.append(x)
            count += len(x)
        x = jnp.asarray(np.concatenate(kept)[:n], jnp.float32)
        for _ in range(SCENE_PROJECTION_STEPS):
            phi, grad = scenes.sdf_and_grad(self.scene, x)
            x = x - (phi / jnp.maximum(jnp.sum(grad * grad, axis=-1), 1e-12))[:, None] * grad
        _, grad = scenes.sdf_and_grad(self.scene, x)
        normals = np.asarray(grad, np.float64)
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        return np.asarray(x, np.float64), normals


# ---- another frame -------------------------------------------------------------------------------------

class Reframed:
    """A geometry seen in another normalised frame: x_here = frame(source(x_geometry)), lengths × ratio."""

    def __init__(self, geometry: Geometry, normalization: Normalization):
        self.geometry = geometry
        self.normalization = normalization
        self.dim = geometry.dim
        self.name = geometry.name
        self.path = getattr(geometry, "path", None)
        self.has_backface = geometry.has_backface
        self.ratio = normalization.scale / geometry.normalization.scale

    def _to_geometry(self, x) -> np.ndarray:
        return self.geometry.normalization.to_normalized(self.normalization.to_mesh(x))

    def _from_geometry(self, x) -> np.ndarray:
        return self.normalization.to_normalized(self.geometry.normalization.to_mesh(x))

    def bounds(self, pad: float = 0.0):
        lo, hi = self.geometry.bounds(0.0)
        return self._from_geometry(lo) - pad, self._from_geometry(hi) + pad

    def sample_surface(self, n: int, seed: int):
        points, normals = self.geometry.sample_surface(n, seed)
        return self._from_geometry(points), normals  # a translation and a uniform scale keep normals

    def signed_distance(self, points):
        return self.geometry.signed_distance(self._to_geometry(np.asarray(points, np.float64))) * self.ratio

    def medial_field(self, points, cap: float = np.inf):
        m, inside = self.geometry.medial_field(self._to_geometry(np.asarray(points, np.float64)), cap=np.inf)
        return np.where(np.isfinite(m), m * self.ratio, cap), inside

    def backface_distance(self, points):
        return self.geometry.backface_distance(self._to_geometry(np.asarray(points, np.float64))) * self.ratio


# ---- the loader ----------------------------------------------------------------------------------------

def load_geometry(source, normalization: Normalization | None = None) -> Geometry:
    """The geometry of a mesh file, a PNG silhouette or a registered scene name.

    With ``normalization`` (e.g. a trained model's), the shape is expressed in that frame instead of its own."""
    p = pathlib.Path(str(source))
    if p.is_file():
        if p.suffix.lower() == ".png":
            silhouette = Silhouette.from_png(p)
            return silhouette if normalization is None else Reframed(silhouette, normalization)
        return MeshGeometry(p, normalization)
    if str(source) in scenes.SCENES:
        geometry = SceneGeometry(scenes.get_scene(str(source)))
        return geometry if normalization is None else Reframed(geometry, normalization)
    raise DmfInputError(f"{source}: no such file (nor a scene: {', '.join(sorted(scenes.SCENES))})")


# ---- the shared data folder ----------------------------------------------------------------------------

def shared_dir() -> pathlib.Path:
    """The shared data folder: $DMF_SHARED, else ``shared`` beside the checkout that holds this package."""
    env = os.environ.get("DMF_SHARED")
    if env:
        return pathlib.Path(env)
    return pathlib.Path(dmf.__file__).resolve().parent.parent.parent / "shared"


def shared_mesh(name: str) -> pathlib.Path:
    """The path of a mesh of the shared folder (it may not exist: callers skip or say so)."""
    return shared_dir() / "meshes" / name


__all__ = ["Geometry", "MeshGeometry", "SceneGeometry", "Silhouette", "Reframed", "load_geometry", "shared_dir",
           "shared_mesh"]
