"""Benchmark of the exact geometry (issue 2): medial ground-truth accuracy on posed analytic meshes, and
the speed of the exact backface distance on a 64³ grid of a 20k-face mesh.

    python -m benchmarks.exact_fields [--out out/bench_exact] [--mesh ../shared/meshes/bunny_20k.ply]
                                      [--points 400] [--repeats 3] [--grid 64]

Prints a markdown table and writes results.json. Numbers in BUILD_NOTES.md come from this command.
"""
from __future__ import annotations

import argparse
import pathlib
import platform
import time

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from dmf.atomic import save_json, save_text
from dmf.geometry import shared_mesh
from dmf.geometry.exact import ExactMesh
from dmf.geometry.mesh import Mesh, load_normalized_mesh


def posed(tm, seed, scale):
    R = Rotation.random(random_state=seed).as_matrix()
    t = np.random.default_rng(seed).uniform(-5, 5, 3)
    return Mesh(scale * np.asarray(tm.vertices) @ R.T + t, np.asarray(tm.faces)), (R, t, scale)


def to_world(x, pose):
    R, t, s = pose
    return s * x @ R.T + t


def interior_error(name, tm, inside_fn, truth, lo, hi, n, seed, scale):
    mesh, pose = posed(tm, seed, scale)
    em = ExactMesh(mesh)
    rng = np.random.default_rng(seed)
    pts = rng.uniform(lo, hi, (n * 30, 3))
    pts = pts[inside_fn(pts)][:n]
    t0 = time.perf_counter()
    M, _, inside = em.medial_field(to_world(pts, pose))
    dt = time.perf_counter() - t0
    err = np.abs(M[inside] - truth * scale) / em.size
    return {
        "shape": name, "faces": int(len(tm.faces)), "points": int(inside.sum()),
        "p50": float(np.median(err)), "p95": float(np.percentile(err, 95)), "max": float(err.max()),
        "ms_per_point": 1e3 * dt / len(pts),
    }


def torus_exterior(n, seed, scale):
    tm = trimesh.creation.torus(major_radius=1.0, minor_radius=0.3, major_sections=160, minor_sections=48)
    mesh, pose = posed(tm, seed, scale)
    em = ExactMesh(mesh)
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1.4, 1.4, (n, 3)) * np.array([1, 1, 0.4])
    rho = np.hypot(x[:, 0], x[:, 1])
    q = np.stack([rho - 1.0, x[:, 2]], axis=1)
    d = np.linalg.norm(q, axis=1)
    keep = d > 0.31
    x, q, d, rho = x[keep], q[keep], d[keep], rho[keep]
    u = q / d[:, None]
    with np.errstate(divide="ignore"):
        truth = np.where(u[:, 0] < -1e-9, (1.0 + 0.3 * u[:, 0]) / -u[:, 0], np.inf) * scale
    M, _, _ = em.medial_field(to_world(x, pose))
    rows = []
    for lo, hi in ((-1.0, -0.9), (-0.9, -0.7), (-0.7, -0.5), (-0.5, -0.3), (-0.3, 0.0)):
        sel = (u[:, 0] >= lo) & (u[:, 0] < hi)
        e = np.abs(M[sel] - truth[sel]) / em.size
        fin = np.isfinite(e)
        rows.append({
            "spoke_cos_to_axis": f"{-hi:.1f}..{-lo:.1f}", "points": int(sel.sum()),
            "median": float(np.median(e[fin])), "p90": float(np.percentile(e[fin], 90)), "reported_unbounded": int((~fin).sum()),
        })
    away = rho > 1.05
    return rows, {"outer_half_points": int(away.sum()), "outer_half_finite": int(np.isfinite(M[away]).sum())}


