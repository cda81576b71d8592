"""DMF's table of tracing iterations: sphere tracing vs medial sphere tracing of a trained medial field.

    python -m experiments.tracing_iterations [--quick] [--scenes NAMES_OR_MESH_PATHS ...] [--out DIR]

For each scene (default armadillo, bunny, horse, lucy, mecha = mechanical1, rocker-arm from ../shared/meshes;
any mesh path also works): train the preset (default: `default`; cached), render K orbit views with sphere
and with medial tracing (ε = 1e-4, cap 100 iterations, the release's 0.95 understep for medial), and report
the mean, min and max over views of the mean iterations per pixel.

Rays start where they enter the bounding sphere of the normalised shape (radius = 1.05 × half its box
diagonal) and end at t_max = its diameter; pixels whose ray misses the bounding sphere count 0 iterations
for both tracers (the paper does not say how it bounds rays; this keeps counts about the shape, not the
camera distance). Per-pixel means are over every pixel of the image.

- depth_agreement (`dmf.render.metrics`): the fraction of pixels where both tracers miss, or both hit within 1e-3 in depth
  (normalised units, largest extent 1).
- tunnelling: the fraction of pixels where exact ray casting against the mesh (libigl) hits but the medial
  tracer misses. `sphere_tunnelling` is the same for sphere tracing: the part that is the network's own
  surface error rather than the medial step's.
- medial_checked: the same medial tracer with our back-check (`dmf.render.tracers.Tracer.medial_check`, --medial-check,
  default 1.0): each step must also be covered by the landing point's medial sphere looking back.
Target: medial/sphere ratio ≤ 0.6 with depth_agreement ≥ 0.99 and tunnelling ≤ 0.1% (paper: about 0.64).
--bdf: the models also get the backface head (`dmf train --bdf`, issue 15 item 5), and backface tracing of
the network is measured beside the others (iterations, ratio to ST, depth agreement, tunnelling), and so is
the combined medial/backface step (`Tracer("medial_backface")`).
--preset: the training preset (default: default; quick mode: quick).
--sphere-rays N (default 20000; quick 256; 0: off): a second ray set, N rays from a sphere of 1.5 × the
box's half-diagonal towards uniform points of the box (`dmf.render.views.rays_from_sphere`, --seed), so that
the comparison is not about eight camera views. For both ray sets, medial tracing (and with the back-check)
against sphere tracing of the same network (`dmf.render.metrics.tracing_metrics`): lost (ST's hits the
tracer misses: the tracer's own error), misses against the exact mesh for ST and for the tracer (the
network's error, and the network's plus the tracer's), same depth (ST's hits the tracer hits within
1e-3 × the shape's size) and the iterations ratio.
"""
from __future__ import annotations

import dataclasses
import sys
import time

import numpy as np

from dmf.fields import field_from_network
from dmf.geometry import MeshGeometry
from dmf.model import model_io, training
from dmf.render.camera import camera_rays
from dmf.render.exr import write_preview_png, write_render_exr
from dmf.render.metrics import same_depth_tolerance, tracing_metrics, view_metrics
from dmf.render.tracers import Tracer
from dmf.render.views import bounding_sphere_start, framed_views, images_of, rays_from_sphere, render_rays_np
from experiments import common

NAME = "tracing_iterations"
SCENES = {"armadillo": "armadillo_20k.ply", "bunny": "bunny_20k.ply", "horse": "horse_20k.ply",
          "lucy": "lucy_20k.ply", "mecha": "mechanical1_20k.ply", "rocker-arm": "rocker-arm.ply"}
QUICK_SCENES = {"bunny": "bunny_2k.ply", "armadillo": "armadillo_2k.ply", "spot": "spot_2k.ply"}
# docs/algorithms.md §6: mean (min, max) over views of the mean iterations per pixel.
PAPER = {"armadillo": ((7.1, 6.5, 8.2), (4.7, 4.3, 5.1)), "bunny": ((7.4, 6.7, 8.3), (4.5, 4.2, 4.8)),
         "horse": ((6.5, 6.0, 7.3), (4.1, 3.8, 4.5)), "lucy": ((6.1, 5.6, 6.9), (4.1, 3.8, 4.5)),
         "mecha": ((6.9, 6.3, 7.8), (4.8, 4.4, 5.2)), "rocker-arm": ((6.0, 5.6, 6.5), (3.7, 3.5, 4.0))}
