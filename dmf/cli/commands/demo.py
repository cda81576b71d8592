"""`dmf demo`: the main job, end to end on a built-in shape, with no file argument.

1. Ground truth: the exact fields of a torus mesh built in code (signed distance, medial field, backface
   distance) on a slice through its tube, checked against the torus's closed forms (slice.exr, slice.png).
2. Training: what `dmf train MESH --preset quick` does, with the preset's own steps (model/).
3. Quality: the four issue-13 metrics of `dmf eval` (dmf.model.evaluate) against the exact fields, on fewer
   points than `dmf eval`'s 20000 so that they take seconds.
4. Rendering: what `dmf render` does, with sphere tracing and with medial sphere tracing (EXR + PNG preview +
   stats), then the iteration comparison and the depth agreement of the two, read back from the EXRs by name;
   one figure (demo.png) with the shaded shape, both iteration maps and the learned and exact M on the slice.
"""
from __future__ import annotations

import dataclasses
import pathlib
import time

import numpy as np

from dmf.atomic import atomic_path, save_json
from dmf.cli.options import check_resolution
from dmf.errors import DmfInputError

MAJOR, MINOR = 1.0, 0.35
# The demo trains the quick preset as `dmf train --preset quick` does, with its steps (600 LBFGS iterations
# since issue 24): there is one "quick", and the renders use `dmf render`'s tracer defaults. --steps and
# --lbfgs-steps default to None, the preset's, read when the command runs: the preset's module imports JAX,
# which `dmf --help` must not wait for.
VIEW = (30.0, 35.0, 1.7)  # azimuth, elevation (degrees), distance (normalised units)
# Near-surface and uniform points (each) of the quality metrics: `dmf eval` takes 20000, whose exact M costs
# minutes on 2 cores; 1000 cost about 10 s at load 8 (2000 took 20 s) and are enough to see which targets are
# met, not to rank models (that is `dmf eval`'s job).
EVAL_POINTS = 1000
EVAL_SEED = 1  # `dmf eval`'s default: the demo's figures are those `dmf eval --points 1000` prints
# Issue 13's targets for the metrics of dmf.model.evaluate (normalised units; maximality is a fraction).
TARGETS = {"sdf_mae_near": 2e-3, "medial_mae_inner": 2e-2, "medial_median_outer": 5e-2,
           "maximality_violation": 0.02}
LABELS = {"sdf_mae_near": "SDF MAE near surface", "medial_mae_inner": "M MAE inside",
          "medial_median_outer": "M median error outside", "maximality_violation": "maximality violations"}
# demo.png: 2 rows of 3 panels, 1350 x 800 pixels (the test checks the size).
FIGURE_INCHES, FIGURE_DPI = (13.5, 8.0), 100


def register(sub) -> None:
    p = sub.add_parser("demo", help="run the main job on a built-in shape (no arguments needed)")
    p.add_argument("--out", default="demo_out", help="output folder (default demo_out)")
    p.add_argument("--res", type=int, default=96, help="slice resolution (default 96)")
    p.add_argument("--steps", type=int, default=None, help="SGD steps (default: the quick preset's)")
    p.add_argument("--lbfgs-steps", type=int, default=None, help="LBFGS steps after SGD (default: the quick preset's)")
    p.add_argument("--render-res", type=int, default=160, help="render resolution (default 160²)")
    p.set_defaults(func=run)


def builtin_torus():
    import trimesh

    from dmf.geometry.mesh import Mesh

    tm = trimesh.creation.torus(major_radius=MAJOR, minor_radius=MINOR, major_sections=128, minor_sections=48)
    return Mesh(np.asarray(tm.vertices), np.asarray(tm.faces))


