"""The MFAO figure: medial-field ambient occlusion beside SSAO and ray-traced AO, with metrics and view consistency.

    python -m experiments.mfao [--quick] [--scenes NAMES_OR_MESH_PATHS ...] [--out DIR] [--views N]
                               [--all-constants]

For each mesh (default bunny, armadillo, horse at 20k faces): train the preset (cached), fit MFAO's a, p, ε
against embree AO at surface points of the mesh (`dmf.apps.ambient_occlusion.calibrate`), then render two orbit
views 40° apart (`dmf.apps.ao_views.ao_images`): MFAO with the calibrated and with the release's constants
(a = 2.5, p = 0.3, ε = 0.01), SSAO from the depth buffer, and the ray-traced reference (libigl embree on the
exact mesh). Metrics against the reference over pixels where both surfaces are hit: MAE, SSIM, Pearson.
View consistency: |ΔAO| at the same surface points seen from both views (MFAO is view-independent by
construction; SSAO is not). The paper compares these visually; it prints no numbers to put beside ours.

--all-constants (the measurement of benchmarks.mfao_quality, which issue 23 folded in here): also MFAO of the
learned field with `DEFAULT_CONSTANTS` (what a model without ao.json uses), and MFAO of the mesh's exact
medial field at the reference hits with the release's, the default and its own calibrated constants (fitted
at the same surface points). That separates the learned field's error from the constants': the exact field
with the release's constants saturates at dmf's scale (docs/findings.md F10). --views N renders N views 40°
apart (default 2) for the means; view consistency is always between the first two.
"""
from __future__ import annotations

import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from dmf.apps import ambient_occlusion as ao
from dmf.apps.ao_views import ao_images, field_medial_numpy
from dmf.fields import field_from_network
from dmf.geometry import MeshGeometry
from dmf.render.exr import write_exr
from dmf.render.views import framed_views
from experiments import common

NAME = "mfao"
MESHES = {"bunny": "bunny_20k.ply", "armadillo": "armadillo_20k.ply", "horse": "horse_20k.ply",
          "lucy": "lucy_20k.ply", "spot": "spot.ply"}
QUICK_MESHES = {"bunny": "bunny_2k.ply", "armadillo": "armadillo_2k.ply", "spot": "spot_2k.ply"}
METHODS = ("mfao", "mfao_release", "ssao")
# --all-constants: the learned field with DEFAULT_CONSTANTS, and the exact medial field with each constant set.
ALL_CONSTANTS = ("mfao_default", "mfao_exact_release", "mfao_exact_default", "mfao_exact_calibrated")
MAX_VIEWS = 9  # framed_views(…, 9, …): 40° apart in azimuth


def settings(quick: bool) -> dict:
    if quick:
        return {"preset": "quick", "resolution": 32, "samples": 32, "calibration_points": 256}
    return {"preset": "default", "resolution": 160, "samples": 256, "calibration_points": 4096}


def _nanmean(values) -> float:
    v = np.asarray(values, np.float64)
    return float(np.mean(v[np.isfinite(v)])) if np.isfinite(v).any() else float("nan")


def _exact_mfao(exact, v, sets: dict) -> dict:
    """{name: MFAO image} of the exact medial field at the mesh hits (`reference_position`) for each constant
    set, one medial query per ε; 0 off the mesh."""
    hit = v["mesh_hit"].reshape(-1)
    rp = v["reference_position"].reshape(-1, 3)[hit]
    _, _, face = exact.unsigned_distance(rp)
    n_face = exact.face_normals[face]
    images = {}
    for name, c in sets.items():
        m, _, _ = exact.medial_field(np.ascontiguousarray(rp + c.epsilon * n_face, np.float64))
        img = np.zeros(hit.size)
        # An unbounded exterior M is MFAO 1 (nothing occludes); a large finite stand-in keeps float32 finite.
        img[hit] = np.asarray(ao.mfao(jnp.asarray(np.minimum(m, 1e6), jnp.float32), c.a, c.p, c.bias, c.floor))
        images[name] = img.reshape(v["mesh_hit"].shape)
    return images


