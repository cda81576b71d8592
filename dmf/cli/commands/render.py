"""`dmf render (--model DIR | --scene NAME | --mesh MESH [--grid N]) --tracer T [--res W [H]] [--view AZ EL [DIST]]
[--max-iterations K] --out FILE.exr [--stats S.json] [--preview P.png] [--shadows]`

Renders a field with one tracer into an EXR (channels R G B A Z P.* N.* trace.iterations trace.hit). Fields
live in their own coordinates (normalised for models and meshes); Z and P are written in the source's units
(mesh units for --model and --mesh). The rays are traced in fixed-size jitted chunks, so memory stays bounded
and a progress bar shows the work; compile and run times are measured separately.
"""
from __future__ import annotations

import math
import sys

import numpy as np

from dmf import distributed
from dmf.errors import DmfInputError
from dmf.source_options import BDF_TRACERS, MEDIAL_TRACERS, add_source_arguments, check_tracer_arguments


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
    p.add_argument("--stats", default=None, help="write iteration statistics and timings to this .json")
    p.add_argument("--preview", default=None, help="also write a tone-mapped preview to this .png")
    distributed.add_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    # The library (JAX) is imported here, not at the top, so that `dmf --help` and argument errors stay instant.
    from dmf.apps.sources import framed_orbit, load_field_source, render_metadata, render_source
    from dmf.atomic import atomic_outputs, check_output_file, save_json
    from dmf.render.exr import render_channels, write_exr, write_preview_png
    from dmf.render import ray_mesh
    from dmf.render.tracers import Tracer

    processes = distributed.initialize(args)
    distributed.agree_on_arguments(args, processes)

    def prepare():
        # Every output is checked before the render, so that an unwritable one fails at once, and never after the
        # EXR is already on disk without its stats or preview.
        check_output_file(args.out, "--out", (".exr",))
        if args.stats:
            check_output_file(args.stats, "--stats", (".json",))
        if args.preview:
            check_output_file(args.preview, "--preview", (".png",))
        if len(args.res) not in (1, 2) or min(args.res) < 1 or max(args.res) > 16384:
            raise DmfInputError("--res takes W [H], each between 1 and 16384")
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
                        max_iterations=int(args.max_iterations), understep=float(args.understep))
        return source, camera, tracer, width, height

    # Several processes share one image: each traces its devices' blocks of rays, all of them get the image,
    # and process 0 alone writes it. A user error on any process stops every one (one line each).
    source, camera, tracer, width, height = distributed.checked_together(prepare, processes)
    rendered = render_source(source, camera, tracer, args.chunk, args.shadows, mfao=args.ao == "mfao",
                             desc=f"render {width}x{height} {args.tracer}",
                             mesh=ray_mesh() if args.all_devices or processes.many else None)
    if processes.index != 0:
        return 0
    stats = rendered.stats
    metadata = render_metadata(source, camera, tracer, args.shadows)
    channels = render_channels(rendered.images, rendered.ao)
    rgb, hit = rendered.images.rgb, rendered.images.hit
    # Only the EXR's channels (and the preview's rgb and hit) are kept past this point: at 4096² the other
    # whole-image arrays are some 400 MiB that would otherwise sit beside the writer's interleaved copy.
    del rendered
    # The EXR, preview and stats replace their files together: if the preview or the stats cannot be written
    # (a full disk), no new EXR is left without them, and every old file is still there.
    outputs = [args.out] + [p for p in (args.preview, args.stats) if p]
    with atomic_outputs(outputs) as temps:
        write_exr(temps[0], channels, metadata)
        del channels
        if args.preview:
            write_preview_png(temps[1], rgb, hit.astype(np.float32))
        if args.stats:
            save_json(temps[-1], {"stats": stats, **metadata})
    h = stats["iterations_hit"]["mean"]
    print(f"dmf: {args.out}: {width}x{height} {args.tracer}, hit {stats['hit_fraction']:.3f}, "
          f"iterations {stats['iterations_all']['mean']:.2f} (hit {h if h is None else round(h, 2)}), "
          f"compile {stats['compile_s']:.2f} s, run {stats['run_s']:.2f} s", file=sys.stderr)
    return 0
