"""`dmf trace (--model DIR | --scene NAME | --mesh MESH [--grid N]) --tracer T --rays R.npy --out O.npz
[--max-iterations K]`

Traces the user's own rays. R is (N, 6): origin then unit direction, in the source's coordinates (mesh units
for --model and --mesh; they are mapped by the stored normalisation, normalised = (x − center)·scale, and t
is scaled back by 1/scale). O holds t (inf on a miss), hit, position (the point at t_max on a miss), normal
(0 on a miss) and iterations per ray.
"""
from __future__ import annotations

import math
import sys

import numpy as np

from dmf.cli.options import BDF_TRACERS, MEDIAL_TRACERS, add_source_arguments, check_tracer_arguments
from dmf.errors import DmfInputError


def register(sub) -> None:
    p = sub.add_parser("trace", help="trace your own rays (N, 6) through a model, scene or mesh grid")
    add_source_arguments(p)
    p.add_argument("--rays", required=True, help="(N, 6) .npy: origin xyz, unit direction xyz")
    p.add_argument("--out", required=True, help="output .npz")
    p.add_argument("--t-max", type=float, default=None,
                   help="miss distance in source units (default: past the far side of the bounds for every ray)")
    p.set_defaults(func=run)


def run(args) -> int:
    # The library (JAX) is imported here, not at the top, so that `dmf --help` and argument errors stay instant.
    from dmf.apps.ambient_occlusion import medial_field_ao
    from dmf.apps.sources import load_field_source
    from dmf.atomic import check_output_file, save_npz
    from dmf.inputs import load_rays
    from dmf.render import ray_mesh, trace_in_chunks
    from dmf.render.tracers import Tracer

    check_output_file(args.out, "--out", (".npz",))
    check_tracer_arguments(args)
    if args.t_max is not None and not (math.isfinite(args.t_max) and args.t_max > 0):
        raise DmfInputError(f"--t-max must be finite and positive, got {args.t_max}")
    origins, directions = load_rays(args.rays)
    source = load_field_source(model=args.model, scene=args.scene, mesh=args.mesh, grid=args.grid,
                               need_bdf=args.tracer in BDF_TRACERS, raw_bdf=args.raw_bdf,
                               subdivisions=args.grid_subdivisions)
    if args.tracer in MEDIAL_TRACERS or args.ao == "mfao":
        source.field.require("medial")
    o = source.to_field(origins)
    scale = float(source.normalization.length_to_normalized(1.0))
    if args.t_max is not None:
        t_max = args.t_max * scale
    else:
        lo, hi = (np.asarray(b, np.float64) for b in source.bounds)
        centre, radius = (lo + hi) / 2, float(np.linalg.norm(hi - lo)) / 2
        t_max = float(np.max(np.linalg.norm(o - centre, axis=1))) + 2 * radius
    tracer = Tracer(args.tracer, epsilon=float(args.epsilon), t_max=float(t_max),
                    max_iterations=int(args.max_iterations), understep=float(args.understep),
                    medial_check=float(args.medial_check))
    out, timings = trace_in_chunks(source.field, source.params, tracer, o, directions, args.chunk,
                                   desc=f"trace {args.tracer}", mesh=ray_mesh() if args.all_devices else None)
    hit = out.hit
    result = {
        "t": np.where(hit, source.length_to_source(out.depth), np.inf),
        "hit": hit,
        "position": source.to_source(out.position),  # misses: the point at t_max
        "normal": out.normal.astype(np.float64),
        "iterations": out.iterations.astype(np.int32),
    }
    if args.ao == "mfao":
        result["ao"] = medial_field_ao(source.field, source.params, out.position, out.normal, hit,
                                       source.ao_constants()).astype(np.float64)
    save_npz(args.out, result)
    print(f"dmf: {args.out}: {len(hit)} rays, hit {hit.mean():.3f}, mean iterations {out.iterations.mean():.2f}, "
          f"compile {timings['compile_s']:.2f} s, run {timings['run_s']:.2f} s", file=sys.stderr)
    return 0
