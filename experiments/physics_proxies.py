"""DMF Fig. 7: sphere collision proxies by furthest sphere sampling, and % MAE against # floats.

    python -m experiments.physics_proxies [--quick] [--scenes NAMES_OR_PATHS ...] [--out DIR]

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
"""
from __future__ import annotations

import pathlib
import sys
import time

import jax.numpy as jnp
import numpy as np
from matplotlib.patches import Circle

from dmf.apps import proxies
from dmf.fields import field_from_functions
from dmf.geometry import load_geometry
from dmf.render import default_light
from dmf.render.camera import camera_rays
from dmf.render.exr import write_preview_png, write_render_exr
from dmf.render.tracers import Tracer
from dmf.render.views import framed_views, images_of, render_rays_np
from experiments import common

NAME = "physics_proxies"
MESHES = {"bunny": "bunny_20k.ply", "armadillo": "armadillo_20k.ply", "horse": "horse_20k.ply",
          "spot": "spot.ply"}
QUICK_MESHES = {"bunny": "bunny_2k.ply", "armadillo": "armadillo_2k.ply", "spot": "spot_2k.ply"}
SHAPES = ("giraffe", "koch", "m", "maple", "octopus", "statue")
# docs/findings.md F9 (not the paper, which shows a figure only): furthest sphere sampling on the *exact* medial
# field of a held-out organic shape, % MAE by sphere count (random selection in brackets).
REFERENCE_EXACT = {16: (2.87, 3.84), 64: (0.97, 1.19), 256: (0.23, 0.21)}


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
    _, net_field = proxies.network_functions(params)
    lo, hi = (np.asarray(v, np.float64) for v in geometry.bounds(0.0))
    margin = 0.05 * float(np.max(hi - lo))
    points = interior_points(geometry.signed_distance, cfg["points"], lo - margin, hi + margin, args.seed)
    centers, radii = proxies.learned_candidates(net_field, params, points.astype(np.float32))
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
        exact_candidates = (points,) + tuple(proxies.exact_candidates(geometry.exact, points))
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
    return row, {"sets": sets, "geometry": geometry}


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


def run(args) -> int:
    t0 = time.perf_counter()
    cfg = settings(args.quick)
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
    common.write_results(args.out, NAME, args, results, markdown(results, cfg), time.perf_counter() - t0)
    common.say(f"{NAME}: wrote {args.out}/results.json, results.md and the figures")
    return 0


def parser():
    p = common.experiment_parser(NAME, __doc__)
    p.add_argument("--quiet", action="store_true", help="no training progress bar")
    return p


if __name__ == "__main__":
    sys.exit(common.main(NAME, parser(), run))
