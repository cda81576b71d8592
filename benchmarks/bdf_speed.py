"""Speed of the exact backface distance (issue 15, items 1 and 2): the search against libigl's signed distance
and against the brute force on the same points, and the BDF grid correction at scale.

    python -m benchmarks.bdf_speed [--mesh PATH ...] [--points N] [--corners C] [--grid 128] [--rounds 3]
                                   [--brute-points 4000] [--no-grids]

Per mesh: N points uniform in the padded box (`dmf.fields.grids.cubic_bounds`) plus the C³ corners of a grid over
it, in interleaved rounds of (libigl signed distance, the search's BDF, the brute-force BDF on the first
`--brute-points` outside points, scaled to all of them); medians and ratios. Then `mesh_grids(exact, G)`
(corner SDF + corrected BDF, 2 subdivisions) once, total and per phase; the first call of a session includes
the search's compilations (a few seconds), and this is that first call. Every figure is wall time on a shared
machine: report `uptime` beside it (printed here).
"""
from __future__ import annotations

import argparse
import os
import pathlib
import time

import numpy as np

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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mesh", nargs="+", default=None, help="mesh files (default: ../shared bunny_20k, skull_20k)")
    ap.add_argument("--points", type=int, default=200_000)
    ap.add_argument("--corners", type=int, default=32, help="a C³ grid of corners added to the points (0: none)")
    ap.add_argument("--grid", type=int, default=128)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--brute-points", type=int, default=4000)
    ap.add_argument("--no-grids", action="store_true")
    args = ap.parse_args(argv)
    paths = [pathlib.Path(p) for p in args.mesh] if args.mesh else [shared_mesh(m) for m in DEFAULT_MESHES]
    print(f"load before: {_load()}")
    print("| mesh | faces | points (outside) | libigl SDF s | search BDF s | brute BDF s (scaled) | search/SDF | "
          "brute/SDF | max err / size | load |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    exacts = {}
    for path in paths:
        mesh, _ = load_normalized_mesh(path)
        exact = exacts[path.name] = ExactMesh(mesh)
        r = bdf_ratios(exact, _points(exact, args.points, args.corners), args.rounds, args.brute_points)
        print(f"| {path.name} | {len(mesh.faces)} | {r['points']} ({r['outside']}) | {r['sdf']:.2f} | {r['search']:.2f}"
              f" | {r['brute']:.1f} | {r['search/sdf']:.2f} | {r['brute/sdf']:.1f} | "
              f"{r['max |search − brute| / size']:.1e} | {_load()} |", flush=True)
    if not args.no_grids:
        print("\n| mesh | grid | total s | corner SDF s | cell classes s | relaxed BDF (search) s | "
              "rest of correction s | outside cells | load |")
        print("|---|---|---|---|---|---|---|---|---|")
        for name, exact in exacts.items():
            i = grid_phases(exact, args.grid)
            rest = i["correction_s"] - i["relaxed_bdf_s"] - i["cell_sdf_s"]
            print(f"| {name} | {args.grid}³ | {i['total_s']:.1f} | {i['sdf_s']:.1f} | {i['cell_sdf_s']:.1f} | "
                  f"{i['relaxed_bdf_s']:.1f} | {rest:.1f} | {i['outside_cells']} | {_load()} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
