"""The 2D medial fields: learned M and its medial axis against skimage's medial axis and the exact field.

    python -m experiments.medial_2d [--quick] [--scenes NAMES_OR_PNG_PATHS ...] [--out DIR] [--res N]

For each silhouette (default the six in ../shared/shapes2d: giraffe koch m maple octopus statue; any PNG path
also works, dark = inside): train the 2D preset (cached), evaluate the learned Φ and M on an N² grid over the
shape's box padded by 10%, and compare with the exact 2D medial field (`dmf.geometry.shape2d.Silhouette.medial_field`,
bisection along the spoke against the boundary polyline).

- M errors (normalised units, largest extent 1): mean |M − M*| inside where M* is finite; median outside
  where M* is finite and below the network's exterior cap.
- Learned medial axis: the medial centres x + sign(Φ)(M − |Φ|)·∇Φ/‖∇Φ‖ of the interior grid points. Against
  skimage.morphology.medial_axis (pixel skeleton): the mean distance from learned centres to the skeleton
  (precision) and from skeleton pixels to the nearest learned centre (coverage), in pixels of the PNG.
Outputs: medial_2d.png (one row per shape), DIR/renders/<shape>.exr (channels sdf, medial, medial_exact,
error, inside) and results.json/md. The paper shows these fields as figures only (no printed numbers).
"""
from __future__ import annotations

import sys
import time

import numpy as np
from scipy.spatial import cKDTree

from dmf.geometry import load_geometry
from dmf.model import evaluate
from dmf.render import exr
from experiments import common

NAME = "medial_2d"
SHAPES = ("giraffe", "koch", "m", "maple", "octopus", "statue")


def settings(args) -> dict:
    cfg = {"preset": "quick", "resolution": 48} if args.quick else {"preset": "default", "resolution": 160}
    if args.res is not None:
        if args.res < 8:
            raise common.DmfInputError("--res must be at least 8")
        cfg["resolution"] = int(args.res)
    return cfg


def run_scene(spec, args, cfg) -> tuple[dict, dict]:
    geometry = load_geometry(spec.path)
    if geometry.dim != 2:
        raise common.DmfInputError(f"{spec.path}: medial_2d needs a PNG silhouette")
    model = common.trained_model(geometry, spec.path, cfg["preset"], args.models, args.seed,
                                 overrides=common.quick_overrides(args), show_progress=not args.quiet)
    cap = float(np.asarray(model.params["constants"]["exterior_cap"]))
    lo, hi = geometry.bounds(0.0)
    margin = 0.1 * float(np.max(hi - lo))
    lo, hi = lo - margin, hi + margin
    n = cfg["resolution"]
    span = float(np.max(hi - lo))
    centre = (lo + hi) / 2
    # A square grid (row 0 at the top) so the images keep the shape's aspect.
    xs = np.linspace(centre[0] - span / 2, centre[0] + span / 2, n)
    ys = np.linspace(centre[1] + span / 2, centre[1] - span / 2, n)
    gx, gy = np.meshgrid(xs, ys)
    pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
    t0 = time.perf_counter()
    m_exact, inside = geometry.medial_field(pts, cap=np.inf)
    exact_s = time.perf_counter() - t0
    f = evaluate.field_values(model.params, pts)
    m = f["medial"].astype(np.float64)
    finite = np.isfinite(m_exact)
    inner = inside & finite
    outer = ~inside & finite & (m_exact < cap)
    err = np.abs(m - np.where(finite, m_exact, 0.0))
    # The learned medial axis: each interior point's medial centre (eq. 5).
    phi, grad = f["sdf"].astype(np.float64), f["grad_sdf"].astype(np.float64)
    unit = grad / np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-12)
    learned_in = inside & (phi < 0)
    centres = pts + (np.sign(phi) * (np.maximum(m, np.abs(phi)) - np.abs(phi)))[:, None] * unit
    centres = centres[learned_in]
    skel, skel_r = geometry.skeleton()
    px = geometry.pixel
    if len(centres) and len(skel):
        precision = float(cKDTree(skel).query(centres)[0].mean() / px)
        coverage = float(cKDTree(centres).query(skel)[0].mean() / px)
    else:
        precision = coverage = float("nan")
    row = {"medial_mae_inner": float(err[inner].mean()) if inner.any() else None,
           "medial_p95_inner": float(np.percentile(err[inner], 95)) if inner.any() else None,
           "medial_median_outer": float(np.median(err[outer])) if outer.any() else None,
           "sdf_mae": float(np.mean(np.abs(phi - geometry.signed_distance(pts)))),
           "axis_precision_px": precision, "axis_coverage_px": coverage,
           "counts": {"inner": int(inner.sum()), "outer_finite": int(outer.sum()),
                      "outer_unbounded": int((~inside & ~finite).sum()), "centres": int(len(centres)),
                      "skeleton_pixels": int(len(skel))},
           "pixel": px, "resolution": n, "exact_medial_s": round(exact_s, 2), "source": str(spec.path),
           "model": str(model.directory), "model_cached": model.cached, "train_s": model.train_seconds}
    images = {"sdf": phi.reshape(n, n), "medial": m.reshape(n, n),
              "medial_exact": np.where(finite, m_exact, np.nan).reshape(n, n),
              "error": np.where(finite & (m_exact < cap), err, np.nan).reshape(n, n),
              "inside": inside.reshape(n, n), "centres": centres, "skeleton": skel,
              "extent": (xs[0], xs[-1], ys[-1], ys[0]), "polylines": geometry.surface_polylines()}
    return row, images


