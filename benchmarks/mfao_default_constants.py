"""Fit the MFAO constants a model without MODEL_DIR/ao.json uses (issue 13 item 5):
`dmf.apps.ambient_occlusion.DEFAULT_CONSTANTS`.

    python -m benchmarks.mfao_default_constants [--meshes PATHS ...] [--points 1024] [--samples 128]

For each mesh (default: the shared *_20k.ply set, normalised to largest extent 1 as `dmf train` does):
area-uniform surface points (`calibration_points`), the embree reference visibility there (`reference_ao`)
and the mesh's exact medial field M at x + ε·n_face for each calibration ε. One (a, p, ε) is fitted to all
meshes pooled (`fit_constants`; every mesh has the same number of points, so each weighs the same), and the
pooled constants are scored per mesh beside the release's (a = 2.5, p = 0.3, ε = 0.01) and each mesh's own
fit: Pearson and MAE against the reference, and the fraction of points where MFAO saturates at 1.

The exact field rather than a trained network: the defaults must not depend on one training run, and a
calibrated model replaces them anyway. Writes results.json (--out) and prints a markdown table.
"""
from __future__ import annotations

import argparse
import os
import pathlib
import platform
import time

import jax.numpy as jnp
import numpy as np

from dmf.apps import ambient_occlusion as ao
from dmf.atomic import save_json
from dmf.geometry import MeshGeometry

SHARED = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "meshes"


def default_meshes() -> list[pathlib.Path]:
    return sorted(SHARED.glob("*_20k.ply"))


def mesh_samples(path, points: int, samples: int, seed: int, epsilons=ao.CALIBRATION_EPSILONS) -> dict:
    """Reference visibility and exact M (per ε) at `points` surface points of the normalised mesh."""
    exact = MeshGeometry(path).exact
    x, faces = ao.calibration_points(exact, points, seed)
    n = exact.face_normals[faces]
    ref = ao.reference_ao(exact, x, faces, samples)
    m = {float(e): np.asarray(exact.medial_field(x + e * n)[0], np.float64) for e in epsilons}
    return {"reference": ref, "m": m}


def score(c: ao.AOConstants, m_by_eps: dict, ref: np.ndarray) -> dict:
    """Pearson, MAE and saturated fraction of MFAO with constants `c` (its ε must be a sampled one)."""
    m = jnp.asarray(np.minimum(m_by_eps[float(c.epsilon)], 1e6), jnp.float32)  # ∞ → large: MFAO = 1
    v = np.asarray(ao.mfao(m, c.a, c.p, c.bias, c.floor), np.float64)
    return {"pearson": ao.pearson(v, ref), "mae": float(np.mean(np.abs(v - ref))),
            "saturated_fraction": float(np.mean(v >= 1.0)), "mean_ao": float(v.mean())}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--meshes", nargs="+", default=None, help="mesh files (default: ../shared/meshes/*_20k.ply)")
    ap.add_argument("--points", type=int, default=1024, help="surface points per mesh (default 1024)")
    ap.add_argument("--samples", type=int, default=128, help="reference rays per point (default 128)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="out/mfao_default_constants")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    # Release's ε (0.01) is among the calibration ε, so the release constants are scored on sampled M too.
    assert ao.RELEASE_CONSTANTS.epsilon in ao.CALIBRATION_EPSILONS
    meshes = [pathlib.Path(p) for p in (args.meshes or default_meshes())]
    if not meshes:
        raise SystemExit(f"no meshes: none given and none in {SHARED}")
    data = {}
    for path in meshes:
        t = time.perf_counter()
        data[path.stem] = mesh_samples(path, args.points, args.samples, args.seed)
        print(f"{path.stem}: {args.points} points, {args.samples} rays, exact M at {len(ao.CALIBRATION_EPSILONS)} ε "
              f"in {time.perf_counter() - t:.1f} s", flush=True)
    pooled_ref = np.concatenate([d["reference"] for d in data.values()])
    pooled_m = {e: np.concatenate([d["m"][e] for d in data.values()]) for e in ao.CALIBRATION_EPSILONS}
    pooled, fit_report = ao.fit_constants(pooled_m, pooled_ref)
    rows = {}
    for name, d in data.items():
        own, _ = ao.fit_constants(d["m"], d["reference"])
        rows[name] = {"pooled": score(pooled, d["m"], d["reference"]),
                      "release": score(ao.RELEASE_CONSTANTS, d["m"], d["reference"]),
                      "own_fit": {"constants": own.as_dict(), **score(own, d["m"], d["reference"])},
                      "reference_mean": float(d["reference"].mean())}
    rows["all (pooled)"] = {"pooled": score(pooled, pooled_m, pooled_ref),
                            "release": score(ao.RELEASE_CONSTANTS, pooled_m, pooled_ref),
                            "reference_mean": float(pooled_ref.mean())}
    # The constants in the code (rounded from an earlier run of this command): do they still match the fit?
    hard_coded = score(ao.DEFAULT_CONSTANTS, pooled_m, pooled_ref)
    wall = time.perf_counter() - t0
    results = {"constants": pooled.as_dict(), "fit": fit_report, "per_mesh": rows,
               "default_constants": {"constants": ao.DEFAULT_CONSTANTS.as_dict(), **hard_coded},
               "meshes": [str(p.resolve()) for p in meshes], "points": args.points, "samples": args.samples,
               "seed": args.seed, "machine": f"{platform.node()} ({platform.processor() or platform.machine()}, "
                                            f"{os.cpu_count()} cores)", "wall_s": wall}
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    save_json(out / "results.json", results)
    print(f"pooled constants: a={pooled.a:.4f} p={pooled.p:.4f} eps={pooled.epsilon:g} "
          f"(bias {pooled.bias:g}, floor {pooled.floor:g})")
    print("| mesh | pooled Pearson | pooled MAE | pooled saturated | release Pearson | release MAE | release saturated | own-fit Pearson |")
    print("|---|---|---|---|---|---|---|---|")
    for name, r in rows.items():
        p, rel = r["pooled"], r["release"]
        own = f"{r['own_fit']['pearson']:.3f}" if "own_fit" in r else "-"
        print(f"| {name} | {p['pearson']:.3f} | {p['mae']:.3f} | {100 * p['saturated_fraction']:.0f}% | "
              f"{rel['pearson']:.3f} | {rel['mae']:.3f} | {100 * rel['saturated_fraction']:.0f}% | {own} |")
    print(f"hard-coded DEFAULT_CONSTANTS {tuple(round(v, 4) for v in ao.DEFAULT_CONSTANTS[:3])} on the pooled "
          f"points: Pearson {hard_coded['pearson']:.3f}, MAE {hard_coded['mae']:.3f}, saturated "
          f"{100 * hard_coded['saturated_fraction']:.0f}%")
    print(f"wrote {out}/results.json in {wall:.0f} s")


if __name__ == "__main__":
    main()