def closed_form_torus(x: np.ndarray):
    """sdf and M (interior M⁻ = r; exterior M⁺ on spokes towards the axis, else inf) of the smooth torus."""
    rho = np.hypot(x[:, 0], x[:, 1])
    q = np.stack([rho - MAJOR, x[:, 2]], axis=1)
    d = np.linalg.norm(q, axis=1)
    sdf = d - MINOR
    u = q / np.maximum(d, 1e-12)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        m_out = np.where(u[:, 0] < -1e-9, (MAJOR + MINOR * u[:, 0]) / -u[:, 0], np.inf)
    return sdf, np.where(sdf < 0, MINOR, m_out)


def check_args(args) -> pathlib.Path:
    """Every argument checked before any work or any file: one line and exit 2, nothing written."""
    from dmf.atomic import check_output_dir

    given = [n for n in (args.steps, args.lbfgs_steps) if n is not None]
    if any(n < 0 for n in given) or (len(given) == 2 and sum(given) < 1):
        raise DmfInputError("--steps and --lbfgs-steps must be >= 0, and not both 0")
    check_resolution("--render-res", args.render_res)
    check_resolution("--res", args.res)
    return check_output_dir(args.out, "--out")


def run(args) -> int:
    # The library (JAX, libigl, training) is imported in the steps below, not at the top, so that `dmf --help`
    # and argument errors stay instant.
    out = check_args(args)
    t_start = time.perf_counter()
    out.mkdir(exist_ok=True)
    ground_truth, exact_slice = exact_fields_slice(args, out)
    train_and_render(args, out, ground_truth, exact_slice, t_start)
    return 0


def train_and_render(args, out: pathlib.Path, ground_truth: dict, exact_slice: dict, t_start: float) -> None:
    import json

    import trimesh

    from dmf.render.exr import read_exr

    mesh = builtin_torus()
    mesh_path = out / "torus.ply"
    with atomic_path(mesh_path, suffix=".ply") as tmp:
        trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).export(tmp)
    model = out / "model"
    steps, lbfgs_steps = quick_steps(args.steps, args.lbfgs_steps)
    print(f"\n[2/4] training the quick preset on {mesh_path} ({steps} SGD + {lbfgs_steps} LBFGS steps)")
    t0 = time.perf_counter()
    train_quick_model(mesh_path, model, steps, lbfgs_steps)
    t_train = time.perf_counter() - t0
    print(f"[3/4] measuring the learned fields against the exact ones ({EVAL_POINTS} + {EVAL_POINTS} points)")
    quality = model_quality(model, mesh_path)
    print("[4/4] rendering with sphere tracing and medial sphere tracing")
    images, stats = {}, {}
    for tracer in ("sphere", "medial"):
        exr = out / f"render_{tracer}.exr"
        render_view(model, tracer, args.render_res, exr, out / f"render_{tracer}.json", out / f"render_{tracer}.png")
        # Read back by channel name, as any user of the EXR would.
        images[tracer], _ = read_exr(exr)
        stats[tracer] = json.loads((out / f"render_{tracer}.json").read_text())
    comparison = compare_tracers(images["sphere"], images["medial"], mesh.bounds)
    learned = learned_slice(model, exact_slice)
    _plot_demo(out / "demo.png", images["sphere"], images["medial"], comparison, exact_slice, learned)
    summary = {"ground_truth": ground_truth, "train_seconds": t_train, "quality": quality, "tracers": comparison,
               "tracer_settings": {k: v for k, v in dataclasses.asdict(render_tracer(1.0)).items()
                                   if k not in ("kind", "t_max")},
               "render_stats": stats, "total_seconds": time.perf_counter() - t_start}
    save_json(out / "summary.json", summary)
    print()
    for line in side_by_side(tracing_lines(comparison), quality_lines(quality)):
        print(line)
    print("  (hit pixels: each tracer's own; depth agreement: both miss, or both hit within 1e-3 of the farthest "
          "depth; lost: sphere's hits medial misses; same depth: within 1e-3 of the torus's size)")
    print(f"  wrote {out}/render_sphere.exr, render_medial.exr, demo.png, summary.json "
          f"({summary['total_seconds']:.0f} s in all)")


