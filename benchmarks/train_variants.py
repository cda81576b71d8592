"""Ablation of the `default` training preset: named variants trained for the same wall-time budget.

    python -m benchmarks.train_variants VARIANT [VARIANT ...] [--scene bunny_20k] [--budget-s 240]
                                        [--iterations N] [--out runs/variants]

Every variant trains on the same cached pools (built once per scene and pool configuration) and is scored
by `dmf.model.evaluate.field_metrics` against one cached ground truth (the `dmf eval` points, without the
chamfer), so that rows differ only by the variant. One JSON row per variant is printed and appended to
OUT/variants.jsonl. Run variants one after another on an otherwise idle machine: the budget is wall time.
With --iterations N every variant runs exactly N LBFGS iterations instead (no wall budget): quality per
iteration, which a loaded machine does not change; combine it with benchmarks.train_step's cost per iteration.

The variants are the ones BUILD_NOTES.md reports; `committed` is the preset as it is in dmf/model/training/config.py.
"""
from __future__ import annotations

import argparse
import dataclasses as dc
import hashlib
import json
import os
import pathlib
import sys
import time

from dmf import atomic
from dmf.geometry import load_geometry, shared_mesh
from dmf.model import evaluate, training


def _weights(**kw):
    return lambda c: dc.replace(c, weights=dc.replace(c.weights, **kw))


def _chain(*fns):
    def apply(c):
        for fn in fns:
            c = fn(c)
        return c
    return apply


def _fields(**kw):
    return lambda c: dc.replace(c, **kw)


def _network(**kw):
    return lambda c: dc.replace(c, network=dc.replace(c.network, **kw))


# The committed preset's departures, undone one at a time, and the alternatives that were measured.
_PREVIOUS = _chain(_weights(medial_outer=10.0), _fields(surface_batch=2048, volume_batch=2048,
                                                        outer_target_clip=None))
VARIANTS = {
    "committed": lambda c: c,
    # issue 13: the LBFGS line search (benchmarks.train_step measured evaluations per iteration on one batch)
    "lbfgs_zoom": _fields(lbfgs_linesearch="zoom", lbfgs_linesearch_init="increase"),
    "lbfgs_backtracking_max": _fields(lbfgs_linesearch="backtracking", lbfgs_linesearch_init="max"),
    "lbfgs_zoom_max": _fields(lbfgs_linesearch="zoom", lbfgs_linesearch_init="max"),
    "previous": _PREVIOUS,  # the preset before: outer weight 10, batches 2048, targets up to the cap
    "outer_weight_10": _weights(medial_outer=10.0),
    "no_target_clip": _fields(outer_target_clip=None),
    "batches_2048": _fields(surface_batch=2048, volume_batch=2048),
    "inner_weight_3000": _weights(medial_inner=3000.0),
    "medial_batch_4096": _chain(_weights(medial_inner=3000.0), _fields(medial_batch=4096)),
    "log_scale_1": _weights(outer_relative_scale=1.0),
    "head_depth_2": _network(head_depth=2),
    "width_192": _network(width=192),
    "fourier_sigma_4": _network(fourier_sigma=4.0),
    # issue 13's levers
    "lbfgs_batch_scale_1": _fields(lbfgs_batch_scale=1),
    "grid_2x16": _network(grid_levels=2, grid_base=16, grid_features=4),
    "grid_3x16": _network(grid_levels=3, grid_base=16, grid_features=4),
    "grid_3x16_width64": _network(grid_levels=3, grid_base=16, grid_features=2, width=64),
}


def _pool_key(config) -> str:
    d = config.as_dict()
    keep = {k: d[k] for k in d if k.startswith("pool_") or k in (
        "noise_sigmas", "uniform_fraction", "medial_sigmas", "medial_uniform_fraction", "box_pad",
        "outer_target_clip")}
    keep["exterior_cap"] = d["network"]["exterior_cap"]
    return hashlib.sha256(json.dumps(keep, sort_keys=True).encode()).hexdigest()[:10]


def _cached(path: pathlib.Path, build, keys=None):
    """The arrays cached at path, or build() saved there. keys: the arrays the cache must hold; a cache of
    another layout (one written before `Pools` gained `volume_bdf`, say) is rebuilt."""
    if path.is_file():
        arrays = dict(atomic.load_npz(path))
        if keys is None or set(arrays) == set(keys):
            return arrays
    arrays = build()
    atomic.save_npz(path, arrays)
    return arrays


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("variants", nargs="+", choices=sorted(VARIANTS))
    ap.add_argument("--scene", default="bunny_20k")
    ap.add_argument("--budget-s", type=float, default=240.0)
    ap.add_argument("--iterations", type=int, default=None,
                    help="exactly this many LBFGS iterations per variant, no wall budget (load-independent)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="runs/variants")
    args = ap.parse_args(argv)
    mesh = shared_mesh(f"{args.scene}.ply")
    if not mesh.is_file():
        print(f"train_variants: {mesh} not found (../shared/meshes is needed)", file=sys.stderr)
        return 2
    out = pathlib.Path(args.out)
    geometry = load_geometry(mesh)
    truth = _cached(out / f"truth_{args.scene}.npz", lambda: evaluate.ground_truth(geometry))
    print(f"machine: {os.cpu_count()} CPUs; load before: {os.getloadavg()}", flush=True)
    for name in args.variants:
        config = VARIANTS[name](training.preset("default"))
        if args.iterations is not None:
            config = dc.replace(config, lbfgs_steps=args.iterations, time_budget_s=None)
        pools = training.Pools(**_cached(out / f"pools_{args.scene}_{_pool_key(config)}.npz",
                                         lambda: training.build_pools(geometry, config, args.seed)._asdict(),
                                         keys=training.Pools._fields))
        t0 = time.perf_counter()
        result = training.train(geometry, config, seed=args.seed, pools=pools, show_progress=False,
                             time_budget_s=args.budget_s if args.iterations is None else float("inf"))
        wall = time.perf_counter() - t0
        m = evaluate.field_metrics(result.params, truth)
        row = {"variant": name, "scene": args.scene,
               "budget_s": args.budget_s if args.iterations is None else None, "iterations": result.steps_done,
               "wall_s": round(wall, 1), "load_after": round(os.getloadavg()[0], 2),
               **{k: round(m[k], 5) for k in ("sdf_mae_near", "sdf_mae_uniform", "medial_mae_inner",
                                              "medial_median_outer", "maximality_violation", "orthogonality_rms")}}
        print(json.dumps(row), flush=True)
        log = out / "variants.jsonl"
        before = log.read_text() if log.is_file() else ""
        atomic.save_text(log, before + json.dumps(row) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
