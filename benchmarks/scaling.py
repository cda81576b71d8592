"""Many shapes in one program (issue 14): shape-steps per second of a vmapped group against sequential runs,
and how far a group's shapes drift from the same shapes trained alone.

    python -m benchmarks.scaling [--ks 1 2 4 8] [--steps 40] [--devices 1] [--drift-steps 4 40 60]

Throughput: the quick preset's ArmijoSGD step (its network and batches; pools of 4000/4000/1000 points) on
analytic scenes, one group per K, timed from the first logged step to the last so that compilation is left
out; "sequential" is one shape trained alone by `dmf.model.training.train` (K sequential runs go at its rate).
Drift: for each --drift-steps entry (SGD steps, then as many LBFGS iterations as the second number of a
"SGD+LBFGS" entry), the max |ΔΦ| over 4096 box points between each shape of a 2-shape group and the shape
trained alone, with the first logged step whose loss differs. Quote the machine and its load (printed).
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import time

import jax
import jax.numpy as jnp

from dmf.geometry import load_geometry
from dmf.model import network, training
from dmf.model.training import shapes

SCENES = ("torus", "capsule", "sphere", "box", "gears", "mountain", "spheres")


def _config(steps: int, lbfgs: int = 0, log_every: int = 5):
    return dataclasses.replace(training.preset("quick"), steps=steps, lbfgs_steps=lbfgs, pool_surface=4000,
                               pool_volume=4000, pool_medial=1000, log_every=log_every, checkpoint_every=10**9)


def _steps_per_second(log: list[dict]) -> float:
    first, last = log[0], log[-1]
    return (last["step"] - first["step"]) / max(last["seconds"] - first["seconds"], 1e-9)


def throughput(ks, steps: int, devices: int) -> list[dict]:
    config = _config(steps)
    names = [SCENES[i % len(SCENES)] for i in range(max(ks))]
    geometries = [load_geometry(n) for n in names]
    pools = [training.build_pools(g, config, 0) for g in geometries]
    alone = training.train(geometries[0], config, seed=0, show_progress=False, pools=pools[0])
    sequential = _steps_per_second(alone.log)
    rows = [{"K": "sequential", "shape_steps_per_s": sequential, "ratio": 1.0}]
    print(f"sequential (one shape alone): {sequential:.2f} steps/s", flush=True)
    mesh = shapes.shape_mesh(jax.devices()[:devices])
    for k in ks:
        t0 = time.perf_counter()
        group = shapes.train_shapes(geometries[:k], config, seed=0, show_progress=False, pools=pools[:k], mesh=mesh)
        rate = k * _steps_per_second(group[0].log)
        rows.append({"K": k, "shape_steps_per_s": rate, "ratio": rate / sequential,
                     "wall_s": time.perf_counter() - t0})
        print(f"K={k}: {rate:.2f} shape-steps/s ({rate / sequential:.2f}x sequential), {rows[-1]['wall_s']:.0f} s "
              f"with compile", flush=True)
    return rows


def drift(entries) -> list[dict]:
    x = jax.random.uniform(jax.random.PRNGKey(5), (4096, 3), jnp.float32, -0.6, 0.6)
    names = ("torus", "sphere")
    rows = []
    for entry in entries:
        sgd, _, lbfgs = entry.partition("+")
        config = _config(int(sgd), int(lbfgs or 0), log_every=1)
        geometries = [load_geometry(n) for n in names]
        pools = [training.build_pools(g, config, 0) for g in geometries]
        group = shapes.train_shapes(geometries, config, seed=0, show_progress=False, pools=pools,
                                    mesh=shapes.shape_mesh(jax.devices()[:1]))
        for name, g, p, res in zip(names, geometries, pools, group):
            alone = training.train(g, config, seed=0, show_progress=False, pools=p)
            differ = [a["step"] for a, b in zip(res.log, alone.log) if a["loss"] != b["loss"]]
            d = float(jnp.max(jnp.abs(network.sdf(res.params, x) - network.sdf(alone.params, x))))
            rows.append({"steps": entry, "scene": name, "max_dphi": d, "first_differing_step": differ[0] if differ else None})
            print(f"{entry} {name}: max |dPhi| {d:.3g}, first differing logged step "
                  f"{differ[0] if differ else 'none'}", flush=True)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ks", type=int, nargs="*", default=[1, 2, 4, 8], help="group sizes (none: skip the throughput)")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--devices", type=int, default=1, help="devices of the group's mesh (host devices on a CPU)")
    ap.add_argument("--drift-steps", nargs="*", default=["4", "40", "30+30"],
                    help='SGD steps, or "SGD+LBFGS", per drift row (none: skip the drift)')
    args = ap.parse_args(argv)
    print(f"machine: {os.cpu_count()} CPUs, {len(jax.devices())} devices; load before: {os.getloadavg()}", flush=True)
    if args.ks:
        rows = throughput(args.ks, args.steps, args.devices)
        print("| K | shape-steps/s | × sequential |")
        print("|---|---|---|")
        for r in rows:
            print(f"| {r['K']} | {r['shape_steps_per_s']:.2f} | {r['ratio']:.2f} |")
    if args.drift_steps:
        drift(args.drift_steps)
    print(f"load after: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
