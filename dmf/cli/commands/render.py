"""`dmf render (--model DIR | --scene NAME | --mesh MESH [--grid N]) --tracer T [--res W [H]] [--view AZ EL [DIST]]
[--max-iterations K] --out FILE.exr [--stats S.json] [--preview P.png] [--shadows]`

Renders a field with one tracer into an EXR (channels R G B A Z P.* N.* trace.iterations trace.hit). Fields
live in their own coordinates (normalised for models and meshes); Z and P are written in the source's units
(mesh units for --model and --mesh). The rays are traced in fixed-size jitted chunks, so memory stays bounded
and a progress bar shows the work; compile and run times are measured separately.
"""
from __future__ import annotations

import math

from dmf import distributed
from dmf.cli import distributed_options
from dmf.cli.options import (BDF_TRACERS, MEDIAL_TRACERS, RES_MAX, RES_MIN, add_source_arguments,
                              check_resolution, check_tracer_arguments)
from dmf.errors import DmfInputError


def register(sub) -> None:
    p = sub.add_parser("render", help="render a model, scene or mesh grid with one tracer into an EXR")
    add_source_arguments(p)
    p.add_argument("--res", type=int, nargs="+", default=[512], metavar=("W", "H"),
                   help=f"image width [and height], each {RES_MIN} to {RES_MAX} (default 512²)")
    p.add_argument("--view", type=float, nargs="+", default=None, metavar="DEG",
                   help="orbit view: AZIMUTH ELEVATION [DISTANCE] in degrees (distance in field units; "
                        "default 30 20 and a distance that frames the bounds)")
    p.add_argument("--fov", type=float, default=40.0, help="vertical field of view in degrees (default 40)")
    p.add_argument("--shadows", action="store_true", help="trace hard shadow rays towards the light")
    p.add_argument("--out", required=True, help="output .exr")
    p.add_argument("--stats", default=None, help="write iteration statistics and timings to this .json")
    p.add_argument("--preview", default=None, help="also write a tone-mapped preview to this .png")
    distributed_options.add_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    # The library (JAX) is imported here, not at the top, so that `dmf --help` and argument errors stay instant.
    from dmf.apps.render_files import RenderFiles, render_to_files
    from dmf.apps.sources import framed_orbit, load_field_source
    from dmf.atomic import check_output_file
    from dmf.render import ray_mesh
    from dmf.render.tracers import Tracer

    processes = distributed_options.initialize(args)
    distributed_options.agree_on_arguments(args, processes)

    def prepare():
        # Every output is checked before the render, so that an unwritable one fails at once, and never after the
        # EXR is already on disk without its stats or preview.
        check_output_file(args.out, "--out", (".exr",))
        if args.stats:
            check_output_file(args.stats, "--stats", (".json",))
        if args.preview:
            check_output_file(args.preview, "--preview", (".png",))
        if len(args.res) not in (1, 2):
            raise DmfInputError(f"--res takes W [H], got {len(args.res)} numbers")
        check_resolution("--res", args.res)
        width = args.res[0]
        height = args.res[1] if len(args.res) == 2 else width
        view = args.view if args.view is not None else [30.0, 20.0]
        if len(view) not in (2, 3):
            raise DmfInputError("--view takes AZIMUTH ELEVATION [DISTANCE]")
        if not all(math.isfinite(v) for v in view) or (len(view) == 3 and not view[2] > 0):
            raise DmfInputError(f"--view takes finite angles and a positive distance, got {' '.join(map(str, view))}")
        if not 0 < args.fov < 180:
            raise DmfInputError(f"--fov must be between 0 and 180 degrees (exclusive), got {args.fov}")
        check_tracer_arguments(args)
        source = load_field_source(model=args.model, scene=args.scene, mesh=args.mesh, grid=args.grid,
                                   need_bdf=args.tracer in BDF_TRACERS, raw_bdf=args.raw_bdf,
                                   subdivisions=args.grid_subdivisions)
        if args.tracer in MEDIAL_TRACERS or args.ao == "mfao":
            source.field.require("medial")
        camera, t_max = framed_orbit(source, view[0], view[1], view[2] if len(view) == 3 else None, args.fov,
                                     width, height)
        tracer = Tracer(args.tracer, epsilon=float(args.epsilon), t_max=float(t_max),
                        max_iterations=int(args.max_iterations), understep=float(args.understep),
                        medial_check=float(args.medial_check))
        return source, camera, tracer

    # Several processes share one image: each traces its devices' blocks of rays, all of them get the image,
    # and process 0 alone writes it. A user error on any process stops every one (one line each).
    source, camera, tracer = distributed.checked_together(prepare, processes)
    render_to_files(source, camera, tracer, RenderFiles(args.out, args.preview, args.stats), args.chunk, args.shadows,
                    mfao=args.ao == "mfao", mesh=ray_mesh() if args.all_devices or processes.many else None,
                    write=processes.index == 0)
    return 0