def run_scene(spec, args, cfg) -> tuple[dict, list]:
    geometry = MeshGeometry(spec.path)
    exact = geometry.exact
    methods = METHODS + (ALL_CONSTANTS if args.all_constants else ())
    model = common.trained_model(geometry, spec.path, cfg["preset"], args.models, args.seed,
                                 overrides=common.quick_overrides(args), show_progress=not args.quiet)
    field, params = field_from_network(), model.params
    medial_at, normal_at = field_medial_numpy(field, params)
    common.say(f"{NAME}: {spec.name}: calibrating on {cfg['calibration_points']} surface points")
    points, faces = ao.calibration_points(exact, cfg["calibration_points"], args.seed)
    reference = ao.reference_ao(exact, points, faces, cfg["samples"])
    constants, report = ao.calibrate(medial_at, points, normal_at(points), reference)
    exact_sets = {}
    if args.all_constants:
        exact_constants, exact_report = ao.calibrate(
            lambda x: exact.medial_field(np.ascontiguousarray(x, np.float64))[0], points,
            exact.face_normals[faces], reference)
        exact_sets = {"mfao_exact_release": ao.RELEASE_CONSTANTS, "mfao_exact_default": ao.DEFAULT_CONSTANTS,
                      "mfao_exact_calibrated": exact_constants}
    cams, _, distance = framed_views((geometry.lo, geometry.hi), MAX_VIEWS, cfg["resolution"])
    cameras = cams[:args.views]
    learned_sets = {"mfao_release": ao.RELEASE_CONSTANTS}
    if args.all_constants:
        learned_sets["mfao_default"] = ao.DEFAULT_CONSTANTS
    views = []
    for i, cam in enumerate(common.progress(cameras, f"{spec.name} views")):
        v = ao_images(field, params, exact, cam, constants, jax.random.PRNGKey(args.seed + i),
                      samples=cfg["samples"])
        for name, c in learned_sets.items():
            v[name] = np.where(v["hit"], np.asarray(jax.jit(
                lambda p, n, c=c: ao.mfao_at(field, params, p, n, constants=c))(
                    v["position"].reshape(-1, 3).astype(np.float32),
                    v["normal"].reshape(-1, 3).astype(np.float32))).reshape(v["hit"].shape), 0.0)
        v.update(_exact_mfao(exact, v, exact_sets))
        views.append(v)
        ch = {k: np.asarray(v[k], np.float32) for k in methods + ("reference",)}
        ch["mask"] = v["mask"].astype(np.float32)
        ch["hit"] = v["hit"].astype(np.float32)
        for axis, name in enumerate("XYZ"):
            ch[f"P.{name}"] = np.where(v["hit"], v["position"][..., axis], 0.0).astype(np.float32)
            ch[f"N.{name}"] = v["normal"][..., axis].astype(np.float32)
        write_exr(args.out / "renders" / f"{spec.name}_view{i}.exr", ch,
                  {"camera": cam.as_dict(), "constants": constants.as_dict(), "units": "normalised"})
    per_view = [{k: ao.image_metrics(v[k], v["reference"], v["mask"]) for k in methods} for v in views]
    tol = 2.0 * distance * float(cameras[0].tan_half_fov) / cfg["resolution"]
    consistency = {}
    for k in methods + ("reference",):
        # The exact field's images lie on the mesh's hits, the learned field's on its own surface.
        on_mesh = k == "reference" or k.startswith("mfao_exact")
        pos_key, hit_key = ("reference_position", "mask") if on_mesh else ("position", "mask")
        consistency[k] = ao.view_consistency(views[0][k], views[0][pos_key], views[0][hit_key], views[1][k],
                                             views[1][pos_key], views[1][hit_key], cameras[1], tol)
    mean = {k: {m: _nanmean([r[k][m] for r in per_view]) for m in ("mae", "ssim", "pearson", "saturated_fraction")}
            for k in methods}
    row = {"metrics": mean, "views": per_view, "view_consistency": consistency, "tolerance": tol,
           "constants": {"calibrated": constants.as_dict(), "release": ao.RELEASE_CONSTANTS.as_dict()},
           "calibration": {"calibrated": report["calibrated"], "release": report["release"],
                           "spearman_raw_m": report["spearman_raw_m"]},
           "mesh": str(spec.path), "model": str(model.directory), "model_cached": model.cached,
           "train_s": model.train_seconds}
    if args.all_constants:
        row["constants"].update(default=ao.DEFAULT_CONSTANTS.as_dict(), exact_calibrated=exact_constants.as_dict())
        row["calibration"]["default"] = report["default"]
        row["calibration"]["exact"] = {k: exact_report[k] for k in ("calibrated", "release", "default")}
    return row, views


def figure(name, views, row, out) -> None:
    plt = common.pyplot()
    cols = ("mfao", "mfao_release", "ssao", "reference")
    titles = {"mfao": "MFAO (calibrated)", "mfao_release": "MFAO (release constants)", "ssao": "SSAO",
              "reference": "ray-traced (embree)"}
    fig, axes = plt.subplots(len(views), len(cols), figsize=(3 * len(cols), 3.1 * len(views)), squeeze=False)
    for i, v in enumerate(views):
        for j, k in enumerate(cols):
            ax = axes[i, j]
            ax.imshow(np.where(v["mask"], v[k], 1.0), cmap="gray", vmin=0, vmax=1)
            t = f"{titles[k]}, view {i}"
            if k != "reference":
                m = row["views"][i][k]
                t += f"\nMAE {m['mae']:.3f} SSIM {m['ssim']:.2f} r {m['pearson']:.2f}"
            ax.set_title(t, fontsize=8)
            ax.axis("off")
    fig.tight_layout()
    common.save_figure(fig, out / f"mfao_{name}.png")