EPSILON = 1e-4
MAX_ITERATIONS = 100
# The tracers whose own error is separated from the network's, against sphere tracing on both ray sets.
SEPARATED = ("medial", "medial_checked")
# The second ray set's sphere, over the box's half-diagonal: every origin outside the bounding sphere (1.05).
SPHERE_RAYS_RADIUS = 1.5


def settings(args) -> dict:
    cfg = {"preset": "quick", "views": 8, "resolution": 24} if args.quick else \
        {"preset": "default", "views": 8, "resolution": 160}
    cfg["sphere_rays"] = 256 if args.quick else 20000
    cfg["understep"] = 0.95
    cfg["medial_check"] = 1.0
    cfg["bdf"] = bool(args.bdf)
    for key, value in (("views", args.views), ("resolution", args.res), ("understep", args.understep),
                       ("medial_check", args.medial_check), ("preset", args.preset),
                       ("sphere_rays", args.sphere_rays)):
        if value is not None:
            cfg[key] = value
    if cfg["views"] < 8 or cfg["resolution"] < 8 or not 0 < cfg["understep"] <= 1 or cfg["medial_check"] < 0:
        raise common.DmfInputError("--views must be >= 8, --res >= 8, --understep in (0, 1] and --medial-check >= 0")
    if cfg["sphere_rays"] < 0:
        raise common.DmfInputError(f"--sphere-rays must be >= 0, got {cfg['sphere_rays']}")
    return cfg


# The sphere-tracing accelerations that need no medial field, on the same networks and rays (the BDF
# authors' baselines; not in the DMF paper's table).
BASELINES = ("relaxed", "enhanced", "auto_relaxed")


def checked_summary(views: list, key: str = "checked") -> dict | None:
    """Another tracer against sphere tracing, from the views' view_metrics under `key` (default: medial
    tracing with the back-check, `Tracer.medial_check`): its iterations over views and its ratio, depth
    agreement and tunnelling, as for the release's medial tracer."""
    if not views or key not in views[0]:
        return None
    v = np.asarray([w[key]["medial_mean"] for w in views])
    sphere = float(np.mean([w["sphere_mean"] for w in views]))
    return {"mean": float(v.mean()), "min": float(v.min()), "max": float(v.max()),
            "ratio": float(v.mean()) / sphere if sphere > 0 else None,
            "depth_agreement": float(np.mean([w[key]["depth_agreement"] for w in views])),
            "tunnelling": float(np.mean([w[key]["tunnelling"] for w in views]))}


def _overrides(geometry, args, cfg) -> dict | None:
    overrides = common.quick_overrides(args)
    if not cfg["bdf"]:
        return overrides
    config = dataclasses.replace(training.preset(cfg["preset"], geometry.dim), **(overrides or {}))
    config = training.with_backface_head(config, [geometry])
    return {**(overrides or {}), "network": config.network, "weights": config.weights}


def pooled(traces: list[dict]) -> dict:
    """The per-ray hit, depth and iterations of several views as one ray set."""
    return {k: np.concatenate([t[k] for t in traces]) for k in ("hit", "depth", "iterations")}


def separated_metrics(traces: dict, exact_hit: np.ndarray, entered: np.ndarray, tolerance: float) -> dict:
    """`tracing_metrics` of each SEPARATED tracer traced against sphere tracing, over the rays that entered the
    bounding sphere."""
    return {k: tracing_metrics(traces["sphere"], traces[k], tolerance, exact_hit=exact_hit, active=entered)
            for k in SEPARATED if k in traces}


def sphere_ray_metrics(geometry, field, params, tracers: dict, cfg: dict, seed: int, centre, radius: float) -> dict:
    """The SEPARATED tracers on cfg["sphere_rays"] rays from every direction, started where they enter the
    bounding sphere as the camera rays are."""
    o, d = rays_from_sphere((geometry.lo, geometry.hi), cfg["sphere_rays"], seed, SPHERE_RAYS_RADIUS)
    start, entered, _ = bounding_sphere_start(o, d, centre, radius)
    traces = {k: render_rays_np(field, params, start, d, tracers[k]) for k in ("sphere", *SEPARATED) if k in tracers}
    _, exact_hit, _ = geometry.exact.ray_first_hit(start, d)
    return separated_metrics(traces, np.asarray(exact_hit, bool) & entered, entered,
                             same_depth_tolerance((geometry.lo, geometry.hi)))


