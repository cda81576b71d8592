"""DMF Fig. 7: sphere collision proxies by furthest sphere sampling, and % MAE against # floats.

    python -m experiments.physics_proxies [--quick] [--scenes NAMES_OR_PATHS ...] [--out DIR] [--peers]
    python -m experiments.physics_proxies --sweep --scenes spot [--ks 8 16 ...] [--epsilons 0.3 1e-3]
                                          [--separations points centers] [--random-seeds 3]

Scenes: 3D meshes (default bunny = bunny_20k, armadillo = armadillo_20k) and 2D silhouettes (default
maple and octopus from ../shared/shapes2d); a .png path is a 2D scene, any other path a mesh. For each:
train the preset (cached), draw N uniform points inside the exact solid (rejection), map each to its learned
medial sphere (one evaluation), and pick K spheres by eq. 12 (`dmf.apps.proxies`), shrunk to lie inside the
exact shape. Baselines (`dmf.apps.proxies`): K random learned spheres; eq. 12 on the *exact* medial spheres
(3D); voxel occupancy grids (one float per cell); the oriented bounding box (3D, 10 floats).

% MAE = mean |Φ_proxy − Φ_exact| over uniform points of the box padded by 10%, in % of its diagonal
(`dmf.apps.proxies.proxy_error`, with the volume IoU). A sphere costs d + 1 floats.
Outputs: proxies_<scene>.png (the proxies drawn over the shape), mae_vs_floats.png, and for 3D scenes an
EXR/PNG render of the largest furthest-sphere proxy set (sphere-traced union of spheres).

--peers (3D scenes): the convex decompositions users pick instead, CoACD and V-HACD (`experiments.proxy_peers`,
optional extra `pip install -e '.[peers]'`; without it one line says so and ours run alone), against ours at
budgets of 256, 512 and 1024 floats (K = budget/4 spheres; each peer's best setting within the budget), with
% MAE, IoU, the one-way Hausdorff distance from the proxy's surface to the mesh, coverage, protrusion, bytes and
wall time: a section of results.md per scene, the goal check, and peers_vs_floats.png.

--sweep (3D scenes; the measurement of benchmarks.proxies_error, which issue 23 folded in here): the candidates
come from the emcee interior sampler (`dmf.apps.proxies.interior_points`) on the exact Φ for the exact medial
spheres, and on the learned Φ for the learned ones, which are then shrunk into the exact solid. Eq. 12 runs at
every --epsilons and --separations, random selection is the median over --random-seeds, and the baselines are
voxel grids of ⌊(4K)^(1/3)⌋³ cells (about the floats of K spheres), the convex hull and the oriented box, plus
the learned spheres unshrunk. Rows go to results.json (`sweep` of each scene) and a section of results.md.
"""
from __future__ import annotations

import pathlib
import sys
import time

import jax.numpy as jnp
import numpy as np
import trimesh
from matplotlib.patches import Circle

from dmf.apps import proxies
from dmf.fields import field_from_functions
from dmf.geometry import load_geometry
from dmf.geometry.exact import ExactMesh
from dmf.geometry.mesh import mesh_from_trimesh
from dmf.render import default_light
from dmf.render.camera import camera_rays
from dmf.render.exr import write_preview_png, write_render_exr
from dmf.render.tracers import Tracer
from dmf.render.views import framed_views, images_of, render_rays_np
from experiments import common, proxy_peers

NAME = "physics_proxies"
MESHES = {"bunny": "bunny_20k.ply", "armadillo": "armadillo_20k.ply", "horse": "horse_20k.ply",
          "spot": "spot.ply"}
QUICK_MESHES = {"bunny": "bunny_2k.ply", "armadillo": "armadillo_2k.ply", "spot": "spot_2k.ply"}
SHAPES = ("giraffe", "koch", "m", "maple", "octopus", "statue")
# docs/findings.md F9 (not the paper, which shows a figure only): furthest sphere sampling on the *exact* medial
# field of a held-out organic shape, % MAE by sphere count (random selection in brackets).
REFERENCE_EXACT = {16: (2.87, 3.84), 64: (0.97, 1.19), 256: (0.23, 0.21)}
SWEEP_KS = (8, 16, 32, 64, 128, 256, 512)


