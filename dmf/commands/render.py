"""`dmf render (--model DIR | --scene NAME | --mesh MESH [--grid N]) --tracer T [--res W [H]] [--view AZ EL [DIST]]
[--max-iterations K] --out FILE.exr [--stats S.json] [--preview P.png] [--shadows]`

Renders a field with one tracer into an EXR (channels R G B A Z P.* N.* trace.iterations trace.hit). Fields
live in their own coordinates (normalised for models and meshes); Z and P are written in the source's units
(mesh units for --model and --mesh). The rays are traced in fixed-size jitted chunks, so memory stays bounded
and a progress bar shows the work; compile and run times are measured separately.
"""
from __future__ import annotations

import dataclasses
import sys
import time
from typing import Any

import numpy as np

from dmf.errors import DmfInputError


# ---- sources (shared with `dmf trace`) ---------------------------------------------------------------

@dataclasses.dataclass
class Source:
    field: Any
    params: Any
    normalization: Any  # dmf.mesh.Normalization: field coordinates = (source − center)·scale
    bounds: tuple  # bounds of the solid in field coordinates
    description: dict

    def to_field(self, x: np.ndarray) -> np.ndarray:
        return self.normalization.to_normalized(x)

    def to_source(self, x: np.ndarray) -> np.ndarray:
        return self.normalization.to_mesh(x)

    def length_to_source(self, d: np.ndarray) -> np.ndarray:
        return self.normalization.length_to_mesh(d)


def add_source_arguments(p) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--model", metavar="DIR", help="trained model directory (dmf train)")
    src.add_argument("--scene", metavar="NAME", help="analytic scene: sphere box torus capsule spheres gears mountain")
    src.add_argument("--mesh", metavar="MESH", help="triangle mesh, traced as discrete SDF/BDF grids")
    p.add_argument("--grid", type=int, default=None, metavar="N",
                   help="grid resolution N³ for --mesh (default 64)")
    p.add_argument("--raw-bdf", action="store_true",
                   help="--mesh: trace the raw (uncorrected, unsafe) BDF grid instead of the corrected one")
    p.add_argument("--grid-subdivisions", type=int, default=1, metavar="K",
                   help="--mesh: bound each cell by K³ sub-cells in the BDF correction (default 1)")
    p.add_argument("--tracer", required=True, choices=("sphere", "relaxed", "enhanced", "medial", "backface"))
    p.add_argument("--max-iterations", type=int, default=100, metavar="K", help="iteration cap (default 100)")
    p.add_argument("--epsilon", type=float, default=1e-4, help="hit threshold in field units (default 1e-4)")
    p.add_argument("--understep", type=float, default=0.95, help="medial tracer step factor (default 0.95)")
    p.add_argument("--chunk", type=int, default=65536, help="rays per jitted chunk (default 65536)")
    p.add_argument("--ao", choices=("none", "mfao"), default="none",
                   help="add an 'ao' channel/array: medial-field AO (MODEL_DIR/ao.json constants if present, "
                        "else the release's)")


def load_source(args, need_bdf: bool) -> Source:
    from dmf.mesh import Normalization

    if args.grid is not None and not args.mesh:
        raise DmfInputError("--grid applies only to --mesh")
    if args.scene:
        from dmf import scenes
        from dmf.fields import field_from_scene

        scene = scenes.get_scene(args.scene)
        return Source(field_from_scene(scene), None, Normalization.identity(), scene.bounds,
                      {"kind": "scene", "name": scene.name})
    if args.model:
        from dmf.fields import field_from_network
        from dmf.model_io import load_model

        params, config = load_model(args.model)
        norm = config.get("normalization")
        normalization = Normalization.from_dict(norm) if norm else Normalization.identity()
        return Source(field_from_network(), params, normalization, ((-0.5,) * 3, (0.5,) * 3),
                      {"kind": "model", "path": str(args.model)})
    from dmf import grids
    from dmf.exact import ExactMesh
    from dmf.fields import field_from_grid
    from dmf.mesh import load_normalized_mesh

    n = 64 if args.grid is None else int(args.grid)
    if not 4 <= n <= 512:
        raise DmfInputError(f"--grid must be between 4 and 512, got {n}")
    mesh, normalization = load_normalized_mesh(args.mesh)
    exact = ExactMesh(mesh)
    print(f"dmf: sampling {n}³ grids from {args.mesh} ({len(mesh.faces)} faces)", file=sys.stderr)
    grid, info = grids.mesh_grids(exact, n, correct=need_bdf and not args.raw_bdf, raw_bdf=need_bdf and args.raw_bdf,
                                  subdivisions=args.grid_subdivisions, progress=True)
    lo, hi = mesh.bounds
    desc = {"kind": "mesh", "path": str(args.mesh), "grid": n, "faces": int(len(mesh.faces)),
            "bdf": ("raw" if args.raw_bdf else "corrected") if need_bdf else None,
            "generation": {k: v for k, v in info.items()}}
    params = {k: grid[k] for k in ("sdf", "lo", "hi")}
    if need_bdf:
        params = grids.with_stacked_bdf({**params, "bdf": grid["bdf"]})
    return Source(field_from_grid("bdf" if need_bdf else "sdf"), params, normalization,
                  (tuple(lo.tolist()), tuple(hi.tolist())), desc)


