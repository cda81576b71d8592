"""Field sources: what `dmf render` and `dmf trace` trace, loaded from a trained model, a scene or a mesh.

    source = load_field_source(model="runs/bunny_default")          # or scene="torus", or mesh="m.ply", grid=64
    camera, t_max = framed_orbit(source, 30.0, 20.0, width=256)
    view = render_source(source, camera, Tracer("medial", t_max=t_max), chunk=65536)   # view.images in mesh units

Own rays go through `dmf.render.trace_in_chunks(source.field, source.params, ...)` after `source.to_field`.

A source is a field in its own coordinates (normalised for models and meshes, the scene's for scenes) with
the normalisation that maps the user's coordinates into them, so that results can be given back in the
units the user works in (mesh units for models and meshes).
"""
from __future__ import annotations

import dataclasses
import sys
from typing import Any, NamedTuple, Optional

import numpy as np

import dmf
from dmf.apps.ambient_occlusion import DEFAULT_CONSTANTS, AOConstants, load_constants, medial_field_ao
from dmf.errors import DmfInputError
from dmf.fields import Field, field_from_network, field_from_scene, grids
from dmf.fields.grids import field_from_grid
from dmf.geometry import MeshGeometry, scenes
from dmf.geometry.mesh import Normalization
from dmf.model.model_io import ModelConfig, load_model, sample_box
from dmf.render import Images, default_light, images_from_rays, iteration_stats, trace_in_chunks
from dmf.render.camera import Camera, camera_rays, framing_distance, orbit

# A mesh source's N³ grids: N by default and its range (N³ float32 values per grid, sampled at every call).
DEFAULT_GRID = 64
GRID_RANGE = (4, 512)
# The BDF correction of a source's grid uses the plain whole-cell rule (k = 1): the grid is rebuilt on every
# `dmf render --mesh`, and k³ sub-cells cost k³ times the face search. `dmf.fields.grids` defaults to 2 for the
# stored grids of the experiments; each value is what its users have always had.
GRID_SUBDIVISIONS = 1
# A trained model lives in the normalised frame (largest extent 1), so this box frames any of them: the
# framing of a model whose config.json records no bounds (an older dmf wrote it).
MODEL_BOUNDS = ((-0.5,) * 3, (0.5,) * 3)


class FieldSource(NamedTuple):
    """A field to trace and how its coordinates relate to the user's."""

    field: Field
    params: Any  # the field's arrays: network params, grid arrays, or None for a scene
    normalization: Normalization  # field coordinates = (source − center)·scale
    bounds: tuple  # ((lo), (hi)) of the solid in field coordinates
    description: dict  # what was loaded, for metadata

    def to_field(self, x: np.ndarray) -> np.ndarray:
        return self.normalization.to_normalized(x)

    def to_source(self, x: np.ndarray) -> np.ndarray:
        return self.normalization.to_mesh(x)

    def length_to_source(self, d: np.ndarray) -> np.ndarray:
        return self.normalization.length_to_mesh(d)

    def ao_constants(self) -> AOConstants:
        """The model's calibrated MFAO constants when it has them, else the defaults fitted across the shared
        meshes (also for a scene or a mesh: the release's saturate at our normalisation)."""
        if self.description["kind"] == "model":
            return load_constants(self.description["path"])[0]
        return DEFAULT_CONSTANTS


def load_field_source(model=None, scene: str | None = None, mesh=None, grid: int | None = None,
                      need_bdf: bool = False, raw_bdf: bool = False, subdivisions: int = GRID_SUBDIVISIONS,
                      progress: bool = True) -> FieldSource:
    """Exactly one of a trained model directory, an analytic scene name or a mesh file.

    A mesh is traced as discrete N³ grids (N = `grid`, default 64): the SDF grid, and with `need_bdf` the
    conservatively corrected BDF grid (`subdivisions` sub-cells per axis) or, with `raw_bdf`, the raw one.
    `progress` reports the grid sampling on stderr."""
    if sum(x is not None for x in (model, scene, mesh)) != 1:
        raise DmfInputError("give exactly one of a model, a scene or a mesh")
    if grid is not None and mesh is None:
        raise DmfInputError("--grid applies only to --mesh")
    if scene is not None:
        s = scenes.get_scene(scene)
        return FieldSource(field_from_scene(s), None, Normalization.identity(), s.bounds,
                           {"kind": "scene", "name": s.name})
    if model is not None:
        params, config = load_model(model)
        recorded = ModelConfig.from_dict(config)
        normalization = Normalization.identity() if recorded.normalization is None else recorded.normalization
        return FieldSource(field_from_network(params, sample_box(recorded)), params, normalization,
                           MODEL_BOUNDS if recorded.bounds is None else recorded.bounds,
                           {"kind": "model", "path": str(model)})
    return mesh_grid_source(mesh, DEFAULT_GRID if grid is None else int(grid), need_bdf, raw_bdf, subdivisions,
                            progress)