def settings(quick: bool) -> dict:
    if quick:
        return {"preset": "quick", "points": 512, "eval_points": 10000, "spheres": [8, 32],
                "voxels3d": [4, 8], "voxels2d": [8, 16], "render": 48}
    return {"preset": "default", "points": 8192, "eval_points": 200000, "spheres": [8, 16, 32, 64, 128, 256],
            "voxels3d": [4, 6, 8, 12, 16], "voxels2d": [4, 8, 16, 32], "render": 192}


def resolve(args) -> list:
    """Mesh names, silhouette names (../shared/shapes2d) or paths; missing shared files are skipped, and
    quick mode falls back to a built-in capsule and disk when nothing is left."""
    meshes = {**MESHES, **(QUICK_MESHES if args.quick else {})}
    known = {**{k: f"meshes/{v}" for k, v in meshes.items()}, **{s: f"shapes2d/{s}.png" for s in SHAPES}}
    default = ["bunny", "maple"] if args.quick else ["bunny", "armadillo", "maple", "octopus"]
    return common.resolve_scenes(args.scenes, known, default, base=common.SHARED,
                                 suffixes=(".png", ".ply", ".obj", ".off", ".stl"),
                                 fallback=(lambda: builtin_scenes(args.models / "builtin")) if args.quick else None)


def builtin_scenes(directory: pathlib.Path) -> list:
    """Quick mode's stand-ins when ../shared is absent: a capsule mesh and a disk silhouette."""
    specs = [common.SceneSpec("capsule", common.builtin_mesh("capsule", directory)),
             common.SceneSpec("disk", common.builtin_disk(directory))]
    common.say("no shared scene available; using a built-in capsule and disk")
    return specs


def interior_points(exact_sdf, n: int, lo, hi, seed: int) -> np.ndarray:
    """n points uniform in the exact solid, by rejection from the box.

    Eq. 12 places its N points "throughout the volume"; the exact volume keeps the candidates independent of
    how well the learned Φ has converged (a poor learned Φ still decides the spheres through M and ∇Φ)."""
    rng = np.random.default_rng(seed)
    got, total = [], 0
    for _ in range(64):
        x = rng.uniform(lo, hi, (max(4 * n, 1024), lo.shape[0]))
        x = x[exact_sdf(x) < 0]
        got.append(x)
        total += len(x)
        if total >= n:
            return np.concatenate(got)[:n]
    raise common.DmfInputError(f"only {total} interior points found in the box; is the shape closed?")


