"""Peak memory of `dmf fields` on many points and of `dmf render` at a large resolution, on a trained model.

    python -m benchmarks.memory_bounds [--points 10000000] [--res 4096] [--model DIR] [--work DIR]
                                       [--chunk C] [--limit-mib 4096] [--out results.json]

Issue 12 item 8: both commands evaluate in fixed-size chunks, so their peak resident memory should be bounded
by the chunk and the output arrays, not by intermediate whole-input copies. Each command runs as its own
`python -m dmf.cli ...` child process and its peak RSS is the child's own `ru_maxrss` as `os.wait4` returns
it (exactly that child, not the maximum over all children). A `dmf fields` run on 1000 points is measured
first as the baseline: the interpreter, JAX/XLA and the jitted network, with no data to speak of.

Without --model a quick torus model is trained into the work folder (about a minute; reused when it exists).
The points are uniform in the model's bounding box (plus a margin), float64 as a user would save them.
Wall times are of the whole child process (import, compile, run, write) on a shared machine; see `uptime`.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import shlex
import subprocess
import sys
import tempfile
import time

import numpy as np

from dmf.atomic import save_json

MIB = 1024 * 1024


def measure(cmd: list[str]) -> dict:
    """Run cmd as a child; its peak RSS (MiB, from os.wait4's rusage of that child alone), wall seconds and rc."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    # wait4 reaps the child itself, so its rusage is this child's and not the running maximum over all children.
    out = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    proc.stdout.close()
    # Linux reports ru_maxrss in KiB (macOS in bytes).
    kib = usage.ru_maxrss / 1024 if sys.platform == "darwin" else usage.ru_maxrss
    return {"command": shlex.join(cmd), "peak_rss_mib": kib / 1024, "wall_s": wall, "rc": proc.returncode,
            "output_tail": out.decode(errors="replace")[-2000:]}


def dmf(*args: str) -> list[str]:
    return [sys.executable, "-m", "dmf.cli", *args]


def ensure_model(model: pathlib.Path) -> None:
    if (model / "config.json").exists() and (model / "params.npz").exists():
        return
    print(f"training a quick torus model into {model}", file=sys.stderr)
    subprocess.run(dmf("train", "torus", "--preset", "quick", "--steps", "200", "--lbfgs-steps", "400",
                       "--out", str(model)), check=True)


def point_box(model: pathlib.Path) -> tuple[np.ndarray, float]:
    """(centre, half-width) in the model's mesh coordinates of the normalised box [-1, 1]³."""
    norm = json.loads((model / "config.json").read_text()).get("normalization") or {}
    return np.asarray(norm.get("center", [0.0, 0.0, 0.0]), np.float64), 1.0 / float(norm.get("scale", 1.0))


def write_points(path: pathlib.Path, n: int, centre: np.ndarray, half: float, seed: int = 0) -> None:
    """n uniform float64 points in the box centre ± half, written in slices through a memmap so that this
    process never holds the array."""
    rng = np.random.default_rng(seed)
    arr = np.lib.format.open_memmap(path, mode="w+", dtype=np.float64, shape=(n, 3))
    step = 1 << 20
    for s in range(0, n, step):
        arr[s:s + step] = centre + rng.uniform(-half, half, size=(min(step, n - s), 3))
    arr.flush()
    del arr


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=10_000_000, help="points for `dmf fields` (default 10⁷)")
    ap.add_argument("--res", type=int, default=4096, help="square resolution for `dmf render` (default 4096)")
    ap.add_argument("--model", default=None, help="trained model directory (default: train a quick torus model)")
    ap.add_argument("--work", default=None, help="folder for the model, points and outputs (default: a temp folder)")
    ap.add_argument("--chunk", type=int, default=None, help="--chunk for `dmf render` (default: the CLI's)")
    ap.add_argument("--tracer", default="sphere")
    ap.add_argument("--limit-mib", type=float, default=4096.0, help="the bound to check against (default 4 GiB)")
    ap.add_argument("--skip-fields", action="store_true")
    ap.add_argument("--skip-render", action="store_true")
    ap.add_argument("--out", default=None, help="also write the results to this .json")
    args = ap.parse_args(argv)

    tmp = None
    if args.work is None:
        tmp = tempfile.TemporaryDirectory(prefix="dmf_memory_")
        work = pathlib.Path(tmp.name)
    else:
        work = pathlib.Path(args.work)
        work.mkdir(parents=True, exist_ok=True)
    model = pathlib.Path(args.model) if args.model else work / "model"
    if args.model is None:
        ensure_model(model)

    rows = []
    small = work / "points_1000.npy"
    centre, half = point_box(model)
    write_points(small, 1000, centre, half, seed=1)
    rows.append(("baseline: fields, 1000 points",
                 measure(dmf("fields", str(model), "--points", str(small), "--out", str(work / "fields_1000.npz")))))
    if not args.skip_fields:
        big = work / f"points_{args.points}.npy"
        if not big.exists():
            write_points(big, args.points, centre, half)
        rows.append((f"fields, {args.points:,} points",
                     measure(dmf("fields", str(model), "--points", str(big), "--out", str(work / "fields_big.npz")))))
        (work / "fields_big.npz").unlink(missing_ok=True)
    if not args.skip_render:
        cmd = dmf("render", "--model", str(model), "--tracer", args.tracer, "--res", str(args.res),
                  "--out", str(work / "render.exr"))
        if args.chunk is not None:
            cmd += ["--chunk", str(args.chunk)]
        rows.append((f"render {args.tracer}, {args.res}²", measure(cmd)))
        (work / "render.exr").unlink(missing_ok=True)

    load = os.getloadavg()
    print(f"| run | peak RSS MiB | wall s | rc | under {args.limit_mib:.0f} MiB |")
    print("|---|---|---|---|---|")
    for name, r in rows:
        print(f"| {name} | {r['peak_rss_mib']:.0f} | {r['wall_s']:.1f} | {r['rc']} | "
              f"{'yes' if r['peak_rss_mib'] < args.limit_mib else 'NO'} |")
    print("\ncommands:")
    for name, r in rows:
        print(f"  {name}: {r['command']}")
    for name, r in rows:
        if r["rc"] != 0:
            print(f"\n{name} failed (rc {r['rc']}):\n{r['output_tail']}", file=sys.stderr)
    print(f"\nload average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} cores")
    if args.out:
        save_json(args.out, {"runs": [{"name": n, **r} for n, r in rows], "load_average": load,
                             "cpu_count": os.cpu_count(), "limit_mib": args.limit_mib})
    if tmp is not None:
        tmp.cleanup()
    return 0 if all(r["rc"] == 0 for _, r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
