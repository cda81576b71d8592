"""`dmf proxies MODEL_DIR --spheres K --out P.{json,xml,urdf,ply} [--mesh MESH] [--points N] [--seed S]
[--selection furthest|random] [--inside exact|learned|none] [--density RHO]`

Collision proxies by furthest sphere sampling (paper eq. 12): N points drawn inside the learned solid by
the emcee interior sampler, each mapped to its medial sphere (centre proj_M(x), radius M(x)) by the model,
then K spheres picked greedily by normalised separation. So that the proxies lie inside the shape, each
candidate is shrunk to r ≤ −Φ(c) before the selection: with the exact Φ of --mesh (default when given) or
the learned Φ. The picked spheres are then fitted (--fit-iterations LBFGS iterations) so that their union's
Φ matches the mesh's (with --mesh) or the learned Φ at uniform points of the box and the interior samples:
far more accurate, though a fitted sphere may reach slightly out of the solid (--fit-iterations 0 keeps
them inside the --inside field). With --mesh, the % MAE (mean |Φ_proxy − Φ_exact| over uniform points of the padded box, in %
of its diagonal) and the volume IoU are added.

--out names the format by its suffix, always in the mesh's units:
  .json  {"spheres": [[x, y, (z,) r], ...]} plus the metadata and the errors (2D or 3D);
  .xml   MJCF for MuJoCo: one body with a free joint, a sphere geom per proxy and the explicit inertial
         (mass, centre of mass, principal inertia) of the union of the spheres at --density, so that
         overlaps are not counted twice;
  .urdf  one link with a collision sphere per proxy and the same inertial;
  .ply   the spheres as one triangle mesh (an icosphere each), for viewing.
The .xml, .urdf and .ply are 3D only and carry the metadata in a comment.
"""
from __future__ import annotations

import math
import pathlib
import sys

import numpy as np

from dmf.errors import DmfInputError

SEPARATION_EPSILON = 0.3  # dmf.apps.proxies.SEPARATION_EPSILON
SEPARATIONS = ("points", "centers")  # dmf.apps.proxies.SEPARATIONS
SEPARATION = "points"  # dmf.apps.proxies.SEPARATION
DENSITY = 1000.0  # dmf.apps.proxy_export.DENSITY
FIT_ITERATIONS = 200  # dmf.apps.proxies.FIT_ITERATIONS
FIT_ITERATIONS_MAX = 100_000  # a thousand times the default; LBFGS has long converged by then


def register(sub) -> None:
    p = sub.add_parser("proxies", help="sphere collision proxies of a trained medial field (furthest sphere sampling)",
                       description=__doc__)
    p.add_argument("model", metavar="MODEL_DIR", help="trained model directory (dmf train)")
    p.add_argument("--spheres", type=int, required=True, metavar="K", help="number of spheres")
    p.add_argument("--out", required=True,
                   help="output file, its suffix the format: .json (spheres and metadata, 2D or 3D), .xml (MJCF), "
                        ".urdf or .ply (a mesh for viewing)")
    p.add_argument("--mesh", default=None, help="the exact shape (mesh, or PNG for 2D): inside constraint and error")
    p.add_argument("--points", type=int, default=8192, metavar="N", help="interior sample points (default 8192)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--selection", choices=("furthest", "random"), default="furthest")
    p.add_argument("--inside", choices=("exact", "learned", "none"), default=None,
                   help="shrink spheres to lie inside the exact (needs --mesh) or learned Φ (default: exact "
                        "with --mesh, else learned)")
    p.add_argument("--epsilon", type=float, default=None,
                   help=f"ε of eq. 12 in normalised units (default {SEPARATION_EPSILON:g})")
    p.add_argument("--separation", choices=SEPARATIONS, default=SEPARATION,
                   help="eq. 12's distance: between the sample points (default; best on meshes) or the sphere "
                        "centres (better where all spheres share one radius, e.g. a capsule)")
    p.add_argument("--eval-points", type=int, default=200_000, help="uniform points for the error (default 200k)")
    p.add_argument("--fit-iterations", type=int, default=FIT_ITERATIONS, metavar="N",
                   help=f"LBFGS iterations fitting the picked spheres' union to Φ, the mesh's with --mesh, else the "
                        f"learned one (default {FIT_ITERATIONS}; 0 keeps the spheres as eq. 12 picked them, inside "
                        f"the --inside field)")
    p.add_argument("--density", type=float, default=DENSITY, metavar="RHO",
                   help=f"mass per unit volume, in the mesh's units, of the .xml/.urdf inertial (default {DENSITY:g})")
    p.set_defaults(func=run)