def run_scene(spec, args, cfg) -> tuple[dict, dict]:
    geometry = load_geometry(spec.path)
    dim = geometry.dim
    model = common.trained_model(geometry, spec.path, cfg["preset"], args.models, args.seed,
                                 overrides=common.quick_overrides(args), show_progress=not args.quiet)
    params = model.params
    net_sdf, net_field = proxies.network_functions(params)
    lo, hi = (np.asarray(v, np.float64) for v in geometry.bounds(0.0))
    margin = 0.05 * float(np.max(hi - lo))
    t0 = time.perf_counter()
    points = interior_points(geometry.signed_distance, cfg["points"], lo - margin, hi + margin, args.seed)
    sampling_s = time.perf_counter() - t0
    centers, radii = proxies.learned_candidates(net_field, params, points.astype(np.float32))
    learned_s = time.perf_counter() - t0
    q, diag = proxies.evaluation_points(lo, hi, cfg["eval_points"], args.seed + 1)
    phi_exact = geometry.signed_distance(q)
    exact_sdf = geometry.signed_distance

    def evaluate(phi_proxy):
        return proxies.proxy_error(phi_proxy, phi_exact, diag)

    methods: dict[str, list] = {"furthest (learned M)": [], "random (learned M)": []}
    sets = {}
    exact_candidates = None
    if dim == 3:
        methods["furthest (exact M)"] = []
        # Every candidate point is inside the exact solid already (rejection sampling).
        t0 = time.perf_counter()
        exact_candidates = (points,) + tuple(proxies.exact_candidates(geometry.exact, points))
        exact_s = sampling_s + time.perf_counter() - t0
    for k in common.progress(cfg["spheres"], f"{spec.name} sphere counts"):
        for label, cand, selection in (("furthest (learned M)", (points, centers, radii), "furthest"),
                                       ("random (learned M)", (points, centers, radii), "random"),
                                       ("furthest (exact M)", exact_candidates, "furthest")):
            if label not in methods:
                continue
            try:
                s = proxies.select_proxies(*cand, k, selection, args.seed, inside_sdf=exact_sdf)
            except common.DmfInputError as e:
                common.say(f"{NAME}: {spec.name}: {label} K={k}: {e}")
                continue
            err = evaluate(proxies.union_of_spheres_sdf(s.centers, s.radii, q))
            methods[label].append({"spheres": k, "floats": s.floats, **err})
            sets[(label, k)] = s
    methods["voxel grid"] = []
    for cells in cfg["voxels3d" if dim == 3 else "voxels2d"]:
        grid = proxies.voxel_grid(lambda x: exact_sdf(x) < 0, lo, hi, cells)
        if not grid.occupied.any():
            continue
        methods["voxel grid"].append({"cells": cells, "floats": grid.floats, **evaluate(proxies.voxel_sdf(grid, q))})
    if dim == 3:
        c, rot, half = proxies.oriented_box(geometry.mesh.vertices)
        methods["oriented box"] = [{"floats": 10, **evaluate(proxies.oriented_box_sdf(c, rot, half, q))}]
    row = {"dim": dim, "methods": methods, "source": str(spec.path), "model": str(model.directory),
           "model_cached": model.cached, "train_s": model.train_seconds, "interior_points": int(len(points)),
           "diagonal": diag}
    if args.peers and dim == 3:
        budgets = proxy_peers.QUICK_BUDGETS if args.quick else proxy_peers.BUDGETS
        row["comparison"] = proxy_peers.compare(
            spec, geometry, (points, centers, radii, learned_s), exact_candidates + (exact_s,), (q, phi_exact, diag),
            budgets, args.models / "peers", args.seed, common.progress, net_sdf)
    if args.sweep and dim == 3:
        row["sweep"] = sweep(geometry, params, net_sdf, net_field, (q, phi_exact, diag), args, cfg)
    elif args.sweep:
        common.say(f"{NAME}: {spec.name}: --sweep measures 3D scenes only; skipped")
    return row, {"sets": sets, "geometry": geometry}


def _sphere_rows(candidates, ks, evaluation, inside_sdf, args) -> list:
    """Per K: eq. 12 at every (separation, ε), and the median over the random seeds of random selection."""
    q, phi, diag = evaluation
    rows = []
    for k in ks:
        row = {"spheres": int(k), "floats": 4 * int(k), "furthest": {}, "random": {}}
        for sep in args.separations:
            row["furthest"][sep] = {}
            for eps in args.epsilons:
                s = proxies.select_proxies(*candidates, k, "furthest", inside_sdf=inside_sdf, epsilon=eps,
                                           separation=sep)
                row["furthest"][sep][f"{eps:g}"] = proxies.proxy_error(
                    proxies.union_of_spheres_sdf(s.centers, s.radii, q), phi, diag)
        rand = [proxies.proxy_error(proxies.union_of_spheres_sdf(*proxies.select_proxies(
            *candidates, k, "random", seed=sd, inside_sdf=inside_sdf), q), phi, diag)
            for sd in range(args.random_seeds)]
        row["random"] = {m: float(np.median([r[m] for r in rand])) for m in ("mae_percent", "iou")}
        rows.append(row)
    return rows


