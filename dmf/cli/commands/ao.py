"""`dmf ao MODEL_DIR --mesh MESH --out DIR` and `dmf ao calibrate MODEL_DIR --mesh MESH`.

`dmf ao` renders medial-field ambient occlusion (MFAO), screen-space AO (SSAO, the baseline) and the
ray-traced reference (libigl embree on the exact mesh) side by side from two views: DIR/view0.exr and
DIR/view1.exr (channels mfao, ssao, reference, mask, ...), DIR/ao.png (the figure) and DIR/metrics.json
(MAE, SSIM and Pearson against the reference, and the view consistency between the two views).
MFAO uses the model's calibrated constants (MODEL_DIR/ao.json, which `dmf train` writes) when present,
else the defaults fitted across the shared meshes (dmf.apps.ambient_occlusion.DEFAULT_CONSTANTS); --constants
picks one explicitly: auto (calibrated if present, else default), default, calibrated, or release (the
release's a = 2.5, p = 0.3, ε = 0.01, which saturate at our normalisation; for comparison).

`dmf ao calibrate` fits a, p and ε against the reference at surface points of the training mesh and
stores them in MODEL_DIR/ao.json (again: `dmf train` has done it with fewer points and rays).
"""
from __future__ import annotations

import pathlib
import sys

import numpy as np

from dmf.cli.options import RES_MAX, RES_MIN, check_resolution
from dmf.errors import DmfInputError

# What `dmf ao` writes into --out DIR: the two views, the figure, the metrics.
RENDER_FILES = ("view0.exr", "view1.exr", "ao.png", "metrics.json")
# One unit system for the lengths of the EXRs and metrics.json (AO itself is unit-free).
UNITS = "mesh units: P, camera.eye and view_consistency.tolerance"


def _camera_in_mesh_units(cam, norm) -> dict:
    d = cam.as_dict()
    d["eye"] = norm.to_mesh(np.asarray(d["eye"], np.float64)).tolist()
    return d


def register(sub) -> None:
    p = sub.add_parser("ao", help="medial-field ambient occlusion vs SSAO vs ray-traced AO; 'ao calibrate' fits its constants",
                       description=__doc__)
    p.add_argument("target", nargs="+", metavar="[calibrate] MODEL_DIR",
                   help="MODEL_DIR to render, or 'calibrate MODEL_DIR' to fit and store the constants")
    p.add_argument("--mesh", required=True, help="the exact mesh (the training mesh for calibrate)")
    p.add_argument("--out", default=None, help="output directory (render)")
    p.add_argument("--res", type=int, default=160, help=f"image width and height, {RES_MIN} to {RES_MAX} (default 160)")
    p.add_argument("--view", type=float, nargs=2, default=[30.0, 20.0], metavar=("AZ", "EL"),
                   help="first orbit view in degrees (default 30 20); the second is 40° further in azimuth")
    p.add_argument("--samples", type=int, default=256, help="reference rays per point (default 256)")
    p.add_argument("--constants", choices=("auto", "default", "calibrated", "release"), default="auto",
                   help="MFAO constants: auto = MODEL_DIR/ao.json if present, else default (fitted across the "
                        "shared meshes); release = the release's (saturate at our scale). Default auto")
    p.add_argument("--exact-mfao", action="store_true", help="also MFAO from the mesh's exact medial field (slow)")
    p.add_argument("--points", type=int, default=4096, help="calibrate: surface points (default 4096)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run)


def run(args) -> int:
    # The library (JAX, libigl, embree) is imported in the two steps below, not at the top, so that
    # `dmf --help` and argument errors stay instant.
    if args.target[0] == "calibrate":
        if len(args.target) != 2:
            raise DmfInputError("usage: dmf ao calibrate MODEL_DIR --mesh MESH")
        return run_calibrate(args, args.target[1])
    if len(args.target) != 1:
        raise DmfInputError("usage: dmf ao MODEL_DIR --mesh MESH --out DIR (or: dmf ao calibrate MODEL_DIR --mesh MESH)")
    return run_render(args, args.target[0])


def _check(args):
    if args.samples < 1:
        raise DmfInputError(f"--samples must be positive, got {args.samples}")
    check_resolution("--res", args.res)


def run_calibrate(args, model_dir) -> int:
    from dmf.apps import ambient_occlusion as ao, ao_views
    from dmf.atomic import check_output_file

    _check(args)
    if args.points < 64:
        raise DmfInputError(f"--points must be at least 64, got {args.points}")
    field, params, exact, _ = ao_views.load_model_and_mesh(model_dir, args.mesh)
    # After loading, so that a missing model directory is reported as that; before the reference AO.
    check_output_file(pathlib.Path(model_dir) / ao.AO_FILE, "MODEL_DIR")
    medial_at, normal_at = ao_views.field_medial_numpy(field, params)
    print(f"dmf ao calibrate: reference AO at {args.points} surface points ({args.samples} rays each)", file=sys.stderr)
    constants, report = ao.calibrate_on_mesh(medial_at, normal_at, exact, args.points, args.samples, args.seed)
    report["mesh"] = str(pathlib.Path(args.mesh).resolve())
    path = ao.save_constants(model_dir, constants, report)
    rel, cal = report["release"], report["calibrated"]
    print(f"dmf ao calibrate: {path}: a={constants.a:.3f} p={constants.p:.3f} eps={constants.epsilon:g}; "
          f"Pearson {cal['pearson']:.3f} (release constants {rel['pearson']:.3f}, saturated "
          f"{100 * rel['saturated_fraction']:.0f}%)", file=sys.stderr)
    return 0


def _figure(path, views, metrics):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dmf.atomic import atomic_path

    names = [k for k in ("mfao", "mfao_exact", "ssao", "reference") if k in views[0]]
    fig, axes = plt.subplots(len(views), len(names), figsize=(3 * len(names), 3 * len(views)), squeeze=False)
    for i, v in enumerate(views):
        for j, k in enumerate(names):
            ax = axes[i, j]
            ax.imshow(np.where(v["mask"], v[k], 0.15), cmap="gray", vmin=0, vmax=1)  # dark background: AO is mostly near 1
            title = k
            m = metrics["views"][i].get(k)
            if m is not None and k != "reference":
                title += f"\nMAE {m['mae']:.3f} SSIM {m['ssim']:.2f} r {m['pearson']:.2f}"
            ax.set_title(title, fontsize=8)
            ax.axis("off")
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)


