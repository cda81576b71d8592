"""The BDF paper's table: ST time per frame and RT, ET, BDF as % of ST, at caps 32 and 1000, shadows off/on.

    python -m experiments.bdf_table [--quick] [--scenes NAMES_OR_MESH_PATHS ...] [--out DIR] [--res N]
                                    [--repeats R] [--grid N] [--frame-time]

Scenes: Spheres, Gears, Mountain (analytic `dmf.geometry.scenes`, their exact or conservative BDFs) and Bunny mesh,
Skull mesh (discrete N³ SDF grid and the conservatively corrected BDF grid, `dmf.fields.grids.mesh_grids`, from
bunny_20k and skull_20k; grids are cached under --models/grids). Any mesh path also works.

Tracers: ST (sphere), RT (relaxed, ω = 1.6), ET (enhanced, ω = 0.88), ART (auto-relaxed, Bán & Valasek 2023,
β = 0.3; not in the paper's table), BDF (backface), ε = 1e-4. Each
(scene, tracer, cap, shadows) is compiled once (`jax.jit` of `dmf.render.render_rays`, the full per-pixel
render: marching, Newton refinement, normal, shading, and with shadows a second trace towards the light),
then timed over --repeats frames at a fixed resolution, the four tracers of a (cap, shadows) group in
interleaved rounds so that a changing load hits them alike; we quote the median time per frame (seconds) and the
mean iterations per pixel (primary + shadow rays). RT/ET/BDF are given as % of ST's time and iterations.
`agreement` (`dmf.render.metrics.depth_agreement`) is the fraction of pixels where the tracer and ST both miss or both hit within 1e-3 in depth.
Target: BDF ≤ 80% of ST's time and ≤ 70% of its iterations on every scene (paper: 71–91% in time).

--frame-time (the probe of benchmarks.bdf_frame_time, which issue 23 folded in here): ST and BDF only, cap
1000, no shadows, the analytic scenes by default. Fewer compiles, and the two frames alternate round by round,
so the BDF/ST time and iteration ratios come quickly and a changing load hits both alike.
"""
from __future__ import annotations

import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from dmf import atomic
from dmf.fields import field_from_scene, grids
from dmf.fields.grids import field_from_grid
from dmf.geometry import scenes
from dmf.geometry.exact import ExactMesh
from dmf.geometry.mesh import load_normalized_mesh
from dmf.render import default_light, render_rays
from dmf.render.camera import camera_rays
from dmf.render.exr import write_preview_png, write_render_exr
from dmf.render.metrics import depth_agreement
from dmf.render.tracers import Tracer
from dmf.render.views import framed_views, images_of, numpy_outputs
from experiments import common

NAME = "bdf_table"
ANALYTIC = ("spheres", "gears", "mountain")
MESH_SCENES = {"bunny": "bunny_20k.ply", "skull": "skull_20k.ply"}
QUICK_MESH_SCENES = {"bunny": "bunny_2k.ply"}
LABELS = {"spheres": "Spheres", "gears": "Gears", "mountain": "Mountain", "bunny": "Bunny mesh", "skull": "Skull mesh"}
TRACERS = {"ST": "sphere", "RT": "relaxed", "ET": "enhanced", "ART": "auto_relaxed", "BDF": "backface"}
COMPARED = ("RT", "ET", "ART", "BDF")  # each as % of ST
FRAME_TIME = {"tracers": ["ST", "BDF"], "caps": [1000], "shadows": [False]}
CAPS = (32, 1000)
EPSILON = 1e-4
# docs/algorithms.md §6: (ST s, RT %, ET %, BDF %) without and with shadows.
PAPER = {
    ("spheres", 32): ((0.43, 105, 109, 86), (0.66, 105, 114, 85)),
    ("spheres", 1000): ((0.77, 92, 93, 77), (1.14, 87, 89, 75)),
    ("gears", 32): ((0.28, 104, 104, 89), (0.39, 103, 105, 87)),
    ("gears", 1000): ((0.37, 92, 89, 86), (0.5, 90, 90, 84)),
    ("mountain", 32): ((0.36, 100, 106, 78), (0.55, 93, 104, 75)),
    ("mountain", 1000): ((0.49, 86, 96, 71), (0.67, 84, 96, 72)),
    ("bunny", 32): ((0.25, 100, 100, 88), (0.33, 101, 102, 86)),
    ("bunny", 1000): ((0.32, 92, 86, 86), (0.39, 92, 90, 85)),
    ("skull", 32): ((0.23, 104, 104, 91), (0.31, 106, 106, 90)),
    ("skull", 1000): ((0.45, 84, 82, 89), (0.51, 88, 94, 90)),
}


