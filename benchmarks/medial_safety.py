"""Training for a medial field that is safe to trace: loss variants compared on what the tracer reads.

    python -m benchmarks.medial_safety [--meshes spot_2k skull_20k ...] [--preset default]
                                       [--variants symmetric overshoot4 ...] [--lbfgs-steps N | --budget-s S]
                                       [--rays 20000] [--points 5000] [--work runs/medial_safety] [--out R.json]

For each mesh (a path, or a name in ../shared/meshes) and each variant (VARIANTS: changes of the preset's loss
weights), it trains the preset with the variant in this process (`dmf.model.training.train_model_directory`),
then runs, as subprocesses, what a user would:
- `dmf eval MODEL --points P`: the field errors and the safety metric (`unsafe_outside`: sampled points outside
  whose learned medial sphere reaches into the exact solid; the p99 of the overestimate M − M*);
- `dmf compare --model MODEL --rays-from-sphere N --tracer medial --mesh MESH`, the renderer's defaults: lost,
  same depth, misses against the exact mesh of both tracers, and the medial/sphere iteration ratio on hits.

Every variant of a mesh trains the same number of LBFGS iterations (--lbfgs-steps, no wall budget), so that the
comparison does not depend on the machine's load; --budget-s trains by wall time instead (the preset's budget
is the default when neither is given). One table row per (mesh, variant); --out writes every figure as JSON.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import subprocess
import sys
import time

from dmf import atomic
from dmf.geometry import load_geometry, shared_mesh

# Each variant replaces these LossWeights fields of the preset (dmf.model.losses.medial_supervision).
VARIANTS: dict[str, dict[str, float]] = {
    "symmetric": {},
    "overshoot4": {"medial_overshoot": 4.0},
    "overshoot16": {"medial_overshoot": 16.0},
    "margin10": {"medial_margin": 0.1},
    "gradhead100": {"gradient_head": 100.0},
    "gradhead100_overshoot4": {"gradient_head": 100.0, "medial_overshoot": 4.0},
    "overshoot4_margin10": {"medial_overshoot": 4.0, "medial_margin": 0.1},
}
SAFETY_KEYS = ("sdf_mae_near", "medial_mae_inner", "medial_median_outer", "maximality_violation",
               "unsafe_outside", "unsafe_inside", "medial_overestimate_p99_outside", "medial_overestimate_max_outside")
TRACE_KEYS = ("lost", "same_depth", "reference_exact_misses", "exact_misses", "ratio_per_hit")


def mesh_path(name: str) -> pathlib.Path:
    p = pathlib.Path(name)
    return p if p.is_file() else shared_mesh(f"{name}.ply")


def train(mesh: pathlib.Path, model: pathlib.Path, preset: str, variant: dict, lbfgs_steps, budget_s, seed: int):
    from dmf.model.training import RunOptions, preset as preset_config, train_model_directory

    weights = dataclasses.replace(preset_config(preset).weights, **variant)
    overrides = {"weights": weights}
    if lbfgs_steps is not None:
        overrides["time_budget_s"] = None
    options = RunOptions(preset=preset, seed=seed, lbfgs_steps=lbfgs_steps, time_budget_s=budget_s,
                         overrides=overrides, overwrite=True, show_progress=False)
    t0 = time.perf_counter()
    outcome = train_model_directory(mesh, model, options)
    return time.perf_counter() - t0, outcome


def dmf_command(args: list[str]) -> None:
    subprocess.run([sys.executable, "-m", "dmf.cli", *args], check=True, stdout=subprocess.DEVNULL)


def measure(mesh: pathlib.Path, model: pathlib.Path, rays: int, points: int, medial_check: float) -> dict:
    dmf_command(["eval", str(model), "--points", str(points), "--resolution", "32"])
    field = json.loads((model / "eval.json").read_text())
    compare = model / f"compare_check{medial_check:g}.json"
    dmf_command(["compare", "--model", str(model), "--rays-from-sphere", str(rays), "--tracer", "medial",
                 "--mesh", str(mesh), "--medial-check", str(medial_check), "--out", str(compare)])
    traced = json.loads(compare.read_text())["metrics"]
    return {**{k: field.get(k) for k in SAFETY_KEYS}, **{k: traced.get(k) for k in TRACE_KEYS}}


def row(mesh: str, variant: str, r: dict) -> str:
    pct = lambda v: "   –   " if v is None else f"{100 * v:7.3f}"
    return (f"{mesh:<14}{variant:<22}{r['sdf_mae_near']:9.4f}{r['medial_median_outer']:9.4f}"
            f"{pct(r['unsafe_outside'])}{r['medial_overestimate_p99_outside']:9.4f}{pct(r['lost'])}{pct(r['same_depth'])}"
            f"{pct(r['reference_exact_misses'])}{pct(r['exact_misses'])}{r['ratio_per_hit']:7.3f}")


HEADER = (f"{'mesh':<14}{'variant':<22}{'sdf_near':>9}{'M+ med':>9}{'unsafe%':>8}{'over p99':>9}{'lost%':>8}"
          f"{'same%':>8}{'STmiss%':>8}{'MTmiss%':>8}{'ratio':>7}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--meshes", nargs="+", default=["spot_2k", "skull_20k"])
    p.add_argument("--preset", default="default")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    budget = p.add_mutually_exclusive_group()
    budget.add_argument("--lbfgs-steps", type=int, default=None)
    budget.add_argument("--budget-s", type=float, default=None)
    p.add_argument("--rays", type=int, default=20000)
    p.add_argument("--points", type=int, default=5000)
    p.add_argument("--medial-check", type=float, default=0.0, help="the medial tracer's back-check (default off)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--work", default="runs/medial_safety")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    work = pathlib.Path(args.work)
    results = []
    print(f"load {os.getloadavg()[0]:.1f}; preset {args.preset}; "
          f"{'lbfgs_steps ' + str(args.lbfgs_steps) if args.lbfgs_steps else 'budget ' + str(args.budget_s)}")
    print(HEADER)
    for name in args.meshes:
        mesh = mesh_path(name)
        load_geometry(mesh)  # a bad mesh fails here, before any training
        for variant in args.variants:
            model = work / f"{mesh.stem}_{args.preset}_{variant}"
            seconds, outcome = train(mesh, model, args.preset, VARIANTS[variant], args.lbfgs_steps, args.budget_s,
                                     args.seed)
            r = measure(mesh, model, args.rays, args.points, args.medial_check)
            steps = [int(res.steps_done) for res in outcome.results] if outcome.results else None
            results.append({"mesh": mesh.stem, "variant": variant, "weights": VARIANTS[variant],
                            "train_seconds": seconds, "steps_done": steps, **r})
            print(row(mesh.stem, variant, r), flush=True)
    if args.out:
        atomic.save_json(args.out, {"command": sys.argv, "preset": args.preset, "lbfgs_steps": args.lbfgs_steps,
                                    "budget_s": args.budget_s, "rays": args.rays, "points": args.points,
                                    "medial_check": args.medial_check, "load": os.getloadavg()[0],
                                    "results": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())