def tracing_lines(comparison: dict) -> list[str]:
    s, m = comparison["sphere"], comparison["medial"]
    return ["tracer   iterations/hit pixel  (all pixels)",
            f"sphere   {s['mean_iterations_hit']:8.2f}              {s['mean_iterations_all']:8.2f}",
            f"medial   {m['mean_iterations_hit']:8.2f}              {m['mean_iterations_all']:8.2f}",
            f"medial / sphere {comparison['ratio_hit']:.2f} (target <= 0.7)",
            f"depth agreement {comparison['depth_agreement']:.4f} (target >= 0.995)",
            f"lost {_percent(comparison['lost'])} (target <= 0.1%), same depth {_percent(comparison['same_depth'])} "
            f"of sphere's hits"]


def _percent(share) -> str:
    return "–" if share is None else f"{100 * share:.2f}%"


def quality_lines(quality: dict) -> list[str]:
    lines = ["vs exact fields           value    target"]
    for key, target in TARGETS.items():
        value, met = quality["metrics"][key], quality["met"][key]
        if key == "maximality_violation":
            shown, goal = f"{100 * value:6.2f} %", f"<= {100 * target:g} %"
        else:
            shown, goal = f"{value:8.2e}", f"<= {target:.0e}"
        lines.append(f"{LABELS[key]:<24}{shown:>10}  {goal:<9} {'met' if met else 'not met'}")
    return lines


def side_by_side(left: list[str], right: list[str], gap: int = 4) -> list[str]:
    width = max(map(len, left)) + gap
    rows = max(len(left), len(right))
    pad = lambda lines: lines + [""] * (rows - len(lines))
    return [f"  {a:<{width}}{b}".rstrip() for a, b in zip(pad(left), pad(right))]


def model_quality(model: pathlib.Path, mesh_path: pathlib.Path) -> dict:
    """The four issue-13 metrics, as `dmf eval MODEL --points EVAL_POINTS` computes them (the same ground truth
    and field_metrics), without its chamfer: a 128³ marching cubes is not one of the four and costs more."""
    from dmf.geometry import load_geometry
    from dmf.model import evaluate, model_io

    t0 = time.perf_counter()
    params, _ = model_io.load_model(model)
    metrics = evaluate.field_metrics(params, evaluate.ground_truth(load_geometry(mesh_path), EVAL_POINTS, EVAL_SEED))
    values = {k: float(metrics[k]) for k in TARGETS}
    # NaN (no inner point) is not met: a comparison with NaN is False.
    return {"metrics": values, "targets": dict(TARGETS), "met": {k: bool(values[k] <= TARGETS[k]) for k in TARGETS},
            "points": EVAL_POINTS, "seed": EVAL_SEED, "counts": metrics["counts"],
            "seconds": time.perf_counter() - t0}


def learned_slice(model: pathlib.Path, exact_slice: dict) -> dict:
    """The learned Φ and M on the ground truth's slice, in mesh units (what `dmf fields MODEL` gives there)."""
    from dmf.model.model_io import fields_at, load_model

    X, Z = exact_slice["X"], exact_slice["Z"]
    params, config = load_model(model)
    pts = np.stack([X.ravel(), np.zeros(X.size), Z.ravel()], axis=1)
    f = fields_at(params, config, pts)
    return {"sdf": f["sdf"].reshape(X.shape), "medial": f["medial"].reshape(X.shape)}


def quick_steps(steps: int | None, lbfgs_steps: int | None) -> tuple[int, int]:
    """(SGD steps, LBFGS steps): the ones given, else the quick preset's."""
    from dmf.model import training

    quick = training.preset("quick")
    steps = quick.steps if steps is None else steps
    lbfgs_steps = quick.lbfgs_steps if lbfgs_steps is None else lbfgs_steps
    if steps + lbfgs_steps < 1:
        raise DmfInputError("--steps and --lbfgs-steps must be >= 0, and not both 0")
    return steps, lbfgs_steps