def bdf_grid_timing(mesh_path, res, repeats):
    mesh, _ = load_normalized_mesh(mesh_path)
    em = ExactMesh(mesh)
    lo, hi = mesh.bounds
    pad = 0.1
    axes = [np.linspace(l - pad, h + pad, res) for l, h in zip(lo, hi)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    times, sdf_times = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sdf, _, _ = em.signed_distance(grid)
        t1 = time.perf_counter()
        b = em.backface_distance(grid, sdf=sdf)
        t2 = time.perf_counter()
        sdf_times.append(t1 - t0)
        times.append(t2 - t0)
    outside = sdf > 0
    return {
        "mesh": str(mesh_path), "faces": int(len(mesh.faces)), "grid": res, "points": int(len(grid)),
        "outside_fraction": float(outside.mean()), "median_seconds_sdf_plus_bdf": float(np.median(times)),
        "median_seconds_sdf_only": float(np.median(sdf_times)), "repeats": repeats,
        "mean_gain_b_minus_sdf_outside": float(np.mean(b[outside] - sdf[outside])),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/bench_exact")
    ap.add_argument("--mesh", default=str(shared_mesh("bunny_20k.ply")))
    ap.add_argument("--points", type=int, default=400)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--grid", type=int, default=64, help="grid resolution of the BDF timing (default 64)")
    args = ap.parse_args(argv)

    sphere_in = lambda p: np.linalg.norm(p, axis=1) < 0.69
    torus_in = lambda p: np.hypot(np.hypot(p[:, 0], p[:, 1]) - 1.0, p[:, 2]) < 0.29
    capsule_in = lambda p: np.linalg.norm(p - np.clip(p[:, 2:3], -0.5, 0.5) * np.array([0, 0, 1.0]), axis=1) < 0.245
    interior = [
        interior_error("sphere (icosphere 4)", trimesh.creation.icosphere(subdivisions=4, radius=0.7), sphere_in, 0.7, -0.7, 0.7, args.points, 1, 3.7),
        interior_error("capsule 64x64", trimesh.creation.capsule(height=1.0, radius=0.25, count=[64, 64]), capsule_in, 0.25, -0.8, 0.8, args.points, 7, 2.2),
        interior_error("torus 160x48", trimesh.creation.torus(major_radius=1.0, minor_radius=0.3, major_sections=160, minor_sections=48), torus_in, 0.3, -1.3, 1.3, args.points, 2, 0.31),
    ]
    exterior, outer = torus_exterior(4 * args.points, 6, 0.31)
    bdf = bdf_grid_timing(args.mesh, args.grid, args.repeats) if pathlib.Path(args.mesh).exists() else None

    lines = ["| shape | faces | points | interior M error p50 | p95 | max | ms/point |", "|---|---|---|---|---|---|---|"]
    for r in interior:
        lines.append(f"| {r['shape']} | {r['faces']} | {r['points']} | {r['p50']:.1e} | {r['p95']:.1e} | {r['max']:.1e} | {r['ms_per_point']:.2f} |")
    lines += ["", "| torus exterior, spoke cos to axis | points | median error | p90 | reported unbounded |", "|---|---|---|---|---|"]
    for r in exterior:
        lines.append(f"| {r['spoke_cos_to_axis']} | {r['points']} | {r['median']:.1e} | {r['p90']:.1e} | {r['reported_unbounded']} |")
    lines.append(f"\nOuter-half exterior spokes (truly unbounded) reported finite: {outer['outer_half_finite']} of {outer['outer_half_points']}")
    if bdf:
        lines.append(
            f"\nExact BDF on a {bdf['grid']}³ grid of {pathlib.Path(bdf['mesh']).name} ({bdf['faces']} faces): "
            f"median {bdf['median_seconds_sdf_plus_bdf']:.1f} s (SDF alone {bdf['median_seconds_sdf_only']:.2f} s) over {bdf['repeats']} runs"
        )
    lines.append(f"\nErrors are in units of the mesh size (largest extent). Machine: {platform.machine()}, {__import__('os').cpu_count()} cores.")
    text = "\n".join(lines)
    print(text)
    out = pathlib.Path(args.out)
    save_json(out / "results.json", {"interior": interior, "torus_exterior": exterior, "torus_outer": outer, "bdf_grid": bdf})
    save_text(out / "results.md", text + "\n")


if __name__ == "__main__":
    main()