def settings(args) -> dict:
    # Quick mode drops the shadow columns: each (tracer, cap, shadows) is its own compile, and compiles dominate.
    quick = {"resolution": 32, "repeats": 3, "grid": 24, "caps": list(CAPS), "shadows": [False]}
    full = {"resolution": 256, "repeats": 5, "grid": 64, "caps": list(CAPS), "shadows": [False, True]}
    cfg = dict(quick if args.quick else full, tracers=list(TRACERS))
    if args.frame_time:
        cfg.update(FRAME_TIME)
    for k in ("resolution", "repeats", "grid"):
        v = getattr(args, k if k != "resolution" else "res")
        if v is not None:
            cfg[k] = int(v)
    return cfg


def mesh_source(spec, cfg, args):
    """(field, params, bounds) of a mesh scene: SDF + corrected BDF grids, cached by mesh hash and N."""
    n = cfg["grid"]
    mesh, _ = load_normalized_mesh(spec.path)
    # The key holds dmf/fields/grids.py's own hash: a changed correction algorithm must not reuse old grids.
    code = common.file_sha256(grids.__file__)[:8]
    cache = args.models / "grids" / f"{common.file_sha256(spec.path)[:12]}-n{n}-{code}.npz"
    if cache.is_file():
        g = atomic.load_npz(cache)
        common.say(f"using the cached grids {cache}")
        info = {"cached": True}
    else:
        common.say(f"building {n}³ SDF and corrected BDF grids of {spec.path} ({len(mesh.faces)} faces)")
        grid, info = grids.mesh_grids(ExactMesh(mesh), n, correct=True, progress=True)
        g = {k: np.asarray(getattr(grid, k)) for k in ("sdf", "bdf", "lo", "hi")}
        atomic.save_npz(cache, g)
        info = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in info.items()}
    arrays = {k: jnp.asarray(g[k], jnp.float32) for k in ("sdf", "bdf", "lo", "hi")}
    params = grids.with_stacked_bdf(grids.Grid(**arrays))
    lo, hi = mesh.bounds
    return field_from_grid("bdf"), params, (lo, hi), info


def scene_source(spec, cfg, args):
    if spec.path is None:
        scene = scenes.get_scene(spec.name)
        return field_from_scene(scene), None, scene.bounds, {}
    return mesh_source(spec, cfg, args)


def time_configs(field, params, origins, directions, tracers: dict, light, shadows: bool, repeats: int) -> dict:
    """{label: (median seconds per frame, compile seconds, outputs)} of the jitted full render of these rays
    for each tracer. The frames are timed in interleaved rounds (one frame of each tracer per round), so a
    load that changes during the run shifts every tracer alike instead of whichever ran at that moment."""
    o, d = jnp.asarray(origins, jnp.float32), jnp.asarray(directions, jnp.float32)
    fn = jax.jit(render_rays, static_argnames=("shadows", "chunk_size"))
    compiled, compile_s, outs = {}, {}, {}
    for label, tracer in tracers.items():
        t0 = time.perf_counter()
        compiled[label] = fn.lower(field, params, o, d, tracer, light, shadows=shadows, chunk_size=len(o)).compile()
        compile_s[label] = time.perf_counter() - t0
        outs[label] = jax.block_until_ready(compiled[label](field, params, o, d, tracer, light))  # warm
    times = {label: [] for label in tracers}
    for _ in range(repeats):
        for label, tracer in tracers.items():
            t0 = time.perf_counter()
            jax.block_until_ready(compiled[label](field, params, o, d, tracer, light))
            times[label].append(time.perf_counter() - t0)
    return {label: (float(np.median(times[label])), compile_s[label],
                    numpy_outputs(outs[label])) for label in tracers}