def sweep(geometry, params, net_sdf, net_field, evaluation, args, cfg) -> dict:
    """benchmarks.proxies_error's table on one mesh: exact and learned medial spheres from emcee samples of
    their own Φ, every ε and separation, random medians, and the fixed baselines (module docstring)."""
    q, phi, diag = evaluation
    ks = args.ks or (cfg["spheres"] if args.quick else list(SWEEP_KS))
    lo, hi = (np.asarray(v, np.float64) for v in geometry.bounds(0.0))
    margin = 0.05 * float(np.max(hi - lo))
    exact_sdf = geometry.signed_distance
    out = {"ks": [int(k) for k in ks], "epsilons": args.epsilons, "separations": args.separations,
           "random_seeds": args.random_seeds, "sampler": "emcee (dmf.apps.proxies.interior_points)"}
    t0 = time.perf_counter()
    pts = proxies.interior_points(exact_sdf, cfg["points"], lo - margin, hi + margin, args.seed)
    exact = (pts,) + tuple(proxies.exact_candidates(geometry.exact, pts))
    out["exact_candidates_s"] = time.perf_counter() - t0
    out["exact"] = _sphere_rows(exact, ks, evaluation, None, args)
    t0 = time.perf_counter()
    pts = proxies.interior_points(net_sdf, cfg["points"], lo - margin, hi + margin, args.seed)
    c, r = proxies.learned_candidates(net_field, params, pts.astype(np.float32))
    out["learned_candidates_s"] = time.perf_counter() - t0
    # How far the learned spheres reach out of the exact solid before they are shrunk into it.
    out["learned_inside_violation_before_shrink"] = float(np.max(r + exact_sdf(c)))
    out["learned"] = _sphere_rows((pts, c, r), ks, evaluation, exact_sdf, args)
    k = 64 if 64 in ks else ks[0]
    s = proxies.select_proxies(pts, c, r, k, "furthest", epsilon=args.epsilons[0], separation=args.separations[0])
    out["learned_unshrunk"] = {"spheres": k, "floats": s.floats,
                               **proxies.proxy_error(proxies.union_of_spheres_sdf(s.centers, s.radii, q), phi, diag)}
    voxels = []
    for n in sorted({int(np.floor((4 * k) ** (1 / 3) + 1e-9)) for k in ks}):
        grid = proxies.voxel_grid(lambda x: exact_sdf(x) < 0, lo, hi, n)
        if grid.occupied.any():
            voxels.append({"cells": n, "floats": grid.floats,
                           **proxies.proxy_error(proxies.voxel_sdf(grid, q), phi, diag)})
    out["voxels"] = voxels
    mesh = geometry.mesh
    hull = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).convex_hull
    out["convex_hull"] = {"floats": int(3 * len(hull.vertices)), "faces": int(len(hull.faces)), **proxies.proxy_error(
        ExactMesh(mesh_from_trimesh(hull)).signed_distance(q)[0], phi, diag)}
    centre, rot, half = proxies.oriented_box(mesh.vertices)
    out["oriented_box"] = {"floats": 10,
                           **proxies.proxy_error(proxies.oriented_box_sdf(centre, rot, half, q), phi, diag)}
    return out


def sweep_markdown(results, cfg) -> str:
    parts = []
    for name, r in results["scenes"].items():
        sw = r.get("sweep")
        if sw is None:
            continue
        combos = [(sep, f"{eps:g}") for sep in sw["separations"] for eps in sw["epsilons"]]
        head = ["K", "floats"] + [f"{m} M furthest, {sep}, ε = {eps}" for m in ("exact", "learned")
                                  for sep, eps in combos]
        head += ["exact M random", "learned M random", "learned furthest IoU"]
        rows = []
        for ex, le in zip(sw["exact"], sw["learned"]):
            cells = [ex["spheres"], ex["floats"]]
            cells += [f"{row['furthest'][sep][eps]['mae_percent']:.3f}" for row in (ex, le) for sep, eps in combos]
            sep, eps = combos[0]
            cells += [f"{ex['random']['mae_percent']:.3f}", f"{le['random']['mae_percent']:.3f}",
                      f"{le['furthest'][sep][eps]['iou']:.3f}"]
            rows.append(cells)
        base = [[f"voxels {v['cells']}³", v["floats"], f"{v['mae_percent']:.3f}", f"{v['iou']:.3f}"]
                for v in sw["voxels"]]
        for key in ("convex_hull", "oriented_box"):
            v = sw[key]
            base.append([key.replace("_", " "), v["floats"], f"{v['mae_percent']:.3f}", f"{v['iou']:.3f}"])
        u = sw["learned_unshrunk"]
        base.append([f"learned M furthest unshrunk, K = {u['spheres']}", u["floats"], f"{u['mae_percent']:.3f}",
                     f"{u['iou']:.3f}"])
        parts.append(f"\n### Sweep: {name} (% MAE)\n\n" + common.md_table(head, rows) + "\n"
                     + common.md_table(["baseline", "# floats", "% MAE", "IoU"], base)
                     + f"\nCandidates: {cfg['points']} emcee samples of each field's own Φ (learned spheres shrunk "
                       "into the exact solid; before that they reach "
                       f"{sw['learned_inside_violation_before_shrink']:.4f} out of it); random = median over "
                       f"{sw['random_seeds']} seeds.\n")
    return "".join(parts)


