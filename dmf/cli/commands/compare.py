"""`dmf compare (--model DIR | --scene NAME) (--rays R.npy | --rays-from-sphere N) --tracer T [--reference sphere]
[--mesh MESH] [--out C.json]`

Traces the same rays with a tracer and with a reference tracer (sphere tracing) of the same field, and prints
the metrics that separate the tracer's error from the network's (`dmf.render.metrics.tracing_metrics`): lost
(the reference's hits the tracer misses), same depth (the reference's hits it hits within 1e-3 of the shape's
size), gained, iterations per hit and per ray and their ratios; with --mesh, the exact mesh's hits that each
tracer misses (exact ray casting, libigl). R is (N, 6) in the source's coordinates, as for `dmf trace`; the
mesh is in the same coordinates (for --model, the mesh it was trained on). --rays-from-sphere N draws N rays
from a sphere of 1.5 × the half-diagonal of the shape's box towards uniform points of the box
(`dmf.render.views.rays_from_sphere`, --seed). --out writes the metrics as JSON.
"""
from __future__ import annotations

import sys

import numpy as np

from dmf.cli.options import (CHUNK, EPSILON, INT32_MAX, MAX_ITERATIONS, MEDIAL_TRACERS, SCENE_NAMES, TRACER_NAMES,
                             UNDERSTEP, BDF_TRACERS, add_medial_check_argument,
                             check_tracer_arguments)
from dmf.errors import DmfInputError

# The sphere's radius over the box's half-diagonal: every origin outside the box, every ray through it.
SPHERE_RADIUS_FACTOR = 1.5


def register(sub) -> None:
    p = sub.add_parser("compare", help="compare a tracer with sphere tracing of the same field on the same rays")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--model", metavar="DIR", help="trained model directory (dmf train)")
    scene = src.add_argument("--scene", metavar="NAME", help="analytic scene: %(scene_names)s")
    scene.scene_names = SCENE_NAMES  # read by the help formatter only
    rays = p.add_mutually_exclusive_group(required=True)
    rays.add_argument("--rays", help="(N, 6) .npy: origin xyz, unit direction xyz, in the source's coordinates")
    rays.add_argument("--rays-from-sphere", type=int, metavar="N",
                      help=f"N rays from a sphere of {SPHERE_RADIUS_FACTOR} x the box's half-diagonal to uniform "
                           "points of the box")
    p.add_argument("--seed", type=int, default=0, help="seed of --rays-from-sphere (default 0)")
    # Checked in run(), not by argparse `choices`, so that a wrong name is one line like every other user error.
    tracer = p.add_argument("--tracer", required=True, metavar="TRACER", help="the tracer under test: %(tracer_names)s")
    tracer.tracer_names = TRACER_NAMES
    p.add_argument("--reference", default="sphere", metavar="TRACER", help="the reference tracer (default sphere)")
    p.add_argument("--mesh", dest="exact_mesh", metavar="MESH",
                   help="also count the exact mesh's hits (ray casting) that each tracer misses")
    p.add_argument("--out", help="write the metrics to this .json")
    p.add_argument("--max-iterations", type=int, default=MAX_ITERATIONS, metavar="K",
                   help=f"iteration cap of both tracers (default {MAX_ITERATIONS})")
    p.add_argument("--epsilon", type=float, default=EPSILON,
                   help=f"hit threshold in field units, both tracers (default {EPSILON:g})")
    p.add_argument("--understep", type=float, default=UNDERSTEP, help=f"medial step factor (default {UNDERSTEP})")
    add_medial_check_argument(p)
    p.add_argument("--chunk", type=int, default=CHUNK, help=f"rays per jitted chunk (default {CHUNK})")
    p.set_defaults(func=run)


def check_args(args) -> None:
    """The cheap checks, before anything is loaded: one line each (exit 2)."""
    from dmf.atomic import check_output_file

    if args.out is not None:
        check_output_file(args.out, "--out", (".json",))
    for flag, name in (("--tracer", args.tracer), ("--reference", args.reference)):
        if name not in TRACER_NAMES:
            raise DmfInputError(f"{flag}: unknown tracer {name!r}; choose one of {', '.join(TRACER_NAMES)}")
    check_tracer_arguments(args)
    if args.rays_from_sphere is not None and not 1 <= args.rays_from_sphere <= INT32_MAX:
        raise DmfInputError(f"--rays-from-sphere must be between 1 and {INT32_MAX}, got {args.rays_from_sphere}")
    if not 0 <= args.seed < 2**32:
        raise DmfInputError(f"--seed must be in [0, 2^32), got {args.seed}")


