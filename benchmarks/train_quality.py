"""Quality of the trained medial field on the DMF table's scenes, against the exact ground truth.

    python -m benchmarks.train_quality [--preset default] [--scenes bunny_20k ... | MESH_PATH ...] [--budget-s 600]
                                       [--out runs/bench] [--models out/models] [--smoke]

For each scene it runs `dmf train` (as a subprocess, so each scene's wall time is that of the command a user
runs) then `dmf eval`, and prints one table row per scene plus the median over scenes. `--budget-s` stops
the main phase of a run after that many seconds of wall time (used for the fixed-budget `paper` row).
With `--models DIR` the models come from (or go into) the experiments' model cache instead, trained in
this process by `dmf.model.training.trained_model`, so `python -m experiments.tracing_iterations` run
afterwards reuses them; the wall time is then the one recorded when the cached model was trained.
Quote the machine and its load (printed) with the figures. `--smoke` (the test of the benchmark itself): the
quick preset for 30 SGD steps without LBFGS or the AO calibration, and `dmf eval` on 500 points at 32³, so that
the whole pipeline runs in seconds; its numbers say nothing of the preset.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import time

import numpy as np

from dmf import atomic
from dmf.geometry import load_geometry, shared_mesh
from dmf.model.training import trained_model

DMF_SCENES = ["armadillo_20k", "bunny_20k", "horse_20k", "lucy_20k", "mechanical1_20k", "rocker-arm"]
TARGETS = {"sdf_mae_near": 2e-3, "medial_mae_inner": 2e-2, "medial_median_outer": 5e-2, "maximality_violation": 0.02}
COLUMNS = ["sdf_mae_near", "sdf_mae_uniform", "medial_mae_inner", "medial_median_outer", "maximality_violation",
           "orthogonality_rms", "chamfer"]


SMOKE_TRAIN = ["--steps", "30", "--lbfgs-steps", "0", "--no-ao-calibration"]  # 30: the fewest that leave a surface
SMOKE_EVAL = ["--points", "500", "--resolution", "32"]


def mesh_path(scene: str) -> pathlib.Path:
    """A mesh file given as such, else ../shared/meshes/SCENE.ply."""
    p = pathlib.Path(scene)
    return p if p.is_file() else shared_mesh(f"{scene}.ply")


def run_scene(scene: str, preset: str, out: pathlib.Path, steps: int | None, budget_s: float | None, seed: int,
              smoke: bool = False) -> dict:
    mesh = mesh_path(scene)
    model = out / f"{mesh.stem}_{preset}"
    cmd = [sys.executable, "-m", "dmf.cli", "train", str(mesh), "--preset", preset, "--out", str(model),
           "--seed", str(seed), "--no-resume", "--quiet"] + (SMOKE_TRAIN if smoke else [])
    if steps is not None:
        cmd += ["--steps", str(steps)]
    if budget_s is not None:
        cmd += ["--time-budget", str(budget_s)]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True)
    train_s = time.perf_counter() - t0
    subprocess.run([sys.executable, "-m", "dmf.cli", "eval", str(model)] + (SMOKE_EVAL if smoke else []), check=True)
    metrics = json.loads((model / "eval.json").read_text())
    trained = json.loads((model / "metrics.json").read_text())
    return {"scene": mesh.stem, "train_wall_s": round(train_s, 1), "steps": trained.get("steps_done", trained["steps"]),
            **{k: metrics[k] for k in COLUMNS}}


def run_cached_scene(scene: str, preset: str, models: pathlib.Path, seed: int) -> dict:
    mesh = mesh_path(scene)
    model = trained_model(load_geometry(mesh), mesh, preset, models, seed, show_progress=False)
    subprocess.run([sys.executable, "-m", "dmf.cli", "eval", str(model.directory)], check=True)
    metrics = json.loads((model.directory / "eval.json").read_text())
    trained = json.loads((model.directory / "metrics.json").read_text())
    return {"scene": mesh.stem, "train_wall_s": trained.get("wall_s"), "steps": int(trained["final"].get("step", -1)),
            "model": str(model.directory), **{k: metrics[k] for k in COLUMNS}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="default")
    ap.add_argument("--scenes", nargs="+", default=DMF_SCENES)
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--budget-s", type=float, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="runs/bench")
    ap.add_argument("--models", default=None, help="use (and fill) this experiments model cache")
    ap.add_argument("--smoke", action="store_true", help="a seconds-long run of the pipeline (module docstring)")
    args = ap.parse_args(argv)
    if args.smoke and args.models:
        ap.error("--smoke trains through `dmf train`; it does not combine with --models")
    if args.smoke:
        args.preset = "quick"
    out = pathlib.Path(args.out)
    print(f"machine: {os.cpu_count()} CPUs; load before: {os.getloadavg()}", flush=True)
    rows = []
    for scene in args.scenes:
        if args.models:
            row = run_cached_scene(scene, args.preset, pathlib.Path(args.models), args.seed)
        else:
            row = run_scene(scene, args.preset, out, args.steps, args.budget_s, args.seed, args.smoke)
        row["load_after"] = round(os.getloadavg()[0], 2)
        rows.append(row)
        print(json.dumps(row), flush=True)
    header = ["scene", "train_wall_s", "steps"] + COLUMNS
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for r in rows:
        print("| " + " | ".join(f"{r[h]:.4g}" if isinstance(r[h], float) else str(r[h]) for h in header) + " |")
    # `dmf eval` reports None where a metric has no points (a convex mesh has no finite exterior M).
    med = {k: float(np.median(v)) if (v := [r[k] for r in rows if r[k] is not None]) else None
           for k in COLUMNS + ["train_wall_s"]}
    cell = lambda v: "None" if v is None else f"{v:.4g}"  # noqa: E731
    print(f"| median | {cell(med['train_wall_s'])} | | " + " | ".join(cell(med[k]) for k in COLUMNS) + " |")
    for k, t in TARGETS.items():
        print(f"target {k} <= {t}: " + ", ".join(
            f"{r['scene']} {'n/a' if r[k] is None else 'ok' if r[k] <= t else 'MISS'}" for r in rows))
    atomic.save_json(out / f"train_quality_{args.preset}.json", {"rows": rows, "median": med})
    return 0


if __name__ == "__main__":
    sys.exit(main())
