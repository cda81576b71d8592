"""Benchmark of medial-field ambient occlusion (issue 5): MFAO from a learned field and from the exact
medial field, with the release's constants, the defaults (DEFAULT_CONSTANTS, what an uncalibrated model
uses) and calibrated ones, and SSAO, against ray-traced AO (libigl embree on the exact mesh).

    python -m benchmarks.mfao_quality --model DIR --mesh MESH [--res 128] [--out out/mfao_quality]

Calibration (a, p, ε fitted at random surface points of the mesh) is done here for both fields, without
writing to the model directory; the images are then scored on rendered views: Pearson, MAE and SSIM
over the pixels both the field and the mesh hit, plus the saturated fraction and the view consistency
between the first two views. Writes results.json and prints a markdown table.
"""
from __future__ import annotations

import argparse
import pathlib
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from dmf.apps import ambient_occlusion as ao
from dmf.apps.ao_views import ao_images, field_medial_numpy, load_model_and_mesh
from dmf.atomic import save_json
from dmf.render.camera import framing_distance, orbit


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True)
    ap.add_argument("--mesh", required=True)
    ap.add_argument("--res", type=int, default=128)
    ap.add_argument("--azimuths", type=float, nargs="+", default=[30.0, 70.0, 150.0, 250.0])
    ap.add_argument("--elevation", type=float, default=20.0)
    ap.add_argument("--samples", type=int, default=256)
    ap.add_argument("--calibration-points", type=int, default=4096)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="out/mfao_quality")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()

    field, params, exact, _ = load_model_and_mesh(args.model, args.mesh)
    medial_at, normal_at = field_medial_numpy(field, params)
    exact_medial_at = lambda x: exact.medial_field(np.ascontiguousarray(x, np.float64))[0]  # noqa: E731

    print("calibration: reference AO at surface points", flush=True)
    pts, faces = ao.calibration_points(exact, args.calibration_points, args.seed)
    ref = ao.reference_ao(exact, pts, faces, args.samples)
    learned_c, learned_report = ao.calibrate(medial_at, pts, normal_at(pts), ref)
    print(f"  learned: {learned_c}  pearson {learned_report['calibrated']['pearson']:.3f} "
          f"(release {learned_report['release']['pearson']:.3f})", flush=True)
    exact_c, exact_report = ao.calibrate(exact_medial_at, pts, exact.face_normals[faces], ref)
    print(f"  exact:   {exact_c}  pearson {exact_report['calibrated']['pearson']:.3f} "
          f"(release {exact_report['release']['pearson']:.3f})", flush=True)

    lo, hi = exact.mesh.bounds
    centre, distance = framing_distance((lo, hi), 40.0)
    rows, views = [], []
    for i, az in enumerate(args.azimuths):
        cam = orbit(az, args.elevation, distance, target=tuple(centre.tolist()), width=args.res, height=args.res)
        v = ao_images(field, params, exact, cam, learned_c, jax.random.PRNGKey(args.seed + i),
                      samples=args.samples, exact_mfao=False)
        mask, hit, mesh_hit = v["mask"], v["hit"], v["mesh_hit"]
        pos, nrm = v["position"].reshape(-1, 3), v["normal"].reshape(-1, 3)
        images = {"ssao": v["ssao"], "mfao_learned_calibrated": v["mfao"]}
        for name, c in (("mfao_learned_release", ao.RELEASE_CONSTANTS), ("mfao_learned_default", ao.DEFAULT_CONSTANTS)):
            img = np.asarray(ao.mfao_at(field, params, jnp.asarray(pos, jnp.float32), jnp.asarray(nrm, jnp.float32),
                                        constants=c)).reshape(hit.shape)
            images[name] = np.where(hit, img, 0.0)
        # Exact medial field at the mesh hits, each constant set (one medial query per ε).
        rp = v["reference_position"].reshape(-1, 3)[mesh_hit.reshape(-1)]
        _, _, face = exact.unsigned_distance(rp)
        n_face = exact.face_normals[face]
        for name, c in (("mfao_exact_release", ao.RELEASE_CONSTANTS), ("mfao_exact_default", ao.DEFAULT_CONSTANTS),
                        ("mfao_exact_calibrated", exact_c)):
            m = exact_medial_at(rp + c.epsilon * n_face)
            img = np.zeros(hit.size)
            img[mesh_hit.reshape(-1)] = np.asarray(ao.mfao(jnp.asarray(np.minimum(m, 1e6), jnp.float32), c.a, c.p,
                                                           c.bias, c.floor))
            images[name] = img.reshape(hit.shape)
        row = {"azimuth": az, **{k: ao.image_metrics(img, v["reference"], mask) for k, img in images.items()}}
        rows.append(row)
        views.append((cam, v, images))
        print(f"  view {az:5.1f}: " + ", ".join(f"{k} r={row[k]['pearson']:.3f}" for k in images), flush=True)

    consistency = {}
    (c0, v0, im0), (c1, v1, im1) = views[0], views[1]
    tol = 0.5 * 2.0 * distance * float(c0.tan_half_fov) / args.res  # half a pixel footprint
    for k in im0:
        exact_surface = k.startswith("mfao_exact")
        pk = "reference_position" if exact_surface else "position"
        consistency[k] = ao.view_consistency(im0[k], v0[pk], v0["mask"], im1[k], v1[pk], v1["mask"], c1, tol)
    consistency["reference"] = ao.view_consistency(v0["reference"], v0["reference_position"], v0["mask"],
                                                   v1["reference"], v1["reference_position"], v1["mask"], c1, tol)
    names = list(views[0][2])
    summary = {k: {m: float(np.median([r[k][m] for r in rows])) for m in ("pearson", "mae", "ssim", "saturated_fraction")}
               for k in names}
    results = {"model": args.model, "mesh": str(pathlib.Path(args.mesh).resolve()), "res": args.res,
               "samples": args.samples, "azimuths": args.azimuths, "elevation": args.elevation,
               "machine": f"{platform.node()} ({platform.processor() or platform.machine()})",
               "calibration": {"learned": learned_report, "exact": exact_report},
               "constants": {"release": ao.RELEASE_CONSTANTS.as_dict(), "default": ao.DEFAULT_CONSTANTS.as_dict(),
                             "learned_calibrated": learned_c.as_dict(),
                             "exact_calibrated": exact_c.as_dict()},
               "views": rows, "median_over_views": summary, "view_consistency": consistency,
               "view_consistency_tolerance": tol, "wall_s": time.perf_counter() - t_start}
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    save_json(out / "results.json", results)
    print("| method | Pearson | MAE | SSIM | saturated | view Δ (mean) |")
    print("|---|---|---|---|---|---|")
    for k in names:
        s = summary[k]
        print(f"| {k} | {s['pearson']:.3f} | {s['mae']:.3f} | {s['ssim']:.3f} | {100 * s['saturated_fraction']:.0f}% | "
              f"{consistency[k]['mean_abs_difference']:.4f} |")
    print(f"| reference (embree, {args.samples} rays) | 1 | 0 | 1 | - | {consistency['reference']['mean_abs_difference']:.4f} |")
    print(f"calibration points: learned release r={learned_report['release']['pearson']:.3f} → calibrated "
          f"r={learned_report['calibrated']['pearson']:.3f}; exact release r={exact_report['release']['pearson']:.3f} "
          f"(saturated {100 * exact_report['release']['saturated_fraction']:.0f}%) → calibrated "
          f"r={exact_report['calibrated']['pearson']:.3f}")
    print(f"wrote {out}/results.json in {results['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