def run_scene(spec, args, cfg) -> tuple[dict, dict]:
    geometry = MeshGeometry(spec.path)
    model = common.trained_model(geometry, spec.path, cfg["preset"], args.models, args.seed,
                                 overrides=_overrides(geometry, args, cfg), show_progress=not args.quiet)
    field = field_from_network(model.params, model_io.sample_box(model_io.ModelConfig.from_dict(model.config)))
    lo, hi = geometry.lo, geometry.hi
    centre = (lo + hi) / 2
    radius = 1.05 * float(np.linalg.norm(hi - lo)) / 2
    cameras, _, _ = framed_views((lo, hi), cfg["views"], cfg["resolution"])
    # "medial" is the release's rule (no back-check); "medial_checked" is the library's default.
    tracers = {k: Tracer(k, epsilon=EPSILON, t_max=2 * radius, max_iterations=MAX_ITERATIONS, understep=cfg["understep"],
                         medial_check=0.0)
               for k in ("sphere", "medial")}
    if cfg["medial_check"] > 0:
        tracers["medial_checked"] = tracers["medial"].replace(medial_check=cfg["medial_check"])
    extra = BASELINES + (("backface", "medial_backface") if cfg["bdf"] else ())
    for kind in extra:
        tracers[kind] = tracers["sphere"].replace(kind=kind)
    views, first_images = [], {}
    camera_traces = {k: [] for k in ("sphere", *SEPARATED) if k in tracers}
    camera_exact, camera_entered = [], []
    t_render = 0.0
    for i, cam in enumerate(common.progress(cameras, f"{spec.name} views")):
        o, d = (np.asarray(a, np.float64) for a in camera_rays(cam))
        start, entered, _ = bounding_sphere_start(o, d, centre, radius)
        outs = {}
        for kind, tr in tracers.items():
            t0 = time.perf_counter()
            outs[kind] = render_rays_np(field, model.params, start, d, tr)
            t_render += time.perf_counter() - t0
            if kind == "medial_checked" or kind in extra:
                continue  # measured, not written: their images differ from sphere's or medial's only in rare pixels
            images = images_of(outs[kind], cam)
            images["hit"] = images["hit"] & entered.reshape(cam.shape)
            images["iterations"] = np.where(entered.reshape(cam.shape), images["iterations"], 0)
            images["depth"] = np.where(images["hit"], images["depth"], np.inf).astype(np.float32)
            meta = {"camera": cam.as_dict(), "tracer": kind, "scene": spec.name, "model": str(model.directory),
                    "units": "normalised (largest extent 1); Z from the bounding-sphere entry point"}
            write_render_exr(args.out / "renders" / f"{spec.name}_view{i}_{kind}.exr", images, meta)
            if i == 0:
                first_images[kind] = images
                write_preview_png(args.out / "renders" / f"{spec.name}_view0_{kind}.png", images["rgb"],
                                  images["alpha"])
        t_exact, exact_hit, _ = geometry.exact.ray_first_hit(start, d)
        exact_hit = np.asarray(exact_hit, bool) & entered
        for kind, kept in camera_traces.items():
            kept.append(outs[kind])
        camera_exact.append(exact_hit)
        camera_entered.append(entered)
        views.append(view_metrics(outs["sphere"], outs["medial"], exact_hit, entered, max_iterations=MAX_ITERATIONS))
        if "medial_checked" in outs:
            views[-1]["checked"] = view_metrics(outs["sphere"], outs["medial_checked"], exact_hit, entered,
                                                max_iterations=MAX_ITERATIONS)
        for kind in extra:
            views[-1][kind] = view_metrics(outs["sphere"], outs[kind], exact_hit, entered,
                                           max_iterations=MAX_ITERATIONS)

    def summary(key):
        v = np.asarray([w[key] for w in views])
        return {"mean": float(v.mean()), "min": float(v.min()), "max": float(v.max())}

    sphere, medial = summary("sphere_mean"), summary("medial_mean")
    tolerance = same_depth_tolerance((lo, hi))
    separated = {"camera_views": separated_metrics({k: pooled(v) for k, v in camera_traces.items()},
                                                   np.concatenate(camera_exact), np.concatenate(camera_entered),
                                                   tolerance)}
    if cfg["sphere_rays"]:
        t0 = time.perf_counter()
        separated["sphere_rays"] = sphere_ray_metrics(geometry, field, model.params, tracers, cfg, args.seed, centre,
                                                      radius)
        t_render += time.perf_counter() - t0
    row = {"sphere": sphere, "medial": medial,
           "ratio": medial["mean"] / sphere["mean"] if sphere["mean"] > 0 else None,
           "depth_agreement": float(np.mean([w["depth_agreement"] for w in views])),
           "tunnelling": float(np.mean([w["tunnelling"] for w in views])),
           "sphere_tunnelling": float(np.mean([w["sphere_tunnelling"] for w in views])),
           "medial_capped": float(np.mean([w["medial_capped"] for w in views])),
           "sphere_capped": float(np.mean([w["sphere_capped"] for w in views])),
           "sphere_hit": summary("sphere_mean_hit") if all(w["sphere_mean_hit"] is not None for w in views) else None,
           "medial_hit": summary("medial_mean_hit") if all(w["medial_mean_hit"] is not None for w in views) else None,
           "medial_checked": checked_summary(views),
           "baselines": {kind: checked_summary(views, kind) for kind in BASELINES},
           "backface": checked_summary(views, "backface"),
           "medial_backface": checked_summary(views, "medial_backface"),
           "separated": separated,
           "views": views, "mesh": str(spec.path), "note": spec.note, "model": str(model.directory),
           "model_cached": model.cached, "train_s": model.train_seconds, "render_s": round(t_render, 2)}
    return row, first_images