def draw_proxies(spec, row, extra, cfg, out) -> None:
    plt = common.pyplot()
    geometry, sets = extra["geometry"], extra["sets"]
    ks = [k for k in cfg["spheres"] if ("furthest (learned M)", k) in sets]
    if not ks:
        return
    show = ks[-2:] if len(ks) > 1 else ks
    if row["dim"] == 2:
        fig, axes = plt.subplots(1, len(show), figsize=(4 * len(show), 4), squeeze=False)
        for ax, k in zip(axes[0], show):
            for poly in geometry.surface_polylines():
                ax.plot(poly[:, 0], poly[:, 1], "k-", lw=0.8)
            s = sets[("furthest (learned M)", k)]
            for c, r in zip(s.centers, s.radii):
                ax.add_patch(Circle(c, r, fc="tab:orange", ec="tab:red", alpha=0.35, lw=0.5))
            err = next(m for m in row["methods"]["furthest (learned M)"] if m["spheres"] == k)
            ax.set_title(f"{spec.name}: {k} circles, {err['mae_percent']:.2f}% MAE", fontsize=9)
            ax.set_aspect("equal")
            ax.axis("off")
    else:
        v = geometry.mesh.vertices
        fig, axes = plt.subplots(len(show), 2, figsize=(8, 4 * len(show)), squeeze=False)
        for i, k in enumerate(show):
            s = sets[("furthest (learned M)", k)]
            err = next(m for m in row["methods"]["furthest (learned M)"] if m["spheres"] == k)
            for j, (a, b, label) in enumerate(((0, 1, "front (x, y)"), (2, 1, "side (z, y)"))):
                ax = axes[i, j]
                ax.scatter(v[:, a], v[:, b], s=0.2, c="0.6")
                for c, r in zip(s.centers, s.radii):
                    ax.add_patch(Circle((c[a], c[b]), r, fc="tab:orange", ec="tab:red", alpha=0.3, lw=0.5))
                ax.set_title(f"{spec.name} {label}: {k} spheres, {err['mae_percent']:.2f}% MAE", fontsize=9)
                ax.set_aspect("equal")
                ax.axis("off")
    fig.tight_layout()
    common.save_figure(fig, out / f"proxies_{spec.name}.png")


def render_proxies(spec, extra, cfg, out) -> None:
    """The largest furthest-sphere set, sphere traced as a union of spheres, to EXR and PNG."""
    ks = [k for k in cfg["spheres"] if ("furthest (learned M)", k) in extra["sets"]]
    if not ks:
        return
    s = extra["sets"][("furthest (learned M)", ks[-1])]
    c, r = jnp.asarray(s.centers, jnp.float32), jnp.asarray(s.radii, jnp.float32)

    def union_sdf(x):
        lead = (1,) * (x.ndim - 1)
        diff = x[..., None, :] - c.reshape(lead + c.shape)
        d = jnp.sqrt(jnp.maximum(jnp.sum(diff ** 2, axis=-1), 1e-30))
        return jnp.min(d - r.reshape(lead + r.shape), axis=-1)

    g = extra["geometry"]
    bounds = (g.lo, g.hi)
    cams, _, distance = framed_views(bounds, 1, cfg["render"])
    o, d = (np.asarray(a) for a in camera_rays(cams[0]))
    radius = float(np.linalg.norm(g.hi - g.lo)) / 2
    field = field_from_functions(f"proxies:{spec.name}", union_sdf)
    outs = render_rays_np(field, None, o, d, Tracer("sphere", t_max=distance + 2 * radius),
                          light=default_light(cams[0]))
    images = images_of(outs, cams[0])
    meta = {"camera": cams[0].as_dict(), "scene": spec.name, "spheres": ks[-1], "units": "normalised"}
    write_render_exr(out / "renders" / f"{spec.name}_proxies_{ks[-1]}.exr", images, meta)
    write_preview_png(out / "renders" / f"{spec.name}_proxies_{ks[-1]}.png", images["rgb"], images["alpha"])