def train_quick_model(mesh_path: pathlib.Path, model: pathlib.Path, steps: int, lbfgs_steps: int, seed: int = 0) -> None:
    """What `dmf train MESH --preset quick --steps S --lbfgs-steps L --out MODEL --overwrite --no-ao-calibration`
    does (its library function): the demo's model is always trained afresh."""
    from dmf.model.training import RunOptions, train_model_directory

    train_model_directory(mesh_path, model, RunOptions(preset="quick", seed=seed, steps=steps, lbfgs_steps=lbfgs_steps,
                                                       overwrite=True))


def render_view(model: pathlib.Path, kind: str, res: int, exr: pathlib.Path, stats_path: pathlib.Path,
                preview: pathlib.Path) -> dict:
    """What `dmf render --model MODEL --tracer KIND --res RES --view 30 35 1.7 --out EXR --stats S --preview P`
    does (its library function); the render's stats."""
    from dmf.apps.render_files import RenderFiles, render_to_files
    from dmf.apps.sources import framed_orbit, load_field_source
    from dmf.cli import options as defaults

    source = load_field_source(model=str(model))
    camera, t_max = framed_orbit(source, *VIEW, width=res, height=res)
    tracer = render_tracer(float(t_max)).replace(kind=kind)
    return render_to_files(source, camera, tracer, RenderFiles(exr, preview, stats_path), defaults.CHUNK)


def render_tracer(t_max: float):
    """`dmf render`'s tracer: its defaults (every medial setting the library's), for both kinds, so that the
    two share ε, the iteration cap, t_max and the rays."""
    from dmf.cli import options as defaults
    from dmf.render.tracers import Tracer

    return Tracer("sphere", epsilon=defaults.EPSILON, t_max=t_max, max_iterations=defaults.MAX_ITERATIONS,
                  understep=defaults.UNDERSTEP)


def compare_tracers(sphere: dict, medial: dict, bounds) -> dict:
    """Iterations of both tracers, their depth agreement, and lost and same depth (`dmf.render.metrics`: the
    sphere tracer's hits that medial tracing misses, and hits within 1e-3 of the shape's size, the largest
    extent of `bounds`), from EXR channels looked up by name.

    The depth tolerance is 1e-3 of the farthest sphere-traced depth (at least 1e-3): the EXRs' Z is in mesh
    units, so an absolute tolerance would depend on the mesh's size."""
    from dmf.render.metrics import depth_agreement, lost_share, same_depth_share, same_depth_tolerance

    out = {}
    for name, img in (("sphere", sphere), ("medial", medial)):
        hit = img["trace.hit"] > 0.5
        it = img["trace.iterations"]
        out[name] = {"mean_iterations_hit": float(it[hit].mean()) if hit.any() else float("nan"),
                     "mean_iterations_all": float(it.mean()), "hit_fraction": float(hit.mean())}
    hs, hm = sphere["trace.hit"] > 0.5, medial["trace.hit"] > 0.5
    tolerance = 1e-3 * max(1.0, float(np.max(sphere["Z"][hs], initial=1.0)))
    out["depth_agreement"] = depth_agreement(hs, sphere["Z"], hm, medial["Z"], tolerance)
    out["same_depth_tolerance"] = same_depth_tolerance(bounds)
    out["lost"] = lost_share(hs, hm)
    out["same_depth"] = same_depth_share(hs, sphere["Z"], hm, medial["Z"], out["same_depth_tolerance"])
    out["ratio_hit"] = out["medial"]["mean_iterations_hit"] / out["sphere"]["mean_iterations_hit"]
    return out


