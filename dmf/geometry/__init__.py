"""Geometry and exact ground truth, the numpy/libigl edge: meshes (`mesh`, `exact`), PNG silhouettes (`shape2d`),
analytic scenes (`scenes`) and the one interface over all of them (`interface`: `Geometry`, `load_geometry`).

Layer 1 of the pipeline: it imports only the base modules (`dmf.errors`, `dmf.atomic`, `dmf.chunking`)."""
from dmf.geometry.interface import (
                                    Geometry,
                                    MeshGeometry,
                                    Reframed,
                                    SceneGeometry,
                                    Silhouette,
                                    load_geometry,
                                    shared_dir,
                                    shared_mesh,
)

__all__ = ["Geometry", "MeshGeometry", "SceneGeometry", "Silhouette", "Reframed", "load_geometry", "shared_dir",
           "shared_mesh"]