def mesh_grid_source(mesh, n: int, need_bdf: bool, raw_bdf: bool, subdivisions: int,
                     progress: bool = True) -> FieldSource:
    """A mesh as N³ grids in its normalised frame (see `load_field_source`)."""
    if not GRID_RANGE[0] <= n <= GRID_RANGE[1]:
        raise DmfInputError(f"--grid must be between {GRID_RANGE[0]} and {GRID_RANGE[1]}, got {n}")
    geometry = MeshGeometry(mesh)
    faces = int(len(geometry.mesh.faces))
    if progress:
        print(f"dmf: sampling {n}³ grids from {mesh} ({faces} faces)", file=sys.stderr)
    sampled, info = grids.mesh_grids(geometry.exact, n, correct=need_bdf and not raw_bdf, raw_bdf=need_bdf and raw_bdf,
                                     subdivisions=subdivisions, progress=progress)
    desc = {"kind": "mesh", "path": str(mesh), "grid": n, "faces": faces,
            "bdf": ("raw" if raw_bdf else "corrected") if need_bdf else None,
            "generation": dict(info)}
    params = grids.with_bdf(sampled, sampled.bdf) if need_bdf else grids.Grid(sampled.sdf, sampled.lo, sampled.hi)
    return FieldSource(field_from_grid("bdf" if need_bdf else "sdf"), params, geometry.normalization,
                       (tuple(geometry.lo.tolist()), tuple(geometry.hi.tolist())), desc)


# ---- one view of a source ------------------------------------------------------------------------------

class SourceView(NamedTuple):
    """A rendered view of a source: images with depth and position in the source's units."""

    images: Images
    ao: Optional[np.ndarray]  # (H, W) MFAO, 0 on misses; None unless asked for
    stats: dict  # iteration statistics, compile and run seconds, rays per second


def framed_orbit(source: FieldSource, azimuth: float, elevation: float, distance: float | None = None,
                 fov_degrees: float = 40.0, width: int = 512, height: int | None = None) -> tuple[Camera, float]:
    """An orbit camera around the centre of the source's bounds (distance None: the one that frames them)
    and the t_max that reaches past the far side of the bounds."""
    centre, framing = framing_distance(source.bounds, fov_degrees)
    distance = framing if distance is None else float(distance)
    if not distance > 0:
        raise DmfInputError(f"view distance must be positive, got {distance}")
    camera = orbit(azimuth, elevation, distance, target=tuple(centre.tolist()), fov_degrees=fov_degrees,
                   width=width, height=width if height is None else height)
    radius = float(np.linalg.norm(np.subtract(source.bounds[1], source.bounds[0]))) / 2
    return camera, distance + 2 * radius


def render_source(source: FieldSource, camera: Camera, tracer, chunk: int, shadows: bool = False,
                  mfao: bool = False, desc: str = "render", mesh=None) -> SourceView:
    """The source seen by the camera through `trace_in_chunks` (its rays split over ``mesh``'s devices if
    given), lit by `default_light(camera)`."""
    height, width = camera.height, camera.width
    origins, directions = (np.asarray(a) for a in camera_rays(camera))
    rays, timings = trace_in_chunks(source.field, source.params, tracer, origins, directions, chunk,
                                    default_light(camera), shadows, desc=desc, mesh=mesh)
    images = images_from_rays(rays, height, width)
    hit = images.hit
    ao = None
    if mfao:
        ao = medial_field_ao(source.field, source.params, rays.position, rays.normal, hit.reshape(-1),
                             source.ao_constants()).reshape(hit.shape)
    images = images._replace(
        depth=np.where(hit, source.length_to_source(images.depth), np.inf).astype(np.float32),
        position=np.where(hit[..., None], source.to_source(images.position), 0.0).astype(np.float32))
    stats = iteration_stats(images.iterations, hit)
    stats.update(timings)
    stats["rays_per_second"] = hit.size / timings["run_s"] if timings["run_s"] > 0 else None
    if shadows:
        stats["shadow_iterations_hit_mean"] = float(images.shadow_iterations[hit].mean()) if hit.any() else None
        stats["shadowed_fraction_of_hits"] = float(images.shadow[hit].mean()) if hit.any() else None
    return SourceView(images, ao, stats)


# What render_metadata says of its numbers: one unit system for every length in a render's EXR and stats.
RENDER_UNITS = ("source units (mesh units for --model and --mesh, the scene's for --scene): Z, P, camera.eye, "
                "tracer.epsilon and tracer.t_max; field = (source - normalization.center) * normalization.scale")
# The tracer's lengths; the other settings are ratios, counts or switches.
TRACER_LENGTHS = ("epsilon", "t_max", "medial_cap")


def render_metadata(source: FieldSource, camera: Camera, tracer, shadows: bool) -> dict:
    """What a render's EXR and stats JSON record about how it was made, every length in the source's units
    (the depth and position channels are too), with the normalisation that gives the field's own."""
    cam = camera.as_dict()
    cam["eye"] = source.to_source(np.asarray(cam["eye"], np.float64)).tolist()
    settings = dataclasses.asdict(tracer)
    for k in TRACER_LENGTHS:
        if settings.get(k) is not None:
            settings[k] = float(source.length_to_source(np.float64(settings[k])))
    return {"camera": cam, "tracer": settings, "field": source.field.name,
            "source": source.description, "shadows": bool(shadows), "dmf_version": dmf.__version__,
            "normalization": source.normalization.as_dict(), "units": RENDER_UNITS}


__all__ = ["FieldSource", "SourceView", "framed_orbit", "render_source", "render_metadata", "load_field_source", "mesh_grid_source", "MODEL_BOUNDS"]
