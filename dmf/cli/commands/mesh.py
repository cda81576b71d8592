"""`dmf mesh MODEL_DIR --res N --out surface.ply [--field sdf|medial] [--level L]`: a trained model's level set
as a triangle mesh, in the mesh's own units.

Marching cubes (scikit-image) over an N³ grid that covers the trained solid's bounds (config.json) with a
margin, evaluated and triangulated slab by slab, so that memory stays bounded by a slab and the mesh
(N = 512 runs on a laptop); a progress bar shows the slabs. The default is the learned surface, Φ = 0;
`--level L` extracts Φ = L (an offset surface, L in mesh units); `--field medial --level R` extracts
M = R, where the local thickness (the medial radius) is R. The vertices are mapped back through the stored
normalisation. The output is written atomically (.ply, .obj, .off or .stl, by its suffix).
"""
from __future__ import annotations

import math
import sys
import time

from dmf.cli.options import MESH_RES_MAX, RES_MIN, check_resolution
from dmf.errors import DmfInputError

SUFFIXES = (".ply", ".obj", ".off", ".stl")
MARGIN = 0.05  # of the bounds' largest extent, on every side: the surface closes inside the grid
DEFAULT_SLAB = 32  # dmf.apps.surface.DEFAULT_SLAB


def register(sub) -> None:
    p = sub.add_parser("mesh", help="extract a trained model's surface (or an offset or medial level set) as a mesh",
                       description=__doc__)
    p.add_argument("model_dir", metavar="MODEL_DIR", help="a trained model directory (dmf train's --out)")
    p.add_argument("--res", type=int, default=256,
                   help=f"grid samples per axis, {RES_MIN} to {MESH_RES_MAX} (default 256; 512 for detail; a lower "
                        f"ceiling than an image's: marching cubes evaluates N³ points and holds the whole mesh)")
    p.add_argument("--out", required=True, help="output mesh (.ply, .obj, .off or .stl)")
    p.add_argument("--field", choices=("sdf", "medial"), default="sdf",
                   help="the field whose level set is extracted (default sdf: the learned surface)")
    p.add_argument("--level", type=float, default=None,
                   help="the level in mesh units (default 0 for sdf; required for medial: a radius > 0)")
    p.add_argument("--slab", type=int, default=None, help=f"grid cells per slab (memory; default {DEFAULT_SLAB})")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    # The library (JAX, scikit-image) is imported here, so that `dmf --help` and argument errors stay instant.
    from dmf.atomic import atomic_outputs, check_output_file

    check_output_file(args.out, "--out", SUFFIXES)
    check_resolution("--res", args.res, MESH_RES_MAX)
    if args.slab is not None and args.slab < 1:
        raise DmfInputError(f"--slab must be >= 1, got {args.slab}")
    if args.level is not None and not math.isfinite(args.level):
        raise DmfInputError(f"--level must be a finite number, got {args.level}")
    if args.field == "medial" and (args.level is None or not args.level > 0):
        raise DmfInputError("--field medial needs --level R with a radius R > 0 in mesh units")

    import jax
    import numpy as np
    import trimesh
    from tqdm import tqdm

    from dmf.apps.surface import LevelNotCrossed, extract_surface
    from dmf.chunking import map_chunked
    from dmf.model import model_io, network

    params, config = model_io.load_model(args.model_dir)
    recorded = model_io.ModelConfig.from_dict(config)
    norm = recorded.normalization
    if norm is None:
        raise DmfInputError(f"{args.model_dir}: config.json records no normalisation, so the mesh's units are unknown")
    dim = int(np.asarray(norm.center).size)
    if dim != 3:
        raise DmfInputError(f"{args.model_dir} is a {dim}D model: dmf mesh extracts surfaces of 3D models")
    bounds = ((-0.5,) * 3, (0.5,) * 3) if recorded.bounds is None else recorded.bounds
    lo, hi = (np.asarray(b, np.float64) for b in bounds)
    pad = MARGIN * float(np.max(hi - lo))
    lo, hi = lo - pad, hi + pad
    user_level = args.level if args.level is not None else 0.0
    level = float(norm.length_to_normalized(user_level))

    if args.field == "sdf":
        fn = jax.jit(lambda x: network.sdf(params, x))
    else:
        fn = jax.jit(lambda x: network.signed_medial(network.apply(params, x)))

    def values_at(points):
        return map_chunked(fn, points, 65536)

    slab = args.slab or DEFAULT_SLAB
    slabs = -(-(args.res - 1) // slab)
    t0 = time.perf_counter()

    def bar(starts):
        return tqdm(starts, total=slabs, desc=f"mesh {args.res}^3 {args.field}", unit="slab", file=sys.stderr,
                    leave=False, disable=args.quiet)
    try:
        vertices, faces = extract_surface(values_at, lo, hi, args.res, level, slab, progress=bar)
    except LevelNotCrossed as e:
        # The library's level is the normalised one it was given; the user gave --level in mesh units.
        raise DmfInputError(f"the {args.field} field is {e.side} --level {user_level:g} (mesh units) everywhere on "
                            f"the {args.res}^3 grid: no surface") from None
    surface = trimesh.Trimesh(norm.to_mesh(vertices), faces, process=False)
    with atomic_outputs([args.out]) as (tmp,):
        surface.export(tmp, file_type=args.out.rsplit(".", 1)[-1].lower())
    print(f"dmf: {args.out}: {len(surface.vertices)} vertices, {len(surface.faces)} faces, "
          f"{'watertight' if surface.is_watertight else 'not watertight (the level set meets the grid box)'}, "
          f"{args.field} = {user_level:g} at {args.res}^3 in "
          f"{time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0
