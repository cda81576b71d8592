"""Iterations and misses of the tracers of `dmf.render.tracers` on the analytic scenes (docs/algorithms.md §2,
§3; docs/derivations.md D15). Issue 23 merged benchmarks.scenes_bdf_steps and benchmarks.medial_backface_steps
into this one.

    python -m benchmarks.tracer_steps [--scenes NAME ...] [--kinds KIND ...] [--rays 3000] [--seeds 0 1]
                                      [--cap 1000] [--eps 1e-4] [--start 1.6] [--spread 0.6] [--reach 3.5]
                                      [--out out/benchmarks/tracer_steps]

Rays come from `dmf.render.views.rays_toward_bounds`: from a sphere of --start × each scene's bounding radius
towards uniform points of the central --spread of its box, with t_max = --reach × that radius. Every tracer
gets the same ε, t_max and cap. A tracer that needs a medial field is skipped on a scene without an exact one
(box, gears, mountain). For each scene, ray set and tracer the table gives:
- the mean iterations per ray over all rays, as a ratio of the medial tracer's where that one ran;
- on the rays that it and sphere tracing both hit: its mean as a ratio of sphere tracing's mean, the median
  per-ray ratio, and the largest depth gap;
- its hits, the sphere-tracing hits it misses, the crossings it misses (sphere-tracing hits at |cos| > 0.05
  to the normal: a ray that passes within ε of the surface without entering it is a hit only for sphere
  tracing's ε-halo), and its hits where sphere tracing misses.
Iteration counts do not depend on the machine's load. Writes results.json and results.md and prints the table.

The merged benchmarks' settings: scenes_bdf_steps ran `--kinds sphere backface --start 1.5 --spread 1 --reach 3
--rays 2000 --seeds 0 --scenes spheres gears mountain sphere torus box`, with a hand-written tracer that had no
final Newton step. medial_backface_steps ran `--cap 400 --scenes sphere capsule torus spheres`.
"""
from __future__ import annotations

import argparse
import pathlib
import time

import jax
import numpy as np

from dmf.atomic import save_json, save_text
from dmf.fields import field_from_scene
from dmf.geometry import scenes
from dmf.render.tracers import TRACERS, Tracer, trace
from dmf.render.views import rays_toward_bounds

DEFAULT_SCENES = ("sphere", "capsule", "torus", "spheres", "box", "gears", "mountain")
DEFAULT_KINDS = ("sphere", "medial", "backface", "medial_backface")
NEEDS_MEDIAL = ("medial", "medial_backface")
CROSSING_COSINE = 0.05

_trace = jax.jit(trace)  # field and tracer are static pytrees: one compile per (scene, tracer, ray count)


def _ratio(a: float, b: float) -> float:
    return float(a / b) if b > 0 else float("nan")


def probe(name: str, kinds, rays: int, seed: int, cap: int, eps: float, start: float, spread: float,
          reach: float) -> dict:
    """{tracer kind: its row} for one scene and ray set; sphere tracing is always traced, as the reference."""
    scene = scenes.get_scene(name)
    field = field_from_scene(scene)
    kinds = ["sphere"] + [k for k in kinds if k != "sphere" and (scene.medial is not None or k not in NEEDS_MEDIAL)]
    o, d, t_max = rays_toward_bounds(scene.bounds, rays, seed, start, spread, reach)
    base = Tracer("sphere", epsilon=eps, t_max=t_max, max_iterations=cap)
    out = {k: jax.device_get(_trace(field, None, o, d, base.replace(kind=k))) for k in kinds}
    st = out["sphere"]
    st_hit, st_it, st_t = (np.asarray(v) for v in (st.hit, st.iterations, st.t))
    normal = np.asarray(field.normal(None, o + np.where(st_hit, st_t, 0.0)[:, None].astype(np.float32) * d))
    crossing = st_hit & (np.abs(np.sum(normal * np.asarray(d), axis=1)) > CROSSING_COSINE)
    medial_mean = float(np.mean(out["medial"].iterations)) if "medial" in out else None
    rows = {}
    for k, r in out.items():
        hit, it, t = (np.asarray(v) for v in (r.hit, r.iterations, r.t))
        both = hit & st_hit
        mine, theirs = it[both].astype(np.float64), st_it[both].astype(np.float64)
        per_ray = mine / np.maximum(theirs, 1.0)
        mean = float(it.mean())
        rows[k] = {
            "mean_iterations": mean,
            "over_medial": _ratio(mean, medial_mean) if medial_mean is not None else None,
            "common_hits": int(both.sum()),
            "mean_iterations_common_hits": float(mine.mean()) if both.any() else float("nan"),
            "over_sphere_common_hits": _ratio(mine.mean(), theirs.mean()) if both.any() else float("nan"),
            "median_per_ray_over_sphere": float(np.median(per_ray)) if both.any() else float("nan"),
            "max_depth_gap_common_hits": float(np.max(np.abs(t[both] - st_t[both]), initial=0.0)),
            "hits": int(hit.sum()),
            "sphere_hits_missed": int(np.sum(st_hit & ~hit)),
            "crossings": int(crossing.sum()),
            "crossings_missed": int(np.sum(crossing & ~hit)),
            "hits_sphere_missed": int(np.sum(hit & ~st_hit)),
        }
    return rows


