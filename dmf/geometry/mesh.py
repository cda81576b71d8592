"""Mesh loading, validation and normalisation (the numpy edge of the codebase).

Mesh files are untrusted input: every failure becomes a `MeshError` with a one-line reason, and
imperfect but usable meshes (holes, inconsistent winding) load with a `MeshWarning`; their inside/outside
is still decided by the generalised winding number downstream (dmf.geometry.exact).
"""
from __future__ import annotations

import dataclasses
import os
import pathlib
import warnings

import numpy as np
import trimesh

from dmf.errors import MeshError

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off")
# A face is degenerate when its area is below this fraction of the squared bounding-box extent.
DEGENERATE_AREA_FRACTION = 1e-14
# trimesh merges vertices on coordinates rounded to 1e-8 and cast to int64, which overflows beyond ~9e10: the
# topology checks of a mesh with larger coordinates would be garbage (and numpy warns on every cast).
MAX_COORDINATE = 1e10


class MeshWarning(UserWarning):
    """The mesh is usable but imperfect (not watertight, inconsistent winding)."""


@dataclasses.dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh: float64 (n, 3) vertices and int64 (m, 3) faces, both C-contiguous (libigl 2.6 needs this)."""

    vertices: np.ndarray
    faces: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "vertices", np.ascontiguousarray(self.vertices, dtype=np.float64))
        object.__setattr__(self, "faces", np.ascontiguousarray(self.faces, dtype=np.int64))

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices.min(axis=0), self.vertices.max(axis=0)

    @property
    def extent(self) -> float:
        lo, hi = self.bounds
        return float(np.max(hi - lo))


@dataclasses.dataclass(frozen=True, eq=False)
class Normalization:
    """normalised = (x - center) * scale. The release's convention: median-vertex centre, largest extent 1."""

    center: np.ndarray
    scale: float

    def to_normalized(self, x) -> np.ndarray:
        return (np.asarray(x, dtype=np.float64) - self.center) * self.scale

    def to_mesh(self, x) -> np.ndarray:
        return np.asarray(x, dtype=np.float64) / self.scale + self.center

    def length_to_mesh(self, d) -> np.ndarray:
        return np.asarray(d, dtype=np.float64) / self.scale

    def length_to_normalized(self, d) -> np.ndarray:
        return np.asarray(d, dtype=np.float64) * self.scale

    def as_dict(self) -> dict:
        return {"center": [float(c) for c in self.center], "scale": float(self.scale)}

    @classmethod
    def from_dict(cls, d: dict) -> "Normalization":
        return cls(center=np.asarray(d["center"], dtype=np.float64), scale=float(d["scale"]))

    @classmethod
    def identity(cls, dim: int = 3) -> "Normalization":
        return cls(center=np.zeros(dim), scale=1.0)


def _read_trimesh(path: pathlib.Path):
    try:
        # NaN or huge coordinates make trimesh's own casts warn; load_mesh reports them as one MeshError.
        with np.errstate(all="ignore"):
            loaded = trimesh.load(str(path), process=False, force=None)
    except Exception as e:  # trimesh raises many types on malformed files; all mean "cannot parse"
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        if isinstance(e, ImportError):
            # A binary STL whose triangle count does not fit its size falls back to the ASCII reader, which
            # wants an optional text-encoding module: the module is not what is wrong with the file.
            reason = f"not a valid {path.suffix.lower()[1:].upper()} file"
        raise MeshError(f"cannot read mesh {path}: {reason[:200]}") from None
    if isinstance(loaded, trimesh.Scene):
        meshes = [g for g in loaded.geometry.values() if isinstance(g, trimesh.Trimesh)]
        if not meshes:
            if loaded.geometry:
                raise MeshError(f"mesh {path} is not made of triangles (it holds no triangle geometry)")
            raise MeshError(f"mesh {path} is empty")
        loaded = trimesh.util.concatenate(meshes)
    if not isinstance(loaded, trimesh.Trimesh):
        kind = type(loaded).__name__
        if getattr(loaded, "vertices", None) is not None and len(loaded.vertices) == 0:
            raise MeshError(f"mesh {path} is empty")
        raise MeshError(f"mesh {path} is not made of triangles (it loads as a {kind})")
    return loaded