def write_exr(name, images, out) -> None:
    ch = {k: np.nan_to_num(np.asarray(images[k], np.float32), nan=-1.0) for k in ("sdf", "medial", "medial_exact", "error")}
    ch["inside"] = images["inside"].astype(np.float32)
    exr.write_exr(out / "renders" / f"{name}.exr", ch, {"extent": [float(v) for v in images["extent"]],
                                                       "note": "medial_exact and error are -1 where M* is unbounded"})


def figure(all_images: dict, out) -> None:
    plt = common.pyplot()
    names = list(all_images)
    fig, axes = plt.subplots(len(names), 4, figsize=(13, 3.2 * len(names)), squeeze=False)
    for i, name in enumerate(names):
        im = all_images[name]
        ext = im["extent"]
        vmax = float(np.nanpercentile(im["medial_exact"][im["inside"]], 99)) if im["inside"].any() else 1.0
        for j, (key, title) in enumerate((("medial", "learned M"), ("medial_exact", "exact M*"),
                                          ("error", "|M − M*|"))):
            data = np.where(im["inside"], im[key], np.nan) if key != "error" else im[key]
            h = axes[i, j].imshow(data, extent=ext, cmap="viridis" if key != "error" else "magma",
                                  vmin=0, vmax=vmax if key != "error" else max(vmax / 4, 1e-3))
            axes[i, j].set_title(f"{name}: {title}" + (" (inside)" if key != "error" else ""), fontsize=8)
            fig.colorbar(h, ax=axes[i, j], fraction=0.04)
        ax = axes[i, 3]
        for poly in im["polylines"]:
            ax.plot(poly[:, 0], poly[:, 1], "k-", lw=0.6)
        ax.scatter(im["skeleton"][:, 0], im["skeleton"][:, 1], s=0.3, c="tab:blue", label="skimage medial axis")
        ax.scatter(im["centres"][:, 0], im["centres"][:, 1], s=0.6, c="tab:red", alpha=0.5, label="learned centres")
        ax.set_xlim(ext[0], ext[1])
        ax.set_ylim(ext[2], ext[3])
        ax.set_aspect("equal")
        ax.legend(fontsize=6, markerscale=8, loc="lower right")
        ax.set_title(f"{name}: medial axis", fontsize=8)
        for a in axes[i]:
            a.set_xticks([])
            a.set_yticks([])
    fig.tight_layout()
    common.save_figure(fig, out / "medial_2d.png")


def markdown(results, cfg) -> str:
    rows = []
    for name, r in results["scenes"].items():
        rows.append([name, common.fmt(r["medial_mae_inner"], 4), common.fmt(r["medial_p95_inner"], 4),
                     common.fmt(r["medial_median_outer"], 4), common.fmt(r["sdf_mae"], 4),
                     common.fmt(r["axis_precision_px"], 1), common.fmt(r["axis_coverage_px"], 1)])
    return (common.md_table(["shape", "M MAE inside", "M p95 inside", "M median outside", "Φ MAE",
                             "axis → skeleton (px)", "skeleton → axis (px)"], rows)
            + f"\n{cfg['preset']} preset, {cfg['resolution']}² grid over the 10%-padded box; errors in normalised "
              "units (largest extent 1). The paper shows the 2D fields as figures and prints no error to compare.\n")


def builtin_scenes(args):
    """Quick mode's stand-in when ../shared is absent: a disk silhouette."""

    def scenes():
        common.say("no shared silhouette available; using a built-in disk")
        return [common.SceneSpec("disk", common.builtin_disk(args.models / "builtin"))]

    return scenes


def run(args) -> int:
    t0 = time.perf_counter()
    cfg = settings(args)
    known = {s: f"{s}.png" for s in SHAPES}
    default = ["m"] if args.quick else list(SHAPES)
    specs = common.resolve_scenes(args.scenes, known, default, base=common.SHAPES2D, suffixes=(".png",),
                                  fallback=builtin_scenes(args) if args.quick and args.scenes is None else None)
    results, images = {"scenes": {}, "settings": cfg}, {}
    for spec in specs:
        common.say(f"{NAME}: {spec.name} ({spec.path})")
        row, im = run_scene(spec, args, cfg)
        results["scenes"][spec.name] = row
        images[spec.name] = im
        write_exr(spec.name, im, args.out)
        common.say(f"{NAME}: {spec.name}: M MAE inside {common.fmt(row['medial_mae_inner'], 4)}, median outside "
                   f"{common.fmt(row['medial_median_outer'], 4)}, axis {common.fmt(row['axis_precision_px'], 1)} px")
    figure(images, args.out)
    common.write_results(args.out, NAME, args, results, markdown(results, cfg), time.perf_counter() - t0)
    common.say(f"{NAME}: wrote {args.out}/results.json, results.md, medial_2d.png and renders/")
    return 0


def parser():
    p = common.experiment_parser(NAME, __doc__)
    p.add_argument("--res", type=int, default=None, help="grid resolution (default 160; quick 48)")
    p.add_argument("--quiet", action="store_true", help="no training progress bar")
    return p


if __name__ == "__main__":
    sys.exit(common.main(NAME, parser(), run))
