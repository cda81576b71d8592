"""Frame time and iterations of backface vs sphere tracing on analytic scenes, interleaved, median of repeats.

    python -m benchmarks.bdf_frame_time [--scenes spheres mountain gears] [--res 256] [--cap 1000] [--repeats 5]

A smaller probe than experiments.bdf_table: one view, no shadows, both tracers timed alternately so that a
changing load hits both alike. Prints the ratios BDF/ST in time and in mean iterations per pixel.
"""
from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from dmf.fields import field_from_scene
from dmf.geometry import scenes
from dmf.render import render
from dmf.render.camera import framing_distance, orbit
from dmf.render.tracers import Tracer


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=["spheres", "gears", "mountain"])
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--cap", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    print("| scene | ST ms | BDF ms | BDF/ST time | ST iterations | BDF iterations | BDF/ST iterations |")
    print("|---|---|---|---|---|---|---|")
    for name in args.scenes:
        scene = scenes.get_scene(name)
        field = field_from_scene(scene)
        centre, dist = framing_distance(scene.bounds, 40.0)
        camera = orbit(30, 25, dist, target=tuple(centre.tolist()), width=args.res, height=args.res)
        fns = {k: jax.jit(lambda cam, k=k: render(field, None, cam, Tracer(k, max_iterations=args.cap, t_max=3 * dist)))
               for k in ("sphere", "backface")}
        iterations = {}
        for k, fn in fns.items():
            images = jax.block_until_ready(fn(camera))  # compile and warm
            iterations[k] = float(np.asarray(images.iterations).mean())
        times = {k: [] for k in fns}
        for _ in range(args.repeats):
            for k, fn in fns.items():
                t0 = time.perf_counter()
                jax.block_until_ready(fn(camera))
                times[k].append(time.perf_counter() - t0)
        ms = {k: 1e3 * float(np.median(v)) for k, v in times.items()}
        print(f"| {name} | {ms['sphere']:.1f} | {ms['backface']:.1f} | {ms['backface'] / ms['sphere']:.2f} | "
              f"{iterations['sphere']:.2f} | {iterations['backface']:.2f} | {iterations['backface'] / iterations['sphere']:.2f} |")


if __name__ == "__main__":
    main()