def _plot_demo(path, sphere, medial, comparison, exact_slice, learned):
    """demo.png, 2 x 3 panels: the shaded shape and both iteration maps (one colour scale), then on the slice
    y = 0 the learned M, the exact M (one colour scale, Φ = 0 of each drawn) and their difference."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    fig, axes = plt.subplots(2, 3, figsize=FIGURE_INCHES, constrained_layout=True)
    rgb = np.stack([medial["R"], medial["G"], medial["B"]], axis=-1)
    # The EXR's RGB is linear; the background (alpha 0) is shown white.
    shaded = np.clip(rgb, 0, 1) ** (1 / 2.2)
    alpha = medial["A"][..., None] if "A" in medial else 1.0
    axes[0, 0].imshow(shaded * alpha + (1 - alpha))
    axes[0, 0].set_title("learned torus (medial tracing, shaded)")
    # One scale for both maps, from the sphere tracer's (larger) counts, so that the colours compare.
    vmax = float(max(np.percentile(sphere["trace.iterations"], 99), 1))
    for ax, img, name in ((axes[0, 1], sphere, "sphere"), (axes[0, 2], medial, "medial")):
        im = ax.imshow(img["trace.iterations"], cmap="magma", vmin=0, vmax=vmax)
        ax.set_title(f"{name} tracing: {comparison[name]['mean_iterations_hit']:.2f} iterations/hit px")
    fig.colorbar(im, ax=axes[0, 1:], shrink=0.85, label="iterations")
    for ax in axes[0]:
        ax.set_axis_off()

    X, Z = exact_slice["X"], exact_slice["Z"]
    extent = (X.min(), X.max(), Z.min(), Z.max())
    m_exact = np.where(np.isfinite(exact_slice["medial"]), exact_slice["medial"], np.nan)
    for ax, m, sdf, title in ((axes[1, 0], learned["medial"], learned["sdf"], "learned M on y = 0 (line: its Φ = 0)"),
                              (axes[1, 1], m_exact, exact_slice["sdf"], "exact M (white: unbounded)")):
        im = ax.imshow(m, extent=extent, cmap="viridis", vmin=0.0, vmax=1.5)
        ax.contour(X, Z, sdf, levels=[0], colors="w", linewidths=1.0)
        ax.set_title(title)
    fig.colorbar(im, ax=axes[1, :2], shrink=0.85, label="M (mesh units)")
    err = np.abs(learned["medial"] - m_exact)
    im = axes[1, 2].imshow(np.clip(err, 1e-3, None), extent=extent, cmap="magma", norm=LogNorm(1e-3, 1.0))
    axes[1, 2].contour(X, Z, exact_slice["sdf"], levels=[0], colors="w", linewidths=1.0)
    axes[1, 2].set_title("|learned M − exact M|")
    fig.colorbar(im, ax=axes[1, 2], shrink=0.85)
    for ax in axes[1]:
        ax.set_xlabel("x")
    axes[1, 0].set_ylabel("z")
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=FIGURE_DPI)
    plt.close(fig)


def exact_fields_slice(args, out: pathlib.Path) -> tuple[dict, dict]:
    """(summary, slice arrays X, Z, sdf, medial): the exact fields on the slice y = 0, checked and written."""
    from tqdm import tqdm

    from dmf.geometry.exact import ExactMesh
    from dmf.render.exr import write_exr

    mesh = builtin_torus()
    exact = ExactMesh(mesh)
    # The x-z half-plane slice cuts the tube in two discs: interior, hole and outside are all on it.
    n = args.res
    xs = np.linspace(-1.6, 1.6, n)
    zs = np.linspace(-0.8, 0.8, n // 2)
    X, Z = np.meshgrid(xs, zs[::-1])
    pts = np.stack([X.ravel(), np.zeros(X.size), Z.ravel()], axis=1)

    t0 = time.perf_counter()
    sdf, _, _ = exact.signed_distance(pts)
    t_sdf = time.perf_counter() - t0
    t0 = time.perf_counter()
    with tqdm(total=len(pts), desc="medial field", unit="pt") as bar:
        medial, _, _ = exact.medial_field(pts, progress=bar.update)
    t_medial = time.perf_counter() - t0
    t0 = time.perf_counter()
    bdf = exact.backface_distance(pts, sdf=sdf)
    t_bdf = time.perf_counter() - t0

    sdf_true, m_true = closed_form_torus(pts)
    inside = sdf < -0.01
    steep_out = (sdf > 0.01) & np.isfinite(m_true) & (m_true < 1.1)
    summary = {
        "shape": f"torus R={MAJOR} r={MINOR}, {len(mesh.faces)} faces (built in code)",
        "slice": {"plane": "y = 0", "resolution": [int(X.shape[1]), int(X.shape[0])]},
        "sdf_max_error_vs_closed_form": float(np.max(np.abs(sdf - sdf_true))),
        "medial_inner_p95_error": float(np.percentile(np.abs(medial[inside] - MINOR), 95)),
        "medial_outer_median_error_steep_spokes": float(np.median(np.abs(medial[steep_out] - m_true[steep_out]))),
        "bdf_ge_sdf_outside": bool(np.all(bdf[sdf > 0] >= sdf[sdf > 0] - 1e-12)),
        "bdf_eq_sdf_inside": bool(np.array_equal(bdf[sdf < 0], sdf[sdf < 0])),
        "seconds": {"sdf": t_sdf, "medial": t_medial, "bdf": t_bdf},
        "points": int(len(pts)),
    }
    img = lambda a: a.reshape(X.shape)
    finite_m = np.where(np.isfinite(medial), medial, -1.0)  # EXR viewers choke on inf; -1 marks unbounded
    write_exr(
        out / "slice.exr",
        {"sdf": img(sdf), "medial": img(finite_m), "bdf": img(bdf), "P.X": X, "P.Z": Z},
        metadata={"source": summary["shape"], "slice": "y=0", "note": "medial = -1 where the spoke is unbounded"},
    )
    _plot(out / "slice.png", X, Z, img(sdf), img(medial), img(bdf))
    print(f"[1/4] dmf demo: exact fields of a {summary['shape']} on a {X.shape[1]}x{X.shape[0]} slice")
    print(f"  sdf max error vs closed form      {summary['sdf_max_error_vs_closed_form']:.2e}")
    print(f"  interior M p95 error (M⁻ = r)      {summary['medial_inner_p95_error']:.2e}")
    print(f"  exterior M median error (to axis)  {summary['medial_outer_median_error_steep_spokes']:.2e}")
    print(f"  BDF = SDF inside, BDF >= SDF outside: {summary['bdf_eq_sdf_inside'] and summary['bdf_ge_sdf_outside']}")
    print(f"  times: sdf {t_sdf:.2f}s, medial {t_medial:.2f}s, bdf {t_bdf:.2f}s")
    print(f"  wrote {out / 'slice.exr'}, {out / 'slice.png'}")
    return summary, {"X": X, "Z": Z, "sdf": img(sdf), "medial": img(medial)}


def _plot(path, X, Z, sdf, medial, bdf):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.2), constrained_layout=True)
    extent = (X.min(), X.max(), Z.min(), Z.max())
    m = np.where(np.isfinite(medial), medial, np.nan)
    for ax, data, title, cmap in (
        (axes[0], sdf, "signed distance Φ", "RdBu_r"),
        (axes[1], m, "medial field M (white: unbounded)", "viridis"),
        (axes[2], bdf - sdf, "b − Φ: the backface step's gain", "magma"),
    ):
        if cmap == "RdBu_r":
            kw = {"vmin": -np.nanmax(np.abs(data)), "vmax": np.nanmax(np.abs(data))}
        else:
            kw = {"vmin": 0.0, "vmax": 1.5 if cmap == "viridis" else float(np.nanmax(data))}
        im = ax.imshow(data, extent=extent, cmap=cmap, **kw)
        ax.contour(X, Z, sdf, levels=[0], colors="k", linewidths=0.8)
        ax.set_title(title)
        ax.set_xlabel("x")
        fig.colorbar(im, ax=ax, shrink=0.85)
    axes[0].set_ylabel("z")
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