def run(args) -> int:
    # The library (JAX) is imported here, not at the top, so that `dmf --help` and argument errors stay instant.
    from dmf.apps.sources import load_field_source
    from dmf.atomic import save_json
    from dmf.geometry.exact import ExactMesh
    from dmf.geometry.mesh import Mesh, load_mesh
    from dmf.inputs import load_rays
    from dmf.render import trace_in_chunks
    from dmf.render.metrics import same_depth_tolerance, tracing_metrics
    from dmf.render.tracers import Tracer
    from dmf.render.views import rays_from_sphere

    check_args(args)
    kinds = (args.reference, args.tracer)
    # Every input is read before any ray is traced, so that a bad one costs no tracing.
    source = load_field_source(model=args.model, scene=args.scene, need_bdf=any(k in BDF_TRACERS for k in kinds))
    for kind in kinds:
        if kind in MEDIAL_TRACERS:
            source.field.require("medial")
        if kind in BDF_TRACERS:
            source.field.require("bdf")
    if args.rays is not None:
        origins, directions = load_rays(args.rays)
        origins = source.to_field(origins)
        rays_desc = {"file": str(args.rays)}
    else:
        origins, directions = rays_from_sphere(source.bounds, args.rays_from_sphere, args.seed, SPHERE_RADIUS_FACTOR)
        rays_desc = {"from_sphere": args.rays_from_sphere, "seed": args.seed, "radius_factor": SPHERE_RADIUS_FACTOR}
    exact = None
    if args.exact_mesh is not None:
        mesh = load_mesh(args.exact_mesh)
        exact = ExactMesh(Mesh(source.to_field(mesh.vertices), mesh.faces))

    lo, hi = (np.asarray(b, np.float64) for b in source.bounds)
    centre, radius = (lo + hi) / 2, float(np.linalg.norm(hi - lo)) / 2
    t_max = float(np.max(np.linalg.norm(origins - centre, axis=1))) + 2 * radius  # past the bounds' far side
    base = Tracer(args.reference, epsilon=float(args.epsilon), t_max=t_max, max_iterations=int(args.max_iterations),
                  understep=float(args.understep), medial_check=float(args.medial_check))
    traces, seconds = {}, {}
    for role, kind in (("reference", args.reference), ("tracer", args.tracer)):
        out, timings = trace_in_chunks(source.field, source.params, base.replace(kind=kind), origins, directions,
                                       args.chunk, desc=f"trace {kind}")
        traces[role] = {"hit": out.hit, "depth": out.depth, "iterations": out.iterations}
        seconds[role] = timings
    exact_hit = None
    if exact is not None:
        t_exact, exact_hit, _ = exact.ray_first_hit(origins, directions)
        exact_hit = exact_hit & (t_exact <= t_max)  # the tracers give up at t_max
    tolerance = same_depth_tolerance(source.bounds)
    metrics = tracing_metrics(traces["reference"], traces["tracer"], tolerance, exact_hit=exact_hit)
    for line in table(metrics, args.reference, args.tracer):
        print(line)
    if args.out is not None:
        save_json(args.out, {"source": source.description, "rays": rays_desc, "reference": args.reference,
                             "tracer": args.tracer, "mesh": args.exact_mesh,
                             "settings": {"epsilon": args.epsilon, "max_iterations": args.max_iterations,
                                          "understep": args.understep, "medial_check": args.medial_check,
                                          "t_max": t_max, "units": "field (normalised for a model)"},
                             "metrics": metrics, "seconds": seconds})
        print(f"dmf: wrote {args.out}", file=sys.stderr)
    return 0


def _share(value) -> str:
    return "–" if value is None else f"{100 * value:.3f}%"


def _number(value) -> str:
    return "–" if value is None else f"{value:.2f}"


def table(m: dict, reference: str, tracer: str) -> list[str]:
    """The printed comparison: one row per metric, the reference's and the tracer's column."""
    w = max(len(reference), len(tracer), 8)
    rows = [f"{m['rays']} rays; {reference} hits {m['reference_hits']}, {tracer} hits {m['hits']}",
            f"{'':<34}{reference:>{w}}  {tracer:>{w}}  ratio",
            f"{'iterations per hit':<34}{_number(m['reference_iterations_per_hit']):>{w}}  "
            f"{_number(m['iterations_per_hit']):>{w}}  {_number(m['ratio_per_hit'])}",
            f"{'iterations per ray':<34}{_number(m['reference_iterations_per_ray']):>{w}}  "
            f"{_number(m['iterations_per_ray']):>{w}}  {_number(m['ratio_per_ray'])}"]
    if "exact_hits" in m:
        rows.append(f"{'misses against the exact mesh':<34}{_share(m['reference_exact_misses']):>{w}}  "
                    f"{_share(m['exact_misses']):>{w}}  (of {m['exact_hits']} exact hits)")
    rows += [f"{'lost (of ' + reference + ' hits)':<34}{'':>{w}}  {_share(m['lost']):>{w}}",
             f"{'same depth (of ' + reference + ' hits)':<34}{'':>{w}}  {_share(m['same_depth']):>{w}}  "
             f"(|Δdepth| <= {m['depth_tolerance']:.3g})",
             f"{'gained (of ' + reference + ' hits)':<34}{'':>{w}}  {_share(m['gained']):>{w}}"]
    return rows
