"""Iterations of BDF tracing against sphere tracing on the analytic scenes (docs/algorithms.md §2, §3).

Random rays from a sphere around each scene's bounds towards uniform points in the bounds; both tracers use the
same ε, t_max and iteration cap. Only rays that both tracers report as hits are compared. Prints, per scene,
the mean iterations of each tracer, the ratio of those means, and the median and mean of per-ray ratios.

    python -m benchmarks.scenes_bdf_steps [--rays 2000] [--cap 1000] [--eps 1e-4] [--scenes spheres gears mountain]
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from dmf.geometry.scenes import get_scene


def make_tracer(field, eps: float, t_max: float, cap: int):
    """(origins, dirs) -> (hit, t, iterations): t ← t + field(o + t·d) until |field| < ε, t > t_max or cap."""

    def one(o, d):
        def cond(state):
            t, f, n = state
            return (jnp.abs(f) >= eps) & (t <= t_max) & (n < cap)

        def body(state):
            t, f, n = state
            t = t + f
            return t, field(o + t * d), n + 1

        f0 = field(o)
        t, f, n = jax.lax.while_loop(cond, body, (jnp.float32(0), f0, jnp.int32(0)))
        return (jnp.abs(f) < eps) & (t <= t_max), t, n

    return jax.jit(jax.vmap(one))


def rays(scene, n: int, key):
    lo, hi = np.asarray(scene.bounds[0]), np.asarray(scene.bounds[1])
    centre, radius = (lo + hi) / 2, 1.5 * np.linalg.norm(hi - lo) / 2
    k1, k2 = jax.random.split(key)
    u = jax.random.normal(k1, (n, 3))
    o = jnp.asarray(centre, jnp.float32) + radius * u / jnp.linalg.norm(u, axis=-1, keepdims=True)
    target = jax.random.uniform(k2, (n, 3), minval=jnp.asarray(lo, jnp.float32), maxval=jnp.asarray(hi, jnp.float32))
    d = target - o
    return o, d / jnp.linalg.norm(d, axis=-1, keepdims=True), float(2 * radius)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rays", type=int, default=2000)
    parser.add_argument("--cap", type=int, default=1000)
    parser.add_argument("--eps", type=float, default=1e-4)
    parser.add_argument("--scenes", nargs="+", default=["spheres", "gears", "mountain", "sphere", "torus", "box"])
    args = parser.parse_args(argv)
    results = {}
    for name in args.scenes:
        scene = get_scene(name)
        o, d, t_max = rays(scene, args.rays, jax.random.PRNGKey(0))
        st = make_tracer(scene.sdf, args.eps, t_max, args.cap)
        bt = make_tracer(scene.bdf, args.eps, t_max, args.cap)
        start = time.perf_counter()
        hit_s, t_s, n_s = jax.block_until_ready(st(o, d))
        hit_b, t_b, n_b = jax.block_until_ready(bt(o, d))
        wall = time.perf_counter() - start
        both = np.asarray(hit_s & hit_b)
        n_s, n_b = np.asarray(n_s)[both].astype(float), np.asarray(n_b)[both].astype(float)
        dt = np.abs(np.asarray(t_s) - np.asarray(t_b))[both]
        per_ray = n_b / np.maximum(n_s, 1)
        results[name] = {
            "rays_both_hit": int(both.sum()),
            "hit_only_st": int(np.sum(np.asarray(hit_s & ~hit_b))),
            "hit_only_bdf": int(np.sum(np.asarray(hit_b & ~hit_s))),
            "mean_st_steps": float(n_s.mean()),
            "mean_bdf_steps": float(n_b.mean()),
            "ratio_of_means": float(n_b.mean() / n_s.mean()),
            "median_per_ray_ratio": float(np.median(per_ray)),
            "mean_per_ray_ratio": float(per_ray.mean()),
            "max_hit_distance_disagreement": float(dt.max()) if dt.size else 0.0,
            "wall_s_incl_compile": round(wall, 2),
        }
        print(name, json.dumps(results[name]), file=sys.stderr)
    print(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
