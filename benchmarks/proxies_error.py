"""Benchmark of the physics proxies (issue 5): % MAE and volume IoU against # floats, for furthest sphere
sampling on a learned medial field and on the ground-truth one, random medial spheres, a voxel occupancy
grid, the convex hull and the oriented bounding box.

    python -m benchmarks.proxies_error --mesh ../shared/meshes/spot.ply [--model DIR] [--out out/proxies_error]

% MAE is mean |Φ_proxy − Φ_exact| over uniform points in the mesh's bounding box padded by 10% of its
largest extent, in % of that box's diagonal. Learned spheres are shrunk into the exact mesh (r ≤ −Φ_exact(c))
before the selection; ground-truth ones are used as they are. Writes results.json and proxies_error.png
(the plot) and prints a markdown table. Numbers in BUILD_NOTES.md come from this command.
"""
from __future__ import annotations

import argparse
import pathlib
import platform
import time

import matplotlib
import numpy as np
import trimesh

from dmf.apps import proxies
from dmf.atomic import atomic_path, save_json
from dmf.geometry import shared_mesh
from dmf.geometry.exact import ExactMesh
from dmf.geometry.mesh import load_mesh, mesh_from_trimesh, normalization_of, normalize_mesh
from dmf.model.model_io import load_model, load_normalization

DEFAULT_KS = (8, 16, 32, 64, 128, 256, 512)


def sphere_errors(points, centers, radii, ks, q, phi, diag, inside_sdf, seeds, epsilons, separations=("points",)):
    rows = []
    for k in ks:
        row = {"K": int(k), "floats": 4 * int(k), "furthest_by_epsilon": {}, "furthest_by_separation": {}}
        for sep in separations:
            for eps in epsilons:
                s = proxies.select_proxies(points, centers, radii, k, "furthest", inside_sdf=inside_sdf, epsilon=eps,
                                           separation=sep)
                err = proxies.proxy_error(proxies.union_of_spheres_sdf(s.centers, s.radii, q), phi, diag)
                if sep == separations[0]:
                    row["furthest_by_epsilon"][str(eps)] = err
                if eps == epsilons[0]:
                    row["furthest_by_separation"][sep] = err
        row["furthest"] = row["furthest_by_epsilon"][str(epsilons[0])]
        rand = [proxies.proxy_error(proxies.union_of_spheres_sdf(*proxies.select_proxies(
            points, centers, radii, k, "random", seed=sd, inside_sdf=inside_sdf), q), phi, diag) for sd in seeds]
        row["random"] = {m: float(np.median([r[m] for r in rand])) for m in ("mae_percent", "iou")}
        rows.append(row)
        eps_txt = "  ".join(f"eps {e}: {v['mae_percent']:.3f}%" for e, v in row["furthest_by_epsilon"].items())
        if len(separations) > 1:
            eps_txt += "  " + "  ".join(f"{sep}: {v['mae_percent']:.3f}% (IoU {v['iou']:.3f})"
                                        for sep, v in row["furthest_by_separation"].items())
        print(f"  K={k:4d}  furthest {eps_txt}  random {row['random']['mae_percent']:.3f}%", flush=True)
    return rows