def run_render(args, model_dir) -> int:
    import jax
    from tqdm import tqdm

    from dmf import __version__
    from dmf.apps import ambient_occlusion as ao, ao_views
    from dmf.atomic import atomic_outputs, check_output_dir, check_output_file, save_json
    from dmf.render.camera import framing_distance, orbit
    from dmf.render.exr import write_exr

    _check(args)
    if not args.out:
        raise DmfInputError("--out DIR is required")
    out = check_output_dir(args.out, "--out")
    if out.is_dir():
        for name in RENDER_FILES:
            check_output_file(out / name, "--out")
    field, params, exact, norm = ao_views.load_model_and_mesh(model_dir, args.mesh)
    if args.constants == "release":
        constants, which = ao.RELEASE_CONSTANTS, "release"
    elif args.constants == "default":
        constants, which = ao.DEFAULT_CONSTANTS, "default"
    else:
        constants, which = ao.load_constants(model_dir)
        if args.constants == "calibrated" and which != "calibrated":
            raise DmfInputError(f"{model_dir} has no {ao.AO_FILE}; run 'dmf ao calibrate' first")
    lo, hi = exact.mesh.bounds
    centre, distance = framing_distance((lo, hi), 40.0)
    cameras = [orbit(args.view[0] + 40.0 * i, args.view[1], distance, target=tuple(centre.tolist()),
                     width=args.res, height=args.res) for i in range(2)]
    views = []
    for i, cam in enumerate(tqdm(cameras, desc="dmf ao views", file=sys.stderr, leave=False)):
        views.append(ao_views.ao_images(field, params, exact, cam, constants, jax.random.PRNGKey(args.seed + i),
                                        samples=args.samples, exact_mfao=args.exact_mfao))
    methods = [k for k in ("mfao", "mfao_exact", "ssao") if k in views[0]]
    metrics = {"views": [], "constants": {"which": which, **constants.as_dict()}}
    for v, cam in zip(views, cameras):
        row = {k: ao.image_metrics(v[k], v["reference"], v["mask"]) for k in methods}
        row["camera"] = _camera_in_mesh_units(cam, norm)
        metrics["views"].append(row)
    # Same surface points in both views: within half a pixel footprint at the framing distance, so that the
    # nearest-pixel lookup adds little spatial mismatch to the view dependence being measured.
    tol = 0.5 * 2.0 * distance * float(cameras[0].tan_half_fov) / args.res
    metrics["view_consistency"] = {}
    for k in methods + ["reference"]:
        pos_key = "reference_position" if k in ("reference", "mfao_exact") else "position"
        metrics["view_consistency"][k] = ao.view_consistency(
            views[0][k], views[0][pos_key], views[0]["mask"], views[1][k], views[1][pos_key], views[1]["mask"],
            cameras[1], tol)
    metrics["view_consistency"]["tolerance"] = float(norm.length_to_mesh(tol))
    metrics["mean"] = {k: {m: float(np.mean([r[k][m] for r in metrics["views"]])) for m in ("mae", "ssim", "pearson")}
                       for k in methods}
    metrics.update({"model": str(pathlib.Path(model_dir).resolve()), "mesh": str(pathlib.Path(args.mesh).resolve()),
                    "samples": int(args.samples), "resolution": int(args.res), "dmf_version": __version__,
                    "units": UNITS})
    out.mkdir(parents=True, exist_ok=True)
    # The four files replace their old versions together, so a failed last write leaves no mixed set.
    with atomic_outputs([out / name for name in RENDER_FILES]) as temps:
        for i, v in enumerate(views):
            ch = {k: np.asarray(v[k], np.float32) for k in methods + ["reference"]}
            ch["mask"] = v["mask"].astype(np.float32)
            ch["hit"] = v["hit"].astype(np.float32)
            for axis, name in enumerate("XYZ"):
                ch[f"P.{name}"] = np.where(v["hit"], norm.to_mesh(v["position"].reshape(-1, 3))[:, axis].reshape(v["hit"].shape), 0.0).astype(np.float32)
                ch[f"N.{name}"] = v["normal"][..., axis].astype(np.float32)
            write_exr(temps[i], ch, {"camera": metrics["views"][i]["camera"], "constants": metrics["constants"],
                                     "units": UNITS})
        _figure(temps[2], views, metrics)
        save_json(temps[3], metrics)
    m = metrics["mean"]
    print(f"dmf ao: {out}: MFAO ({which}) Pearson {m['mfao']['pearson']:.3f} MAE {m['mfao']['mae']:.3f}; "
          f"SSAO Pearson {m['ssao']['pearson']:.3f} MAE {m['ssao']['mae']:.3f}; view consistency MFAO "
          f"{metrics['view_consistency']['mfao']['mean_abs_difference']:.4f}, SSAO "
          f"{metrics['view_consistency']['ssao']['mean_abs_difference']:.4f}", file=sys.stderr)
    return 0