def markdown(results: dict) -> str:
    head = ["scene", "rays (seed)", "tracer", "mean its", "÷ medial", "÷ sphere (common hits)",
            "median per-ray ÷ sphere", "hits", "sphere hits missed", "crossings missed", "hits sphere missed",
            "max depth gap"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    s = results["settings"]
    for entry in results["runs"]:
        for kind, r in entry["tracers"].items():
            over_medial = "–" if r["over_medial"] is None else f"{r['over_medial']:.3f}"
            lines.append(f"| {entry['scene']} | {s['rays']} ({entry['seed']}) | {kind} | {r['mean_iterations']:.2f} | "
                         f"{over_medial} | {r['over_sphere_common_hits']:.3f} | "
                         f"{r['median_per_ray_over_sphere']:.3f} | {r['hits']} | {r['sphere_hits_missed']} | "
                         f"{r['crossings_missed']} of {r['crossings']} | {r['hits_sphere_missed']} | "
                         f"{r['max_depth_gap_common_hits']:.1e} |")
    return ("\n".join(lines) + f"\n\nε = {s['eps']}, cap {s['cap']}, rays from {s['start']}× the bounding radius "
            f"towards the central {s['spread']} of the box, t_max = {s['reach']}× that radius.\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", nargs="+", default=list(DEFAULT_SCENES), choices=scenes.SCENE_NAMES)
    ap.add_argument("--kinds", nargs="+", default=list(DEFAULT_KINDS), choices=TRACERS,
                    help="tracers besides sphere tracing, which always runs as the reference")
    ap.add_argument("--rays", type=int, default=3000)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1], help="one ray set per seed")
    ap.add_argument("--cap", type=int, default=1000, help="iteration cap of every tracer")
    ap.add_argument("--eps", type=float, default=1e-4)
    ap.add_argument("--start", type=float, default=1.6, help="ray origins at this × the bounding radius")
    ap.add_argument("--spread", type=float, default=0.6, help="targets uniform in this central fraction of the box")
    ap.add_argument("--reach", type=float, default=3.5, help="t_max as this × the bounding radius")
    ap.add_argument("--out", default="out/benchmarks/tracer_steps")
    args = ap.parse_args(argv)
    if args.rays < 1 or args.cap < 1 or not args.start > 1 or not 0 < args.spread <= 1 or not args.reach > 0:
        ap.error("need --rays >= 1, --cap >= 1, --start > 1, 0 < --spread <= 1 and --reach > 0")
    t0 = time.perf_counter()
    settings = {k: getattr(args, k)
                for k in ("scenes", "kinds", "rays", "seeds", "cap", "eps", "start", "spread", "reach")}
    results = {"settings": settings, "runs": []}
    for name in args.scenes:
        for seed in args.seeds:
            rows = probe(name, args.kinds, args.rays, seed, args.cap, args.eps, args.start, args.spread, args.reach)
            results["runs"].append({"scene": name, "seed": seed, "tracers": rows})
            print(f"{name} ({seed}): " + ", ".join(f"{k} {r['mean_iterations']:.2f}" for k, r in rows.items()),
                  flush=True)
    results["wall_s"] = time.perf_counter() - t0
    text = markdown(results)
    out = pathlib.Path(args.out)
    save_json(out / "results.json", results)
    save_text(out / "results.md", text)
    print(text + f"wrote {out}/results.json and results.md in {results['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