def plot(path, results):
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred: the backend must be chosen before pyplot's first import

    fig, ax = plt.subplots(figsize=(6, 4.2))
    for key, label, style in (("learned", "learned M, furthest", "o-"), ("ground_truth", "exact M, furthest", "s-")):
        if key in results:
            rows = results[key]
            ax.plot([r["floats"] for r in rows], [r["furthest"]["mae_percent"] for r in rows], style, label=label)
    for key, label in (("learned", "learned M, random"), ("ground_truth", "exact M, random")):
        if key in results:
            rows = results[key]
            ax.plot([r["floats"] for r in rows], [r["random"]["mae_percent"] for r in rows], "--", alpha=0.7, label=label)
    v = results["voxels"]
    ax.plot([r["floats"] for r in v], [r["mae_percent"] for r in v], "^-", label="voxel occupancy")
    for key, marker in (("convex_hull", "*"), ("oriented_box", "D")):
        r = results[key]
        ax.plot([r["floats"]], [r["mae_percent"]], marker, markersize=10, label=key.replace("_", " "))
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("# floats")
    ax.set_ylabel("% MAE (of the padded box diagonal)")
    ax.set_title(f"proxies of {pathlib.Path(results['mesh']).stem}")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mesh", default=str(shared_mesh("spot.ply")))
    ap.add_argument("--model", default=None, help="trained model directory (omit for the ground-truth rows only)")
    ap.add_argument("--ks", type=int, nargs="+", default=list(DEFAULT_KS))
    ap.add_argument("--points", type=int, default=8192, help="interior sample points N")
    ap.add_argument("--eval-points", type=int, default=200_000)
    ap.add_argument("--random-seeds", type=int, default=3)
    ap.add_argument("--epsilons", type=float, nargs="+", default=[proxies.SEPARATION_EPSILON, 1e-3],
                    help="ε of eq. 12 to evaluate; the first is the plotted one (default 0.3 1e-3)")
    ap.add_argument("--separations", nargs="+", choices=proxies.SEPARATIONS, default=[proxies.SEPARATION],
                    help="what eq. 12's x_n are: the sample points or the sphere centres (the first is plotted)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="out/proxies_error")
    args = ap.parse_args(argv)
    out = pathlib.Path(args.out)
    t_start = time.perf_counter()

    raw = load_mesh(args.mesh)
    params = None
    if args.model:
        params, config = load_model(args.model)
        norm = load_normalization(config)
    else:
        norm = normalization_of(raw)
    mesh, _ = normalize_mesh(raw, norm)
    exact = ExactMesh(mesh)
    lo, hi = mesh.bounds
    exact_sdf = lambda x: exact.signed_distance(np.ascontiguousarray(x, np.float64))[0]  # noqa: E731
    q, diag = proxies.evaluation_points(lo, hi, args.eval_points, args.seed + 1)
    phi = exact_sdf(q)
    seeds = list(range(args.random_seeds))
    results = {"mesh": str(pathlib.Path(args.mesh).resolve()), "model": args.model, "N": args.points,
               "eval_points": args.eval_points, "box_pad": proxies.BOX_PAD, "seed": args.seed,
               "random_seeds": seeds, "epsilons": args.epsilons, "machine": f"{platform.node()} ({platform.processor() or platform.machine()})",
               "error": "mean |Φ_proxy − Φ_exact| over uniform points of the padded box, % of its diagonal"}
    margin = 0.05 * float(np.max(hi - lo))

    print("ground truth: emcee interior points, exact medial spheres", flush=True)
    t0 = time.perf_counter()
    pts = proxies.interior_points(exact_sdf, args.points, lo - margin, hi + margin, args.seed)
    c, r = proxies.exact_candidates(exact, pts)
    results["ground_truth_candidates_s"] = time.perf_counter() - t0
    results["ground_truth"] = sphere_errors(pts, c, r, args.ks, q, phi, diag, None, seeds, args.epsilons,
                                            args.separations)

    if params is not None:
        print("learned: emcee on the learned Φ, learned medial spheres, shrunk into the mesh", flush=True)
        t0 = time.perf_counter()
        sdf_fn, net_field = proxies.network_functions(params)
        pts = proxies.interior_points(sdf_fn, args.points, lo - margin, hi + margin, args.seed)
        c, r = proxies.learned_candidates(net_field, params, pts.astype(np.float32))
        results["learned_candidates_s"] = time.perf_counter() - t0
        results["learned_inside_violation_before_shrink"] = float(np.max(r + exact_sdf(c)))
        results["learned"] = sphere_errors(pts, c, r, args.ks, q, phi, diag, exact_sdf, seeds, args.epsilons,
                                       args.separations)
        unshrunk = proxies.select_proxies(pts, c, r, 64 if 64 in args.ks else args.ks[0], "furthest",
                                          epsilon=args.epsilons[0])
        results["learned_unshrunk_furthest"] = {"K": len(unshrunk.radii), **proxies.proxy_error(
            proxies.union_of_spheres_sdf(unshrunk.centers, unshrunk.radii, q), phi, diag)}

    print("voxels, convex hull, oriented box", flush=True)
    inside = lambda x: exact.inside(x)  # noqa: E731
    voxels = []
    for k in args.ks:
        n = int(np.floor((4 * k) ** (1 / 3) + 1e-9))
        grid = proxies.voxel_grid(inside, lo, hi, n)
        if grid.occupied.any():
            voxels.append({"cells": n, "floats": grid.floats, **proxies.proxy_error(proxies.voxel_sdf(grid, q), phi, diag)})
    results["voxels"] = voxels
    hull = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).convex_hull
    hull_exact = ExactMesh(mesh_from_trimesh(hull))
    results["convex_hull"] = {"floats": int(3 * len(hull.vertices)), "faces": int(len(hull.faces)),
                              **proxies.proxy_error(hull_exact.signed_distance(q)[0], phi, diag)}
    centre, rot, half = proxies.oriented_box(mesh.vertices)
    results["oriented_box"] = {"floats": 10, **proxies.proxy_error(proxies.oriented_box_sdf(centre, rot, half, q), phi, diag)}
    results["wall_s"] = time.perf_counter() - t_start

    out.mkdir(parents=True, exist_ok=True)
    save_json(out / "results.json", results)
    plot(out / "proxies_error.png", results)
    lines = ["| K | floats | exact M furthest | exact M random | learned furthest | learned random | learned IoU |",
             "|---|---|---|---|---|---|---|"]
    for i, row in enumerate(results["ground_truth"]):
        lr = results.get("learned", [None] * len(args.ks))[i]
        cells = [f"{row['furthest']['mae_percent']:.3f}%", f"{row['random']['mae_percent']:.3f}%"]
        cells += ([f"{lr['furthest']['mae_percent']:.3f}%", f"{lr['random']['mae_percent']:.3f}%",
                   f"{lr['furthest']['iou']:.3f}"] if lr else ["-", "-", "-"])
        lines.append(f"| {row['K']} | {row['floats']} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("| baseline | floats | % MAE | IoU |")
    lines.append("|---|---|---|---|")
    for v in voxels:
        lines.append(f"| voxels {v['cells']}³ | {v['floats']} | {v['mae_percent']:.3f}% | {v['iou']:.3f} |")
    for key in ("convex_hull", "oriented_box"):
        v = results[key]
        lines.append(f"| {key} | {v['floats']} | {v['mae_percent']:.3f}% | {v['iou']:.3f} |")
    print("\n".join(lines))
    print(f"wrote {out}/results.json and proxies_error.png in {results['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
