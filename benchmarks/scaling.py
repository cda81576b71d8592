"""Many shapes in one program (issue 14): shape-steps per second of a group (vmapped, or mapped shape by
shape) against sequential runs, and how far a group's shapes drift from the same shapes trained alone.

    python -m benchmarks.scaling [--ks 1 2 4 8] [--batching vmap map] [--steps 40] [--devices 1]
                                 [--drift-steps 4 40 60] [--processes 2 4] [--render] [--out FILE]

Throughput: the quick preset's ArmijoSGD step (its network and batches; pools of 4000/4000/1000 points) on
analytic scenes, one group per K, timed from the first logged step to the last so that compilation is left
out; "sequential" is one shape trained alone by `dmf.model.training.train` (K sequential runs go at its rate).
Each K runs every --batching in turn (`dmf.model.training.steps`), so that a load change hits them alike.
Drift: for each --drift-steps entry (SGD steps, then as many LBFGS iterations as the second number of a
"SGD+LBFGS" entry), the max |ΔΦ| over 4096 box points between each shape of a 2-shape group and the shape
trained alone, with the first logged step whose loss differs. Quote the machine and its load (printed).
Processes (--processes K ...): `dmf train` of K scenes as one process pinned to core 0 against two processes
(`--coordinator` on localhost) pinned to cores 0 and 1, every process with one XLA thread and one device, so
that the ratio measures the runtime's overhead and not two cores sharing one process; shape-steps per second
from each shape's train_log.csv (first to last logged step, compilation left out), summed over processes,
interleaved rounds (--rounds), medians. Render (--render): rays per second of `trace_in_chunks` on a default
preset network (random init: the cost is its evaluations), split over 1 against 2 host devices, interleaved
rounds, medians; start Python with XLA_FLAGS=--xla_force_host_platform_device_count=2 (the benchmark sets it
when unset). --out: every table's rows as JSON too.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import os
import pathlib
import socket
import statistics
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from dmf.atomic import save_json
from dmf.geometry import load_geometry
from dmf.model import network, training
from dmf.model.training import shapes

SCENES = ("torus", "capsule", "sphere", "spheres")  # the scenes with a closed-form medial field (trainable)


def _config(steps: int, lbfgs: int = 0, log_every: int = 5):
    return dataclasses.replace(training.preset("quick"), steps=steps, lbfgs_steps=lbfgs, pool_surface=4000,
                               pool_volume=4000, pool_medial=1000, log_every=log_every, checkpoint_every=10**9)


def _steps_per_second(log: list[dict]) -> float:
    first, last = log[0], log[-1]
    return (last["step"] - first["step"]) / max(last["seconds"] - first["seconds"], 1e-9)


def throughput(ks, steps: int, devices: int, batchings=("vmap", "map")) -> list[dict]:
    config = _config(steps)
    names = [SCENES[i % len(SCENES)] for i in range(max(ks))]
    geometries = [load_geometry(n) for n in names]
    pools = [training.build_pools(g, config, 0) for g in geometries]
    alone = training.train(geometries[0], config, seed=0, show_progress=False, pools=pools[0])
    sequential = _steps_per_second(alone.log)
    rows = [{"K": "sequential", "batching": "-", "shape_steps_per_s": sequential, "ratio": 1.0}]
    print(f"sequential (one shape alone): {sequential:.2f} steps/s", flush=True)
    mesh = shapes.shape_mesh(jax.devices()[:devices])
    for k in ks:
        for batching in batchings:
            t0 = time.perf_counter()
            group = shapes.train_shapes(geometries[:k], config, seed=0, show_progress=False, pools=pools[:k],
                                        mesh=mesh, batching=batching)
            rate = k * _steps_per_second(group[0].log)
            rows.append({"K": k, "batching": batching, "shape_steps_per_s": rate, "ratio": rate / sequential,
                         "wall_s": time.perf_counter() - t0})
            print(f"K={k} {batching}: {rate:.2f} shape-steps/s ({rate / sequential:.2f}x sequential), "
                  f"{rows[-1]['wall_s']:.0f} s with compile", flush=True)
    return rows


def drift(entries, batching: str = "auto") -> list[dict]:
    x = jax.random.uniform(jax.random.PRNGKey(5), (4096, 3), jnp.float32, -0.6, 0.6)
    names = ("torus", "sphere")
    rows = []
    for entry in entries:
        sgd, _, lbfgs = entry.partition("+")
        config = _config(int(sgd), int(lbfgs or 0), log_every=1)
        geometries = [load_geometry(n) for n in names]
        pools = [training.build_pools(g, config, 0) for g in geometries]
        group = shapes.train_shapes(geometries, config, seed=0, show_progress=False, pools=pools,
                                    mesh=shapes.shape_mesh(jax.devices()[:1]), batching=batching)
        for name, g, p, res in zip(names, geometries, pools, group):
            alone = training.train(g, config, seed=0, show_progress=False, pools=p)
            differ = [a["step"] for a, b in zip(res.log, alone.log) if a["loss"] != b["loss"]]
            d = float(jnp.max(jnp.abs(network.sdf(res.params, x) - network.sdf(alone.params, x))))
            rows.append({"steps": entry, "batching": batching, "scene": name, "max_dphi": d, "first_differing_step": differ[0] if differ else None})
            print(f"{entry} {batching} {name}: max |dPhi| {d:.3g}, first differing logged step "
                  f"{differ[0] if differ else 'none'}", flush=True)
    return rows


ONE_THREAD = ("--xla_force_host_platform_device_count=1 --xla_cpu_multi_thread_eigen=false "
              "intra_op_parallelism_threads=1")


def _directory_names(sources) -> list[str]:
    """The directories `dmf train` gives repeated scene names: torus, torus-2, ... (its shape_names, for the
    plain names used here)."""
    seen: dict[str, int] = {}
    out = []
    for s in sources:
        seen[s] = seen.get(s, 0) + 1
        out.append(s if seen[s] == 1 else f"{s}-{seen[s]}")
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _group_rate(out: pathlib.Path, names) -> float:
    """Shape-steps per second of one process's shapes, from their logs (every shape of a group logs the same
    steps at the same seconds)."""
    with open(out / names[0] / training.LOG) as f:
        rows = list(csv.DictReader(f))
    first, last = rows[0], rows[-1]
    rate = (int(last["step"]) - int(first["step"])) / max(float(last["seconds"]) - float(first["seconds"]), 1e-9)
    return len(names) * rate


def _train_processes(k: int, count: int, steps: int, work: pathlib.Path) -> float:
    """Shape-steps per second of `dmf train` of k scenes over `count` processes, process i pinned to core i."""
    sources = [SCENES[i % len(SCENES)] for i in range(k)]
    names = _directory_names(sources)
    out = work / f"k{k}-p{count}-{time.monotonic_ns()}"
    argv = [sys.executable, "-m", "dmf.cli", "train", *sources, "--out", str(out), "--preset", "quick", "--steps",
            str(steps), "--lbfgs-steps", "0", "--quiet", "--no-ao-calibration", "--checkpoint-every", str(10 * steps)]
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=ONE_THREAD, OMP_NUM_THREADS="1")
    port = _free_port()
    procs = []
    try:
        for i in range(count):
            extra = ["--coordinator", f"127.0.0.1:{port}", "--num-processes", str(count), "--process-id", str(i)]
            procs.append(subprocess.Popen(["taskset", "-c", str(i % (os.cpu_count() or 1))] + argv +
                                          (extra if count > 1 else []), env=env,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE))
        for p in procs:
            _, err = p.communicate(timeout=3600)
            if p.returncode != 0:
                raise RuntimeError(f"dmf train failed: {err.decode()[-1500:]}")
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    total = 0.0
    for i in range(count):
        mine = [names[j] for j in range(i, k, count)]
        total += _group_rate(out, mine)
    return total


def processes(ks, steps: int, rounds: int) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = pathlib.Path(tmp)
        for k in ks:
            one, two = [], []
            for r in range(rounds):  # interleaved, so that a change of load hits both alike
                one.append(_train_processes(k, 1, steps, work))
                two.append(_train_processes(k, 2, steps, work))
                print(f"K={k} round {r}: 1 process {one[-1]:.2f}, 2 processes {two[-1]:.2f} shape-steps/s", flush=True)
            a, b = statistics.median(one), statistics.median(two)
            rows.append({"K": k, "one": a, "two": b, "ratio": b / a})
    return rows


def render_rates(rounds: int, rays: int = 1 << 15) -> list[dict]:
    from dmf.fields import field_from_network
    from dmf.render import ray_mesh, trace_in_chunks
    from dmf.render.tracers import Tracer

    if len(jax.devices()) < 2:
        raise SystemExit("--render needs two devices: XLA_FLAGS=--xla_force_host_platform_device_count=2")
    params = network.init(jax.random.PRNGKey(0), training.preset("default").network)
    rng = np.random.default_rng(0)
    origins = np.tile(np.asarray([[0.0, 0.0, -2.0]], np.float32), (rays, 1))
    d = rng.normal(size=(rays, 3)).astype(np.float32)
    d[:, 2] = np.abs(d[:, 2]) + 3.0
    directions = d / np.linalg.norm(d, axis=1, keepdims=True)
    tracer = Tracer("sphere", max_iterations=64)
    field = field_from_network()
    rates = {1: [], 2: []}
    iterations = {}
    for r in range(rounds):
        for n in (1, 2):
            out, timing = trace_in_chunks(field, params, tracer, origins, directions, 8192,
                                          mesh=ray_mesh(jax.devices()[:n]))
            rates[n].append(rays / timing["run_s"])
            iterations[n] = float(np.mean(out.iterations))
        print(f"render round {r}: 1 device {rates[1][-1]:.0f}, 2 devices {rates[2][-1]:.0f} rays/s", flush=True)
    assert iterations[1] == iterations[2]
    return [{"devices": n, "rays_per_s": statistics.median(rates[n]), "iterations": iterations[n]} for n in (1, 2)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ks", type=int, nargs="*", default=[1, 2, 4, 8], help="group sizes (none: skip the throughput)")
    ap.add_argument("--batching", nargs="+", default=["vmap", "map"], choices=("vmap", "map", "auto"),
                    help="how a group runs its shapes on a device (each K runs each, in turn)")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--devices", type=int, default=1, help="devices of the group's mesh (host devices on a CPU)")
    ap.add_argument("--drift-steps", nargs="*", default=["4", "40", "30+30"],
                    help='SGD steps, or "SGD+LBFGS", per drift row (none: skip the drift)')
    ap.add_argument("--processes", type=int, nargs="*", default=[],
                    help="group sizes K for 1 against 2 pinned processes (default: skipped)")
    ap.add_argument("--process-steps", type=int, default=60, help="ArmijoSGD steps per process run")
    ap.add_argument("--render", action="store_true", help="rays per second on 1 against 2 host devices")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds of --processes and --render")
    ap.add_argument("--out", default=None, help="also write the rows to this .json")
    args = ap.parse_args(argv)
    print(f"machine: {os.cpu_count()} CPUs, {len(jax.devices())} devices; load before: {os.getloadavg()}", flush=True)
    results = {"cpus": os.cpu_count(), "devices": len(jax.devices()), "load_before": os.getloadavg()}
    if args.ks:
        rows = results["throughput"] = throughput(args.ks, args.steps, args.devices, args.batching)
        print("| K | batching | shape-steps/s | × sequential |")
        print("|---|---|---|---|")
        for r in rows:
            print(f"| {r['K']} | {r['batching']} | {r['shape_steps_per_s']:.2f} | {r['ratio']:.2f} |")
    if args.drift_steps:
        results["drift"] = [row for batching in args.batching for row in drift(args.drift_steps, batching)]
    if args.processes:
        rows = results["processes"] = processes(args.processes, args.process_steps, args.rounds)
        print("| K | 1 process (core 0) | 2 processes (cores 0, 1) | ratio |")
        print("|---|---|---|---|")
        for r in rows:
            print(f"| {r['K']} | {r['one']:.2f} | {r['two']:.2f} | {r['ratio']:.2f} |")
    if args.render:
        rows = results["render"] = render_rates(args.rounds)
        print("| devices | rays/s | mean iterations |")
        print("|---|---|---|")
        for r in rows:
            print(f"| {r['devices']} | {r['rays_per_s']:.0f} | {r['iterations']:.2f} |")
    print(f"load after: {os.getloadavg()}")
    if args.out:
        save_json(args.out, {**results, "load_after": os.getloadavg()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