def plot_mae(results, out) -> None:
    plt = common.pyplot()
    names = list(results["scenes"])
    fig, axes = plt.subplots(1, len(names), figsize=(4.5 * len(names), 3.8), squeeze=False)
    for ax, name in zip(axes[0], names):
        for label, rows in results["scenes"][name]["methods"].items():
            if not rows:
                continue
            f = [m["floats"] for m in rows]
            e = [max(m["mae_percent"], 1e-3) for m in rows]
            ax.plot(f, e, "o-" if len(rows) > 1 else "s", label=label, ms=4)
        if results["scenes"][name]["dim"] == 3:
            ax.plot([4 * k for k in REFERENCE_EXACT], [v[0] for v in REFERENCE_EXACT.values()], "k:", lw=1,
                    label="exact-M reference (docs/findings.md F9)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("# floats")
        ax.set_ylabel("% MAE (of the box diagonal)")
        ax.set_title(name, fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    common.save_figure(fig, out / "mae_vs_floats.png")


def markdown(results, cfg) -> str:
    rows = []
    for name, r in results["scenes"].items():
        for label, ms in r["methods"].items():
            for m in ms:
                size = f"K={m['spheres']}" if "spheres" in m else (f"{m['cells']}^{r['dim']} cells" if "cells" in m else "")
                ref = ""
                if label.startswith("furthest") and r["dim"] == 3 and m.get("spheres") in REFERENCE_EXACT:
                    ref = f"{REFERENCE_EXACT[m['spheres']][0]}"
                rows.append([name, label, size, m["floats"], f"{m['mae_percent']:.3f}", f"{m['iou']:.3f}", ref or "–"])
    return (common.md_table(["scene", "proxy", "size", "# floats", "% MAE", "IoU", "exact-M reference % MAE"], rows)
            + f"\n{cfg['preset']} preset, {cfg['points']} interior candidates, {cfg['eval_points']} uniform evaluation "
              "points in the 10%-padded box; % MAE in % of its diagonal. The paper shows this as a plot only "
              "(DMF Fig. 7), so there is no printed value to put beside ours; the reference column is docs/findings.md F9, a "
              "measurement with the exact medial field on a held-out organic shape (not the paper).\n")


def peers_markdown(results) -> str:
    parts = []
    for name, r in results["scenes"].items():
        cmp_ = r.get("comparison")
        if cmp_ is None:
            continue
        rows = []
        for label, ms in cmp_["rows"].items():
            for m in ms:
                size = f"{m['spheres']} spheres" if "spheres" in m else f"{m['hulls']} hulls (asked ≤ {m['hulls_asked']} × ≤ {m['vertices_asked']} vertices)"
                rows.append([m["budget"], label, size, m["floats"], f"{m['mae_percent']:.3f}", f"{m['iou']:.3f}",
                             f"{m['hausdorff_mean_percent']:.3f}", f"{m['hausdorff_max_percent']:.2f}",
                             f"{m['coverage']:.3f}", f"{m['protrusion']:.3f}", m["bytes"], f"{m['seconds']:.1f}"])
        rows.sort(key=lambda row: (row[0], row[1]))
        goal = proxy_peers.goal_check(cmp_["rows"])
        lines = [f"- {g['budget']} floats: {'met' if g['met'] else 'short'}: % MAE {g['ours_mae']:.3f} against the "
                 f"better peer's {g['peer_mae']:.3f} ({g['mae_ratio']:.2f}×, goal ≤ 0.5×), IoU {g['ours_iou']:.3f} "
                 f"against {g['peer_iou']:.3f}" for g in goal]
        parts.append(f"\n### Against the peers: {name}\n\n" + common.md_table(
            ["budget", "method", "size", "# floats", "% MAE", "IoU", "Hausdorff mean %", "Hausdorff max %",
             "coverage", "protrusion", "bytes", "time s"], rows)
            + (f"\nGoal ({proxy_peers.HEADLINE}, against the better peer):\n" + "\n".join(lines) + "\n" if lines else
               "\nNo peer ran (not installed).\n"))
    return "".join(parts)


def plot_peers(results, out) -> None:
    """% MAE and IoU against # floats, every method on one axis per scene (peers: every setting tried)."""
    names = [n for n, r in results["scenes"].items() if r.get("comparison")]
    if not names:
        return
    plt = common.pyplot()
    fig, axes = plt.subplots(2, len(names), figsize=(4.5 * len(names), 7), squeeze=False)
    for j, name in enumerate(names):
        cmp_ = results["scenes"][name]["comparison"]
        for label, ms in cmp_["rows"].items():
            tried = (cmp_.get("peers") or {}).get(label, ms)
            line = axes[0, j].plot([m["floats"] for m in ms], [m["mae_percent"] for m in ms], "o-", ms=4, label=label)
            axes[1, j].plot([m["floats"] for m in ms], [m["iou"] for m in ms], "o-", ms=4, color=line[0].get_color())
            if tried is not ms:
                for ax, key in ((axes[0, j], "mae_percent"), (axes[1, j], "iou")):
                    ax.scatter([m["floats"] for m in tried], [m[key] for m in tried], s=10, marker="x",
                               color=line[0].get_color(), alpha=0.6)
        for i, ylabel in enumerate(("% MAE (of the box diagonal)", "volume IoU")):
            axes[i, j].set_xscale("log")
            axes[i, j].set_xlabel("# floats (sphere 4; hull 3 per vertex and per triangle)", fontsize=8)
            axes[i, j].set_ylabel(ylabel)
        axes[0, j].set_yscale("log")
        axes[0, j].set_title(f"{name} (x: every peer setting; line: the best within each budget)", fontsize=8)
        axes[0, j].legend(fontsize=7)
    fig.tight_layout()
    common.save_figure(fig, out / "peers_vs_floats.png")


def run(args) -> int:
    t0 = time.perf_counter()
    cfg = settings(args.quick)
    if args.sweep and (args.random_seeds < 1 or any(k < 1 for k in args.ks or [1])):
        raise common.DmfInputError("--sweep needs --random-seeds >= 1 and every --ks >= 1")
    if args.peers and not proxy_peers.peers_available():
        common.say(f"{NAME}: {proxy_peers.INSTALL_HINT}")
    specs = resolve(args)
    results = {"scenes": {}, "settings": cfg, "reference_exact_field": {str(k): {"furthest": v[0], "random": v[1]}
                                                                       for k, v in REFERENCE_EXACT.items()}}
    for spec in specs:
        common.say(f"{NAME}: {spec.name} ({spec.path})")
        row, extra = run_scene(spec, args, cfg)
        results["scenes"][spec.name] = row
        draw_proxies(spec, row, extra, cfg, args.out)
        if row["dim"] == 3:
            render_proxies(spec, extra, cfg, args.out)
        best = row["methods"]["furthest (learned M)"]
        if best:
            common.say(f"{NAME}: {spec.name}: " + ", ".join(f"K={m['spheres']} {m['mae_percent']:.2f}%" for m in best))
    plot_mae(results, args.out)
    plot_peers(results, args.out)
    common.write_results(args.out, NAME, args, results,
                         markdown(results, cfg) + peers_markdown(results) + sweep_markdown(results, cfg),
                         time.perf_counter() - t0)
    common.say(f"{NAME}: wrote {args.out}/results.json, results.md and the figures")
    return 0


def parser():
    p = common.experiment_parser(NAME, __doc__)
    p.add_argument("--quiet", action="store_true", help="no training progress bar")
    p.add_argument("--peers", action="store_true",
                   help="also compare with CoACD and V-HACD at matched budgets in floats (pip install -e '.[peers]')")
    g = p.add_argument_group("--sweep", "the error sweep of each 3D scene (module docstring)")
    g.add_argument("--sweep", action="store_true", help="also run the sweep")
    g.add_argument("--ks", type=int, nargs="+", default=None,
                   help=f"sphere counts (default {' '.join(map(str, SWEEP_KS))}; quick: the quick sphere counts)")
    g.add_argument("--epsilons", type=float, nargs="+", default=[proxies.SEPARATION_EPSILON, 1e-3],
                   help="ε of eq. 12 (default 0.3 1e-3)")
    g.add_argument("--separations", nargs="+", choices=proxies.SEPARATIONS, default=[proxies.SEPARATION],
                   help="what eq. 12's x_n are: the sample points or the sphere centres (default points)")
    g.add_argument("--random-seeds", type=int, default=3, help="random selections per K (the median is reported)")
    return p


if __name__ == "__main__":
    sys.exit(common.main(NAME, parser(), run))