def consistency_figure(results, out) -> None:
    plt = common.pyplot()
    names = list(results["scenes"])
    keys = list(results["scenes"][names[0]]["view_consistency"])
    width = 0.8 / len(keys)
    fig, ax = plt.subplots(figsize=(1.8 + 0.4 * len(keys) * len(names), 3.5))
    x = np.arange(len(names))
    for k, key in enumerate(keys):
        vals = [results["scenes"][n]["view_consistency"][key]["mean_abs_difference"] for n in names]
        ax.bar(x + (k - (len(keys) - 1) / 2) * width, vals, 0.95 * width, label=key)
    ax.set_xticks(x, names)
    ax.set_ylabel("mean |ΔAO| between views 40° apart")
    ax.set_title("view consistency (same surface points)", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    common.save_figure(fig, out / "view_consistency.png")


def _constants_text(c: dict) -> str:
    return f"a = {c['a']:.3f}, p = {c['p']:.3f}, ε = {c['epsilon']:g}"


def markdown(results, cfg, views: int) -> str:
    rows = []
    for name, r in results["scenes"].items():
        for k, m in r["metrics"].items():
            c = r["view_consistency"][k]
            rows.append([name, k, f"{m['mae']:.3f}", f"{m['ssim']:.3f}", f"{m['pearson']:.3f}",
                         f"{100 * m['saturated_fraction']:.0f}%", f"{c['mean_abs_difference']:.4f}",
                         f"{c['p95_abs_difference']:.4f}"])
        c = r["view_consistency"]["reference"]
        rows.append([name, "reference", "–", "–", "–", "–", f"{c['mean_abs_difference']:.4f}",
                     f"{c['p95_abs_difference']:.4f}"])
    cal = [f"{n}: {_constants_text(r['constants']['calibrated'])}" for n, r in results["scenes"].items()]
    text = (common.md_table(["scene", "AO", "MAE", "SSIM", "Pearson", "saturated", "view |ΔAO| mean", "p95"], rows)
            + f"\nAgainst embree AO ({cfg['samples']} rays per pixel) at {cfg['resolution']}², mean over {views} "
              "views; view consistency at the same surface points in the first two views, 40° apart (the "
              "reference's own value is its Monte Carlo noise). Calibrated constants: " + "; ".join(cal) + ". The "
              "paper shows MFAO beside SSAO visually and prints no metric.\n")
    for n, r in results["scenes"].items():
        if "exact" not in r["calibration"]:
            continue
        learned, exact = r["calibration"], r["calibration"]["exact"]
        text += (f"\n{n}, Pearson at the calibration points (release / default / calibrated constants): learned M "
                 + " / ".join(f"{learned[k]['pearson']:.3f}" for k in ("release", "default", "calibrated"))
                 + "; exact M " + " / ".join(f"{exact[k]['pearson']:.3f}" for k in ("release", "default", "calibrated"))
                 + f" (release {100 * exact['release']['saturated_fraction']:.0f}% saturated; exact calibrated "
                   f"{_constants_text(r['constants']['exact_calibrated'])}).\n")
    return text


def run(args) -> int:
    t0 = time.perf_counter()
    cfg = settings(args.quick)
    if not 2 <= args.views <= MAX_VIEWS:
        raise common.DmfInputError(f"--views must be 2 to {MAX_VIEWS}, got {args.views}")
    known = {**MESHES, **(QUICK_MESHES if args.quick else {})}
    default = ["bunny"] if args.quick else ["bunny", "armadillo", "horse"]
    specs = common.resolve_scenes(args.scenes, known, default, builtin_dir=args.models / "builtin",
                                  quick_fallback=["torus"] if args.quick else [])
    results = {"scenes": {}, "settings": cfg}
    for spec in specs:
        common.say(f"{NAME}: {spec.name} ({spec.path})")
        row, views = run_scene(spec, args, cfg)
        results["scenes"][spec.name] = row
        figure(spec.name, views, row, args.out)
        m = row["metrics"]
        common.say(f"{NAME}: {spec.name}: Pearson MFAO {m['mfao']['pearson']:.3f} (release {m['mfao_release']['pearson']:.3f}), "
                   f"SSAO {m['ssao']['pearson']:.3f}; view |ΔAO| MFAO "
                   f"{row['view_consistency']['mfao']['mean_abs_difference']:.4f}, SSAO "
                   f"{row['view_consistency']['ssao']['mean_abs_difference']:.4f}")
    consistency_figure(results, args.out)
    common.write_results(args.out, NAME, args, results, markdown(results, cfg, args.views), time.perf_counter() - t0)
    common.say(f"{NAME}: wrote {args.out}/results.json, results.md and the figures")
    return 0


def parser():
    p = common.experiment_parser(NAME, __doc__)
    p.add_argument("--quiet", action="store_true", help="no training progress bar")
    p.add_argument("--views", type=int, default=2, help=f"views 40° apart for the means (2 to {MAX_VIEWS}; default 2)")
    p.add_argument("--all-constants", action="store_true",
                   help="also the default constants, and the exact medial field with each constant set")
    return p


if __name__ == "__main__":
    sys.exit(common.main(NAME, parser(), run))