def targets_met(row: dict) -> bool:
    return bool(row["ratio"] is not None and row["ratio"] <= 0.6 and row["depth_agreement"] >= 0.99
                and row["tunnelling"] <= 1e-3)


def markdown(results: dict, cfg: dict) -> str:
    rows = []
    for name, r in results["scenes"].items():
        s, m = r["sphere"], r["medial"]
        paper = PAPER.get(name)
        ps = f"{paper[0][0]} ({paper[0][1]}–{paper[0][2]})" if paper else "–"
        pm = f"{paper[1][0]} ({paper[1][1]}–{paper[1][2]})" if paper else "–"
        pr = common.fmt(paper[1][0] / paper[0][0]) if paper else "–"
        rows.append([name + (f" ({r['note']})" if r["note"] else ""),
                     f"{s['mean']:.2f} ({s['min']:.2f}–{s['max']:.2f})", f"{m['mean']:.2f} ({m['min']:.2f}–{m['max']:.2f})",
                     common.fmt(r["ratio"]), ps, pm, pr, f"{r['depth_agreement']:.4f}",
                     f"{100 * r['tunnelling']:.3f}%", f"{100 * r['sphere_tunnelling']:.3f}%",
                     "yes" if targets_met(r) else "no"])
    text = common.md_table(["scene", "ours ST", "ours medial", "ratio", "paper ST", "paper medial", "paper ratio",
                            "depth agreement", "tunnelling", "ST tunnelling", "target met"], rows)
    checked = [(n, r["medial_checked"]) for n, r in results["scenes"].items() if r.get("medial_checked")]
    if checked:
        text += (f"\nWith the back-check (`Tracer(medial_check={cfg['medial_check']})`, rejected steps retried at half their "
                 "length; ours, not in the paper):\n\n"
                 + common.md_table(["scene", "medial + check", "ratio", "depth agreement", "tunnelling", "target met"],
                                   [[n, f"{c['mean']:.2f} ({c['min']:.2f}–{c['max']:.2f})", common.fmt(c["ratio"]),
                                     f"{c['depth_agreement']:.4f}", f"{100 * c['tunnelling']:.3f}%",
                                     "yes" if targets_met(c) else "no"] for n, c in checked]))
    baselines = [(n, r["baselines"]) for n, r in results["scenes"].items() if r.get("baselines")]
    if baselines:
        text += ("\nSphere-tracing accelerations on the same networks and rays (relaxed ω = 1.6, enhanced ω = 0.88, "
                 "auto-relaxed β = 0.3; iterations per pixel, ratio to ST, depth agreement with ST, tunnelling):\n\n"
                 + common.md_table(["scene"] + [f"{k} ({c})" for k in BASELINES for c in ("iters", "ratio", "agree", "tunnel")],
                                   [[n] + [cell for k in BASELINES for cell in (
                                       f"{b[k]['mean']:.2f}", common.fmt(b[k]["ratio"]), f"{b[k]['depth_agreement']:.4f}",
                                       f"{100 * b[k]['tunnelling']:.3f}%")] for n, b in baselines]))
    learned = [(n, r["backface"], r.get("medial_backface")) for n, r in results["scenes"].items() if r.get("backface")]
    if learned:
        def cells(c):
            if c is None:
                return ["–"] * 4
            return [f"{c['mean']:.2f}", common.fmt(c["ratio"]), f"{c['depth_agreement']:.4f}", f"{100 * c['tunnelling']:.3f}%"]
        text += ("\nBackface tracing of the network's backface head (`dmf train --bdf`; ours, in neither paper) and the "
                 "combined medial/backface step (`Tracer(\"medial_backface\")`), beside ST and medial tracing of the same "
                 "network (iterations per pixel, ratio to ST, depth agreement with ST, tunnelling):\n\n"
                 + common.md_table(["scene", "ST", "medial", "medial tunnel", "ST tunnel", "backface", "ratio", "agree",
                                    "tunnel", "combined", "ratio", "agree", "tunnel"],
                                   [[n, f"{results['scenes'][n]['sphere']['mean']:.2f}",
                                     f"{results['scenes'][n]['medial']['mean']:.2f}",
                                     f"{100 * results['scenes'][n]['tunnelling']:.3f}%",
                                     f"{100 * results['scenes'][n]['sphere_tunnelling']:.3f}%"] + cells(c) + cells(mb)
                                    for n, c, mb in learned]))
    text += separated_markdown(results, cfg)
    return (text + f"\nMean (min–max) over {cfg['views']} orbit views of the mean iterations per pixel at "
            f"{cfg['resolution']}², {cfg['preset']} preset, ε = {EPSILON}, cap {MAX_ITERATIONS}, medial understep {cfg['understep']}, "
            "rays from the bounding sphere. Target: ratio ≤ 0.6, depth agreement ≥ 0.99, tunnelling ≤ 0.1%. "
            "mecha is mechanical1 (a stand-in; not comparable to the paper's mecha).\n")