def load_mesh(path: str | os.PathLike) -> Mesh:
    """Read an OBJ, PLY, STL or OFF triangle mesh, validated; raises MeshError with a one-line reason."""
    path = pathlib.Path(path)
    if not path.exists():
        raise MeshError(f"mesh file not found: {path}")
    if path.is_dir():
        raise MeshError(f"mesh path is a directory, not a file: {path}")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise MeshError(f"unknown mesh format '{path.suffix or '(none)'}' for {path}; use one of {', '.join(MESH_SUFFIXES)}")
    if not os.access(path, os.R_OK):
        raise MeshError(f"mesh file is not readable: {path}")
    if path.stat().st_size == 0:
        raise MeshError(f"mesh {path} is empty (0 bytes)")

    raw = _read_trimesh(path)
    vertices = np.asarray(raw.vertices, dtype=np.float64)
    faces = np.asarray(raw.faces)
    if vertices.size == 0 or faces.size == 0:
        if vertices.size == 0:
            raise MeshError(f"mesh {path} is empty (no vertices)")
        raise MeshError(f"mesh {path} is not made of triangles (no faces)")
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise MeshError(f"mesh {path} does not have 3-D vertices (vertex array of shape {vertices.shape})")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise MeshError(f"mesh {path} is not made of triangles (faces have {faces.shape[-1]} corners)")
    if not np.all(np.isfinite(vertices)):
        bad = int(np.sum(~np.all(np.isfinite(vertices), axis=1)))
        raise MeshError(f"mesh {path} has non-finite coordinates ({bad} vertices with NaN or inf)")
    largest = float(np.max(np.abs(vertices)))
    if largest > MAX_COORDINATE:
        raise MeshError(f"mesh {path} has coordinates up to {largest:.3g}, beyond ±{MAX_COORDINATE:.0e}; "
                        f"rescale it (dmf normalises every mesh to unit size anyway)")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise MeshError(f"mesh {path} has face indices outside its {len(vertices)} vertices")
    return clean_mesh(vertices, faces, name=str(path))


def clean_mesh(vertices: np.ndarray, faces: np.ndarray, name: str = "mesh") -> Mesh:
    """Drop degenerate faces and unreferenced vertices, then warn about holes and inconsistent winding."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    extent = float(np.max(vertices.max(0) - vertices.min(0))) if len(vertices) else 0.0
    tri = vertices[faces]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    repeated = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])
    good = (area2 > 2 * DEGENERATE_AREA_FRACTION * extent**2) & ~repeated
    if extent == 0.0 or not np.any(good):
        raise MeshError(f"{name} has degenerate faces only (zero area)")
    faces = faces[good]
    used = np.unique(faces)
    remap = np.full(len(vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    mesh = Mesh(vertices[used], remap[faces])

    # Topology checks on a vertex-merged copy: a file may split vertices along seams without being open.
    merged = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)
    problems = []
    if not merged.is_watertight:
        problems.append("is not watertight")
    inconsistent = not merged.is_winding_consistent
    inverted = (not inconsistent) and merged.is_watertight and merged.volume < 0
    if inconsistent or inverted:
        # The winding number needs coherent outward faces: with a third of the faces flipped it reads
        # ~1/3 inside. Re-orient per connected body (BFS over edges, then outward by signed volume).
        merged.fix_normals(multibody=True)
        mesh = Mesh(np.asarray(merged.vertices), np.asarray(merged.faces))
        problems.append("has inconsistent winding (re-oriented)" if inconsistent else "has inward-facing faces (inverted)")
    if problems:
        warnings.warn(
            f"{name} {' and '.join(problems)}; inside/outside comes from the generalised winding number",
            MeshWarning,
            stacklevel=3,
        )
    return mesh


def normalization_of(mesh: Mesh) -> Normalization:
    """Median-vertex centre and largest bounding-box extent 1, as the DMF release does."""
    center = np.median(mesh.vertices, axis=0)
    return Normalization(center=center, scale=1.0 / mesh.extent)


def normalize_mesh(mesh: Mesh, normalization: Normalization | None = None) -> tuple[Mesh, Normalization]:
    normalization = normalization or normalization_of(mesh)
    return Mesh(normalization.to_normalized(mesh.vertices), mesh.faces), normalization


def load_normalized_mesh(path: str | os.PathLike) -> tuple[Mesh, Normalization]:
    return normalize_mesh(load_mesh(path))


def mesh_from_trimesh(tm) -> Mesh:
    """A Mesh from a trimesh.Trimesh built in code (trimesh.creation), without the file checks."""
    return Mesh(np.asarray(tm.vertices), np.asarray(tm.faces))