def make_tracer(args, t_max: float):
    from dmf.tracers import Tracer

    if args.max_iterations < 1:
        raise DmfInputError(f"--max-iterations must be at least 1, got {args.max_iterations}")
    if not args.epsilon > 0:
        raise DmfInputError(f"--epsilon must be positive, got {args.epsilon}")
    if args.chunk < 1:
        raise DmfInputError(f"--chunk must be positive, got {args.chunk}")
    return Tracer(args.tracer, epsilon=float(args.epsilon), t_max=float(t_max),
                  max_iterations=int(args.max_iterations), understep=float(args.understep))


def trace_in_chunks(source: Source, tracer, origins: np.ndarray, directions: np.ndarray, chunk: int,
                    light=None, shadows: bool = False, desc: str = "tracing") -> tuple[dict, dict]:
    """Per-ray outputs over jitted fixed-size chunks with a progress bar; (outputs, timings)."""
    import jax
    import jax.numpy as jnp
    from tqdm import tqdm

    from dmf.render import render_rays

    n = len(origins)
    chunk = int(min(chunk, max(n, 1)))
    fn = jax.jit(render_rays, static_argnames=("shadows", "chunk_size"))
    light = jnp.asarray([0.0, 1.0, 0.0] if light is None else light, jnp.float32)
    example = (jnp.zeros((chunk, 3), jnp.float32), jnp.tile(jnp.asarray([[0.0, 0.0, 1.0]]), (chunk, 1)))
    t0 = time.perf_counter()
    compiled = fn.lower(source.field, source.params, *example, tracer, light, shadows=shadows,
                        chunk_size=chunk).compile()
    compile_s = time.perf_counter() - t0
    outputs: dict[str, np.ndarray] = {}
    t0 = time.perf_counter()
    with tqdm(total=n, desc=desc, unit="ray", unit_scale=True, file=sys.stderr, leave=False) as bar:
        for s in range(0, n, chunk):
            o = origins[s:s + chunk]
            d = directions[s:s + chunk]
            pad = chunk - len(o)
            if pad:
                o = np.concatenate([o, np.broadcast_to(o[:1], (pad, 3))])
                d = np.concatenate([d, np.broadcast_to(d[:1], (pad, 3))])
            out = compiled(source.field, source.params, jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32),
                           tracer, light)
            out = jax.device_get(out)
            for k, v in out.items():
                if k not in outputs:
                    outputs[k] = np.empty((n,) + v.shape[1:], v.dtype)
                outputs[k][s:s + chunk - pad] = v[:chunk - pad]
            bar.update(chunk - pad)
    run_s = time.perf_counter() - t0
    return outputs, {"compile_s": compile_s, "run_s": run_s}


def medial_field_ao(source: Source, args, positions: np.ndarray, normals: np.ndarray, hit: np.ndarray) -> np.ndarray:
    """MFAO at the hit points (field units), 0 on misses; the model's calibrated constants when it has them."""
    import jax
    import jax.numpy as jnp

    from dmf.ambient_occlusion import RELEASE_CONSTANTS, load_constants, mfao_at

    source.field.require("medial")
    constants = load_constants(args.model)[0] if getattr(args, "model", None) else RELEASE_CONSTANTS
    ao = jax.jit(mfao_at)(source.field, source.params, jnp.asarray(positions, jnp.float32),
                          jnp.asarray(normals, jnp.float32), constants=constants)
    return np.where(hit, np.asarray(ao).reshape(hit.shape), 0.0).astype(np.float32)


# ---- dmf render --------------------------------------------------------------------------------------