def separated_markdown(results: dict, cfg: dict) -> str:
    """One table per scene (headed by its name, so that the tables above keep one row per scene) of lost, exact
    misses, same depth and ratio on both ray sets."""
    names = {"medial": "medial", "medial_checked": "medial + check"}
    sets = {"camera_views": f"{cfg['views']} views, {cfg['resolution']}²",
            "sphere_rays": f"{cfg['sphere_rays']} sphere rays"}
    share = lambda v: "–" if v is None else f"{100 * v:.3f}%"
    text = ("\nThe tracer's error apart from the network's (`dmf.render.metrics.tracing_metrics`): lost = ST's hits "
            "the tracer misses (the tracer's own error); exact misses = exact ray casting's hits (libigl) that ST, or "
            "the tracer, misses (the network's error; the network's plus the tracer's); same depth = ST's hits that "
            "the tracer hits within 1e-3 × the shape's size; ratio = iterations per ray over ST's. All shares of "
            "ST's hits, or of the exact hits. Views: the orbit views above, pooled (rays that enter the bounding "
            f"sphere); sphere rays: from a sphere of {SPHERE_RAYS_RADIUS} × the box's half-diagonal towards "
            "uniform points of the box.\n")
    for name, r in results["scenes"].items():
        rows = [[sets[ray_set], names[kind], share(m["lost"]), share(m["reference_exact_misses"]),
                 share(m["exact_misses"]), share(m["same_depth"]), common.fmt(m["ratio_per_ray"])]
                for ray_set, metrics in r.get("separated", {}).items() for kind, m in metrics.items()]
        if rows:
            text += f"\n{name}:\n\n" + common.md_table(["rays", "tracer", "lost", "ST exact misses",
                                                          "tracer exact misses", "same depth", "ratio"], rows)
    return text