def run_scene(spec, cfg, args) -> dict:
    field, params, bounds, info = scene_source(spec, cfg, args)
    cams, centre, distance = framed_views(bounds, 1, cfg["resolution"])
    cam = cams[0]
    origins, directions = (np.asarray(a) for a in camera_rays(cam))
    radius = float(np.linalg.norm(np.subtract(bounds[1], bounds[0]))) / 2
    light = default_light(cam)
    rows = {}
    groups = [(cap, shadows) for cap in cfg["caps"] for shadows in cfg["shadows"]]
    timed = {}
    for cap, shadows in common.progress(groups, f"{spec.name} (cap, shadows) groups"):
        tracers = {label: Tracer(kind, epsilon=EPSILON, t_max=distance + 2 * radius, max_iterations=cap)
                   for label, kind in TRACERS.items() if label in cfg["tracers"]}
        for label, value in time_configs(field, params, origins, directions, tracers, light, shadows,
                                         cfg["repeats"]).items():
            timed[(cap, shadows, label)] = value
    for (cap, shadows, label), (seconds, compile_s, out) in timed.items():
        iters = out["iterations"].astype(np.float64)
        if shadows:
            iters = iters + out["shadow_iterations"]
        rows[(cap, shadows, label)] = {"seconds": seconds, "compile_s": round(compile_s, 3),
                                       "iterations": float(iters.mean()),
                                       "primary_iterations": float(out["iterations"].mean()),
                                       "hit_fraction": float(out["hit"].mean()), "out": out}
        if cap == max(cfg["caps"]):
            images = images_of(out, cam)
            meta = {"camera": cam.as_dict(), "tracer": TRACERS[label], "cap": cap, "shadows": shadows,
                    "scene": spec.name, "units": "field units (normalised for meshes)"}
            stem = f"{spec.name}_{label}_cap{cap}{'_shadows' if shadows else ''}"
            write_render_exr(args.out / "renders" / f"{stem}.exr", images, meta)
            if label == "BDF":
                write_preview_png(args.out / "renders" / f"{stem}.png", images["rgb"], images["alpha"])
    table = {}
    for cap in cfg["caps"]:
        for shadows in cfg["shadows"]:
            st = rows[(cap, shadows, "ST")]
            entry = {"ST": {"seconds": st["seconds"], "iterations": st["iterations"], "compile_s": st["compile_s"],
                            "hit_fraction": st["hit_fraction"]}}
            for label in compared(cfg):
                r = rows[(cap, shadows, label)]
                entry[label] = {"seconds": r["seconds"], "iterations": r["iterations"], "compile_s": r["compile_s"],
                                "time_percent": 100 * r["seconds"] / st["seconds"],
                                "iterations_percent": 100 * r["iterations"] / st["iterations"],
                                "hit_fraction": r["hit_fraction"],
                                "agreement": depth_agreement(st["out"]["hit"], st["out"]["depth"],
                                                             r["out"]["hit"], r["out"]["depth"])}
            table[f"cap{cap}_{'shadows' if shadows else 'noshadows'}"] = entry
    return {"label": LABELS.get(spec.name, spec.name), "table": table, "source": str(spec.path or "analytic"),
            "grid": cfg["grid"] if spec.path is not None else None, "grid_info": info}


def compared(cfg: dict) -> list[str]:
    """The tracers given as % of ST, in the table's order."""
    return [k for k in COMPARED if k in cfg["tracers"]]


def targets_met(row: dict) -> bool:
    return all(e["BDF"]["time_percent"] <= 80 and e["BDF"]["iterations_percent"] <= 70 for e in row["table"].values())


def _table_rows(results: dict, cfg: dict, st_cell, percent_key: str, last_cell) -> list[list]:
    """One row per (scene, cap): ST's value and RT/ET/BDF as % of ST, shadows off then on, then `last_cell`."""
    rows, others = [], compared(cfg)
    for name, r in results["scenes"].items():
        for cap in cfg["caps"]:
            cells = [r["label"], cap]
            for shadows in ("noshadows", "shadows"):
                e = r["table"].get(f"cap{cap}_{shadows}")
                if e is None:
                    cells += ["–"] * (1 + len(others))
                    continue
                cells.append(st_cell(e["ST"]))
                cells += [f"{e[k][percent_key]:.0f}%" for k in others]
            cells.append(last_cell(name, cap, r))
            rows.append(cells)
    return rows


def markdown(results: dict, cfg: dict) -> str:
    out, others = [], compared(cfg)

    def paper_cell(name, cap, r):
        paper = PAPER.get((name, cap))
        return " / ".join(f"{p[0]} {p[1]}% {p[2]}% {p[3]}%" for p in paper) if paper else "–"

    def agreement_cell(name, cap, r):
        e = r["table"][f"cap{cap}_noshadows"]
        return " ".join(f"{e[k]['agreement']:.4f}" for k in others)

    rows = _table_rows(results, cfg, lambda st: f"{st['seconds']:.4f}", "time_percent", paper_cell)
    out.append(f"### Time per frame: ST (s) and {', '.join(others)} as % of ST\n\n")
    out.append(common.md_table(["scene", "cap", "ST", *others, "ST (shadows)", *others,
                                "paper ST RT ET BDF (no shadows / shadows)"], rows))
    rows = _table_rows(results, cfg, lambda st: f"{st['iterations']:.2f}", "iterations_percent", agreement_cell)
    out.append(f"\n### Mean iterations per pixel: ST and {', '.join(others)} as % of ST\n\n")
    out.append(common.md_table(["scene", "cap", "ST", *others, "ST (shadows)", *others,
                                f"agreement with ST ({' '.join(others)})"], rows))
    met = {r["label"]: targets_met(r) for r in results["scenes"].values()}
    out.append(f"\nMedian over {cfg['repeats']} warm frames at {cfg['resolution']}² (one orbit view, azimuth 30°, "
               f"elevation 20°), ε = {EPSILON}; mesh scenes use {cfg['grid']}³ grids (BDF: conservatively corrected). "
               "Paper times are GPU milliseconds-scale frames on their hardware: compare the percentages, not the "
               f"seconds. Target (BDF ≤ 80% time and ≤ 70% iterations in every column) met: "
               + ", ".join(f"{k} {'yes' if v else 'no'}" for k, v in met.items()) + ".\n")
    return "".join(out)