def register(sub) -> None:
    p = sub.add_parser("render", help="render a model, scene or mesh grid with one tracer into an EXR")
    add_source_arguments(p)
    p.add_argument("--res", type=int, nargs="+", default=[512], metavar=("W", "H"), help="resolution (default 512²)")
    p.add_argument("--view", type=float, nargs="+", default=None, metavar="DEG",
                   help="orbit view: AZIMUTH ELEVATION [DISTANCE] in degrees (distance in field units; "
                        "default 30 20 and a distance that frames the bounds)")
    p.add_argument("--fov", type=float, default=40.0, help="vertical field of view in degrees (default 40)")
    p.add_argument("--shadows", action="store_true", help="trace hard shadow rays towards the light")
    p.add_argument("--out", required=True, help="output .exr")
    p.add_argument("--stats", default=None, help="write iteration statistics and timings to this JSON")
    p.add_argument("--preview", default=None, help="also write a tone-mapped PNG preview")
    p.set_defaults(func=run)


def run(args) -> int:
    from dmf import __version__
    from dmf.atomic import save_json
    from dmf.camera import camera_rays, framing_distance, orbit
    from dmf.exr import write_preview_png, write_render_exr
    from dmf.render import ALBEDO, default_light, iteration_stats

    if not str(args.out).lower().endswith(".exr"):
        raise DmfInputError(f"--out must be an .exr file, got {args.out}")
    if len(args.res) not in (1, 2) or min(args.res) < 1 or max(args.res) > 16384:
        raise DmfInputError("--res takes W [H], each between 1 and 16384")
    width = args.res[0]
    height = args.res[1] if len(args.res) == 2 else width
    view = args.view if args.view is not None else [30.0, 20.0]
    if len(view) not in (2, 3):
        raise DmfInputError("--view takes AZIMUTH ELEVATION [DISTANCE]")
    source = load_source(args, need_bdf=args.tracer == "backface")
    if args.tracer == "medial" or args.ao == "mfao":
        source.field.require("medial")
    centre, auto_distance = framing_distance(source.bounds, args.fov)
    distance = float(view[2]) if len(view) == 3 else auto_distance
    if not distance > 0:
        raise DmfInputError(f"view distance must be positive, got {distance}")
    camera = orbit(view[0], view[1], distance, target=tuple(centre.tolist()), fov_degrees=args.fov,
                   width=width, height=height)
    radius = float(np.linalg.norm(np.subtract(source.bounds[1], source.bounds[0]))) / 2
    tracer = make_tracer(args, t_max=distance + 2 * radius)
    origins, directions = (np.asarray(a) for a in camera_rays(camera))
    light = default_light(camera)
    out, timings = trace_in_chunks(source, tracer, origins, directions, args.chunk, light, args.shadows,
                                   desc=f"render {width}x{height} {args.tracer}")
    images = {k: v.reshape((height, width) + v.shape[1:]) for k, v in out.items()}
    hit = images["hit"]
    ao = None
    if args.ao == "mfao":
        ao = medial_field_ao(source, args, out["position"], out["normal"], hit.reshape(-1)).reshape(hit.shape)
    # Z and P in the source's units.
    images["depth"] = np.where(hit, source.length_to_source(images["depth"]), np.inf).astype(np.float32)
    images["position"] = np.where(hit[..., None], source.to_source(images["position"]), 0.0).astype(np.float32)
    images["rgb"] = images["shading"][..., None] * np.asarray(ALBEDO, np.float32)
    stats = iteration_stats(images["iterations"], hit)
    stats.update(timings)
    stats["rays_per_second"] = hit.size / timings["run_s"] if timings["run_s"] > 0 else None
    if args.shadows:
        stats["shadow_iterations_hit_mean"] = float(images["shadow_iterations"][hit].mean()) if hit.any() else None
        stats["shadowed_fraction_of_hits"] = float(images["shadow"][hit].mean()) if hit.any() else None
    metadata = {"camera": camera.as_dict(), "tracer": dataclasses.asdict(tracer), "field": source.field.name,
                "source": source.description, "shadows": bool(args.shadows), "dmf_version": __version__,
                "units": "source (mesh units for --model/--mesh)"}
    write_render_exr(args.out, images, metadata, ao=ao)
    if args.preview:
        write_preview_png(args.preview, images["rgb"], images["hit"].astype(np.float32))
    if args.stats:
        save_json(args.stats, {"stats": stats, **metadata})
    h = stats["iterations_hit"]["mean"]
    print(f"dmf: {args.out}: {width}x{height} {args.tracer}, hit {stats['hit_fraction']:.3f}, "
          f"iterations {stats['iterations_all']['mean']:.2f} (hit {h if h is None else round(h, 2)}), "
          f"compile {timings['compile_s']:.2f} s, run {timings['run_s']:.2f} s", file=sys.stderr)
    return 0