def plot(results: dict, first: dict, out) -> None:
    plt = common.pyplot()
    names = list(results["scenes"])
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), gridspec_kw={"width_ratios": [1.4, 1]})
    x = np.arange(len(names))
    ax = axes[0]
    for k, (kind, colour) in enumerate((("sphere", "tab:blue"), ("medial", "tab:orange"))):
        mean = np.asarray([results["scenes"][n][kind]["mean"] for n in names])
        lo = mean - np.asarray([results["scenes"][n][kind]["min"] for n in names])
        hi = np.asarray([results["scenes"][n][kind]["max"] for n in names]) - mean
        ax.bar(x + (k - 0.5) * 0.38, mean, 0.36, yerr=[lo, hi], capsize=3, color=colour, label=f"ours {kind}")
        paper = [PAPER[n][k][0] if n in PAPER else np.nan for n in names]
        ax.scatter(x + (k - 0.5) * 0.38, paper, marker="_", s=300, color="k", zorder=3,
                   label="paper" if k == 0 else None)
    ax.set_xticks(x, names, rotation=20)
    ax.set_ylabel("mean iterations per pixel")
    ax.legend(fontsize=8)
    ax.set_title("sphere vs medial tracing (bars: min–max over views)", fontsize=9)
    name0 = names[0]
    imgs = first[name0]
    # The 99th percentile: a few grazing rays at the cap would otherwise darken the whole map.
    vmax = max(float(np.percentile(imgs["sphere"]["iterations"], 99)), 1.0)
    both = np.concatenate([imgs["sphere"]["iterations"], imgs["medial"]["iterations"]], axis=1)
    im = axes[1].imshow(both, cmap="magma", vmin=0, vmax=vmax)
    axes[1].set_title(f"{name0} view 0 iterations: sphere | medial", fontsize=9)
    axes[1].axis("off")
    fig.colorbar(im, ax=axes[1], fraction=0.04)
    fig.tight_layout()
    common.save_figure(fig, out / "tracing_iterations.png")


def run(args) -> int:
    t0 = time.perf_counter()
    cfg = settings(args)
    if args.quick:
        specs = common.resolve_scenes(args.scenes, {**SCENES, **QUICK_SCENES}, ["bunny"], quick_fallback=["torus"],
                                      builtin_dir=args.models / "builtin")
    else:
        specs = common.resolve_scenes(args.scenes, SCENES, list(SCENES), builtin_dir=args.models / "builtin")
    results = {"scenes": {}, "settings": cfg,
               "paper": {k: {"sphere": {"mean": v[0][0], "min": v[0][1], "max": v[0][2]},
                             "medial": {"mean": v[1][0], "min": v[1][1], "max": v[1][2]}} for k, v in PAPER.items()}}
    first = {}
    for spec in specs:
        common.say(f"{NAME}: {spec.name} ({spec.path})")
        row, images = run_scene(spec, args, cfg)
        results["scenes"][spec.name] = row
        first[spec.name] = images
        common.say(f"{NAME}: {spec.name}: sphere {row['sphere']['mean']:.2f}, medial {row['medial']['mean']:.2f}, "
                   f"ratio {row['ratio']:.3f}, depth agreement {row['depth_agreement']:.4f}, "
                   f"tunnelling {100 * row['tunnelling']:.3f}%")
        for ray_set, metrics in row["separated"].items():
            m = metrics["medial"]
            common.say(f"{NAME}: {spec.name}: {ray_set}: medial lost {common.fmt(m['lost'], 5)}, "
                       f"same depth {common.fmt(m['same_depth'], 5)}, exact misses ST "
                       f"{common.fmt(m['reference_exact_misses'], 5)} / medial {common.fmt(m['exact_misses'], 5)}")
        # Written after every scene, so a long default run leaves its finished rows if it is stopped.
        results["complete"] = spec == specs[-1]
        plot(results, first, args.out)
        common.write_results(args.out, NAME, args, results, markdown(results, cfg), time.perf_counter() - t0)
    common.say(f"{NAME}: wrote {args.out}/results.json, results.md, tracing_iterations.png and renders/")
    return 0


def parser():
    p = common.experiment_parser(NAME, __doc__)
    p.add_argument("--quiet", action="store_true", help="no training progress bar")
    p.add_argument("--preset", default=None, choices=training.PRESETS,
                   help="training preset of the models (default: default; quick mode: quick)")
    p.add_argument("--bdf", action="store_true",
                   help="train the models with the backface head and measure backface tracing of the network")
    p.add_argument("--views", type=int, default=None, help="orbit views K (default 8, at least 8)")
    p.add_argument("--res", type=int, default=None, help="image width and height (default 160; quick 24)")
    p.add_argument("--medial-check", type=float, default=None,
                   help="also trace medial with this back-check factor (default 1.0; 0: off), reported beside it")
    p.add_argument("--sphere-rays", type=int, default=None, metavar="N",
                   help="rays from a sphere around the shape, a second ray set (default 20000; quick 256; 0: off)")
    p.add_argument("--understep", type=float, default=None,
                   help="medial step factor (default 0.95, the release's; sphere tracing takes full steps)")
    return p


if __name__ == "__main__":
    sys.exit(common.main(NAME, parser(), run))
