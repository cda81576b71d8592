"""Speed of the exact backface distance (issue 15, items 1 and 2): the search against libigl's signed distance
and against the brute force on the same points, and the BDF grid correction at scale.

    python -m benchmarks.bdf_speed [--mesh PATH ...] [--points N] [--corners C] [--grid 128] [--rounds 3]
                                   [--brute-points 4000] [--no-grids] [--no-ratios] [--warm] [--out FILE]

Per mesh: N points uniform in the padded box (`dmf.fields.grids.cubic_bounds`) plus the C³ corners of a grid over
it, in interleaved rounds of (libigl signed distance, the search's BDF, the brute-force BDF on the first
`--brute-points` outside points, scaled to all of them); medians and ratios. Then `mesh_grids(exact, G)`
(corner SDF + corrected BDF, 2 subdivisions) per mesh, each in a fresh Python process, so that every figure is
the first call of a process, compilations included. `--warm`: a second call in the same process too. (Issue 23
removed the two-process grid mode this table compared against; its figures are docs/levers.md L2.)
Every figure is wall time on a shared machine: report `uptime` beside it (printed here). `--out`: the rows
as JSON too.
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

from dmf.atomic import save_json
from dmf.fields import grids
from dmf.geometry import shared_mesh
from dmf.geometry.exact import ExactMesh
from dmf.geometry.mesh import load_normalized_mesh

DEFAULT_MESHES = ("bunny_20k.ply", "skull_20k.ply")


def _load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def _points(exact: ExactMesh, n: int, corners: int, seed: int = 0) -> np.ndarray:
    lo, hi = grids.cubic_bounds(exact.mesh)
    uniform = np.random.default_rng(seed).uniform(lo, hi, (n, 3))
    return np.concatenate([uniform, grids.grid_points(corners, lo, hi).reshape(-1, 3)]) if corners else uniform


def bdf_ratios(exact: ExactMesh, P: np.ndarray, rounds: int, brute_points: int) -> dict:
    sdf = exact.signed_distance(P)[0]
    outside = np.nonzero(sdf > 0)[0]
    sub = P[outside[:brute_points]]
    scale = len(outside) / max(1, len(sub))
    exact.backface_distance(P[:2000], sdf[:2000])  # compile the search's shapes for small inputs
    exact.backface_distance(sub[:256], method="brute")
    times: dict[str, list] = {"sdf": [], "search": [], "brute": []}
    for _ in range(rounds):
        t0 = time.perf_counter()
        exact.signed_distance(P)
        t1 = time.perf_counter()
        b = exact.backface_distance(P, sdf)
        t2 = time.perf_counter()
        exact.backface_distance(sub, np.ones(len(sub)), method="brute")
        t3 = time.perf_counter()
        times["sdf"].append(t1 - t0)
        times["search"].append(t2 - t1)
        times["brute"].append((t3 - t2) * scale)
    brute_b = exact.backface_distance(sub, np.ones(len(sub)), method="brute")
    err = float(np.max(np.abs(b[outside[:brute_points]] - brute_b), initial=0.0)) / exact.size
    med = {k: float(np.median(v)) for k, v in times.items()}
    return {"points": len(P), "outside": len(outside), **med, "search/sdf": med["search"] / med["sdf"],
            "brute/sdf": med["brute"] / med["sdf"], "max |search − brute| / size": err}


def grid_phases(exact: ExactMesh, n: int) -> dict:
    t0 = time.perf_counter()
    _, info = grids.mesh_grids(exact, n)
    info["wall_s"] = time.perf_counter() - t0
    return info


def _fresh_grid_phases(path: pathlib.Path, n: int, calls: int) -> list:
    """`grid_phases` `calls` times in one fresh Python process: the first call of a process (compilations
    included), then warm ones."""
    out = subprocess.run([sys.executable, "-m", "benchmarks.bdf_speed", "--one-grid", str(path), str(n),
                          "--calls", str(calls)], check=True, capture_output=True, text=True)
    return [json.loads(line) for line in out.stdout.strip().splitlines() if line.startswith("{")]


def _grid_row(name: str, n: int, i: dict) -> str:
    rest = i["correction_s"] - i["relaxed_bdf_s"] - i["cell_sdf_s"]
    return (f"| {name} | {n}³ | {'first call' if i['call'] == 0 else 'warm'} | {i['total_s']:.1f} | {i['sdf_s']:.1f} | "
            f"{i['cell_sdf_s']:.1f} | {i['relaxed_bdf_s']:.1f} | {rest:.1f} | {i['outside_cells']} | {_load()} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mesh", nargs="+", default=None, help="mesh files (default: ../shared bunny_20k, skull_20k)")
    ap.add_argument("--points", type=int, default=200_000)
    ap.add_argument("--corners", type=int, default=32, help="a C³ grid of corners added to the points (0: none)")
    ap.add_argument("--grid", type=int, default=128)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--brute-points", type=int, default=4000)
    ap.add_argument("--no-grids", action="store_true")
    ap.add_argument("--no-ratios", action="store_true", help="only the grid table")
    ap.add_argument("--warm", action="store_true", help="also a second, warm mesh_grids call in each process")
    ap.add_argument("--out", default=None, help="also write the rows to this .json")
    ap.add_argument("--one-grid", nargs=2, metavar=("MESH", "N"), help=argparse.SUPPRESS)
    ap.add_argument("--calls", type=int, default=1, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one_grid:  # the child of `_fresh_grid_phases`: one JSON line
        path, n = args.one_grid
        mesh, _ = load_normalized_mesh(pathlib.Path(path))
        exact = ExactMesh(mesh)
        for call in range(args.calls):
            info = grid_phases(exact, int(n))
            info["call"] = call
            print(json.dumps({k: v for k, v in info.items() if isinstance(v, (int, float, bool))}), flush=True)
        return 0
    paths = [pathlib.Path(p) for p in args.mesh] if args.mesh else [shared_mesh(m) for m in DEFAULT_MESHES]
    results = {"load_before": os.getloadavg(), "ratios": [], "grids": []}
    print(f"load before: {_load()}")
    if not args.no_ratios:
        print("| mesh | faces | points (outside) | libigl SDF s | search BDF s | brute BDF s (scaled) | search/SDF | "
              "brute/SDF | max err / size | load |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        for path in paths:
            mesh, _ = load_normalized_mesh(path)
            exact = ExactMesh(mesh)
            r = bdf_ratios(exact, _points(exact, args.points, args.corners), args.rounds, args.brute_points)
            results["ratios"].append({"mesh": path.name, "faces": int(len(mesh.faces)), **r})
            print(f"| {path.name} | {len(mesh.faces)} | {r['points']} ({r['outside']}) | {r['sdf']:.2f} | "
                  f"{r['search']:.2f} | {r['brute']:.1f} | {r['search/sdf']:.2f} | {r['brute/sdf']:.1f} | "
                  f"{r['max |search − brute| / size']:.1e} | {_load()} |", flush=True)
    if not args.no_grids:
        print("\n| mesh | grid | call | total s | corner SDF s | cell classes s | relaxed BDF (search) s | rest s | "
              "outside cells | load after |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        for path in paths:
            for info in _fresh_grid_phases(path, args.grid, 2 if args.warm else 1):
                results["grids"].append({"mesh": path.name, "grid": args.grid, **info})
                print(_grid_row(path.name, args.grid, info), flush=True)
    results["load_after"] = os.getloadavg()
    print(f"load after: {_load()}")
    if args.out:
        save_json(args.out, results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