def run(args) -> int:
    # The library (JAX, libigl) is imported here, not at the top, so that `dmf --help` and argument errors stay instant.
    import jax.numpy as jnp  # noqa: F401  (imports jax before the first field call)

    from dmf import __version__
    from dmf.apps import proxies, proxy_export
    from dmf.atomic import check_output_file
    from dmf.geometry import load_geometry
    from dmf.model.model_io import ModelConfig, load_model, load_normalization

    check_output_file(args.out, "--out", proxy_export.FORMATS)
    if args.spheres < 1:
        raise DmfInputError(f"--spheres must be at least 1, got {args.spheres}")
    if args.points < max(2 * args.spheres, 128):
        raise DmfInputError(f"--points must be at least max(2·K, 128) = {max(2 * args.spheres, 128)}, got {args.points}")
    if args.epsilon is not None and not (math.isfinite(args.epsilon) and args.epsilon >= 0):
        raise DmfInputError(f"--epsilon must be finite and non-negative, got {args.epsilon}")
    if not 0 <= args.fit_iterations <= FIT_ITERATIONS_MAX:  # jit takes the count as an int32
        raise DmfInputError(f"--fit-iterations must be in [0, {FIT_ITERATIONS_MAX}], got {args.fit_iterations}")
    if not (math.isfinite(args.density) and args.density > 0):
        raise DmfInputError(f"--density must be positive and finite, got {args.density}")
    if args.eval_points < 1000:
        raise DmfInputError(f"--eval-points must be at least 1000, got {args.eval_points}")
    inside = args.inside or ("exact" if args.mesh else "learned")
    if inside == "exact" and not args.mesh:
        raise DmfInputError("--inside exact needs --mesh")

    params, config = load_model(args.model)
    norm = load_normalization(config)
    dim = ModelConfig.from_dict(config).dim
    proxy_export.check_proxy_output(args.out, dim)  # before the sampling: a 2D model has no .xml/.urdf/.ply
    shape = None
    if args.mesh:
        # Checked on the name, before loading: a silhouette for a 3D model (or a mesh for a 2D one) is a mix-up.
        if (pathlib.Path(args.mesh).suffix.lower() == ".png") != (dim == 2):
            wanted = "a PNG silhouette" if dim == 2 else "a triangle mesh (.obj .ply .stl .off), not a PNG,"
            raise DmfInputError(f"a {dim}D model needs {wanted} for --mesh, got {args.mesh}")
        shape = load_geometry(args.mesh, normalization=norm)
        shape_lo, shape_hi = shape.bounds(0.0)
    sdf_fn, net_field = proxies.network_functions(params)
    if shape is not None:
        lo, hi = proxies.padded_box(shape_lo, shape_hi)
    else:
        lo, hi = proxies.sampling_box(ModelConfig.from_dict(config), dim)

    print(f"dmf proxies: sampling {args.points} interior points (emcee)", file=sys.stderr)
    points = proxies.interior_points(sdf_fn, args.points, lo, hi, args.seed)
    centers, radii = proxies.learned_candidates(net_field, params, points.astype(np.float32))
    inside_fn = {"exact": shape.signed_distance if shape else None, "learned": sdf_fn, "none": None}[inside]
    epsilon = proxies.SEPARATION_EPSILON if args.epsilon is None else float(args.epsilon)
    spheres = proxies.select_proxies(points, centers, radii, args.spheres, args.selection, args.seed, inside_fn,
                                     epsilon=epsilon, separation=args.separation)
    fit_target = "mesh" if shape is not None else "learned"
    if args.fit_iterations:
        print(f"dmf proxies: fitting {args.spheres} spheres to the {fit_target} Φ ({args.fit_iterations} LBFGS "
              f"iterations)", file=sys.stderr)
        x_fit = proxies.fit_points(*((shape_lo, shape_hi) if shape is not None else (lo, hi)), points, args.seed)
        target = (shape.signed_distance if shape is not None else sdf_fn)(x_fit)
        spheres = proxies.fit_proxies(spheres, x_fit, target, args.fit_iterations)
        if len(spheres.radii) < args.spheres:
            print(f"dmf proxies: the fit shrank {args.spheres - len(spheres.radii)} of the {args.spheres} spheres to "
                  f"nothing; {len(spheres.radii)} are written", file=sys.stderr)

    result = {
        "model": str(pathlib.Path(args.model).resolve()),
        "K": int(len(spheres.radii)), "K_asked": int(args.spheres), "N": int(args.points), "seed": int(args.seed),
        "dim": dim,
        "floats": spheres.floats, "selection": args.selection, "epsilon": epsilon,
        "separation": args.separation,
        "fit": {"iterations": int(args.fit_iterations), "target": fit_target if args.fit_iterations else None},
        "inside": {"exact": "r <= -Phi_exact(c) (mesh)", "learned": "r <= -Phi_learned(c)", "none": "not enforced"}[inside]
        + (" before the fit" if args.fit_iterations else ""),
        "units": "mesh", "dmf_version": __version__,
    }
    if shape is not None:
        q, diag = proxies.evaluation_points(shape_lo, shape_hi, args.eval_points, args.seed + 1)
        phi_exact = shape.signed_distance(q)
        error = proxies.proxy_error(proxies.union_of_spheres_sdf(spheres.centers, spheres.radii, q), phi_exact, diag)
        error.update({"mesh": str(args.mesh), "eval_points": int(args.eval_points), "box_pad": proxies.BOX_PAD,
                      "max_inside_violation_mesh_units":
                          float(norm.length_to_mesh(max(0.0, float(np.max(spheres.radii + shape.signed_distance(spheres.centers))))))})
        result["error"] = error
    proxy_export.write_proxies(args.out, norm.to_mesh(spheres.centers), norm.length_to_mesh(spheres.radii), result,
                               density=args.density)
    msg = f"dmf proxies: {args.out}: {len(spheres.radii)} spheres"
    if shape is not None:
        msg += f", MAE {result['error']['mae_percent']:.3f}% of the diagonal, IoU {result['error']['iou']:.3f}"
    print(msg, file=sys.stderr)
    return 0