def plot(results: dict, out) -> None:
    plt = common.pyplot()
    names = list(results["scenes"])
    caps, others = results["settings"]["caps"], compared(results["settings"])
    width = 0.8 / len(others)
    fig, axes = plt.subplots(1, len(caps), figsize=(6 * len(caps), 3.8), sharey=True, squeeze=False)
    for ax, cap in zip(axes[0], caps):
        x = np.arange(len(names))
        for k, label in enumerate(others):
            vals = [results["scenes"][n]["table"][f"cap{cap}_noshadows"][label]["time_percent"] for n in names]
            ax.bar(x + (k - (len(others) - 1) / 2) * width, vals, 0.95 * width, label=f"ours {label}")
        paper = [PAPER[(n, cap)][0][3] if (n, cap) in PAPER else np.nan for n in names]
        ax.scatter(x + 0.3, paper, marker="_", s=250, color="k", zorder=3, label="paper BDF")
        ax.axhline(100, color="grey", lw=0.8)
        ax.axhline(80, color="tab:red", lw=0.8, ls="--", label="target BDF 80%")
        ax.set_xticks(x, [results["scenes"][n]["label"] for n in names], rotation=15)
        ax.set_title(f"time as % of ST, cap {cap}, no shadows", fontsize=9)
    axes[0, 0].set_ylabel("% of ST time per frame")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    common.save_figure(fig, out / "bdf_table.png")


def run(args) -> int:
    t0 = time.perf_counter()
    cfg = settings(args)
    if cfg["resolution"] < 8 or cfg["repeats"] < 1 or cfg["grid"] < 8:
        raise common.DmfInputError("--res must be >= 8, --repeats >= 1 and --grid >= 8")
    known = {**MESH_SCENES, **(QUICK_MESH_SCENES if args.quick else {})}
    default = ["spheres", "bunny"] if args.quick else list(ANALYTIC) + list(MESH_SCENES)
    if args.frame_time:
        default = ["spheres"] if args.quick else list(ANALYTIC)
    specs = common.resolve_scenes(args.scenes, known, default, analytic=ANALYTIC,
                                  builtin_dir=args.models / "builtin")
    results = {"scenes": {}, "settings": cfg,
               "paper": {f"{k[0]}_cap{k[1]}": {"noshadows": dict(zip(("ST_s", "RT_%", "ET_%", "BDF_%"), v[0])),
                                               "shadows": dict(zip(("ST_s", "RT_%", "ET_%", "BDF_%"), v[1]))}
                         for k, v in PAPER.items()}}
    for spec in specs:
        common.say(f"{NAME}: {spec.name}")
        row = run_scene(spec, cfg, args)
        results["scenes"][spec.name] = row
        e = row["table"][f"cap{max(cfg['caps'])}_noshadows"]
        common.say(f"{NAME}: {spec.name}: ST {e['ST']['seconds'] * 1e3:.1f} ms, BDF {e['BDF']['time_percent']:.0f}% "
                   f"time, {e['BDF']['iterations_percent']:.0f}% iterations (cap {max(cfg['caps'])}, no shadows)")
        # Written after every scene, so a long default run leaves its finished rows if it is stopped.
        results["complete"] = spec == specs[-1]
        plot(results, args.out)
        common.write_results(args.out, NAME, args, results, markdown(results, cfg), time.perf_counter() - t0)
    common.say(f"{NAME}: wrote {args.out}/results.json, results.md, bdf_table.png and renders/")
    return 0


def parser():
    p = common.experiment_parser(NAME, __doc__)
    p.add_argument("--res", type=int, default=None, help="image width and height (default 256; quick 32)")
    p.add_argument("--repeats", type=int, default=None, help="timed frames per configuration (default 5; quick 3)")
    p.add_argument("--grid", type=int, default=None, help="mesh grid resolution N³ (default 64; quick 24)")
    p.add_argument("--frame-time", action="store_true",
                   help="ST and BDF only, cap 1000, no shadows; default scenes the analytic ones")
    return p


if __name__ == "__main__":
    sys.exit(common.main(NAME, parser(), run))
