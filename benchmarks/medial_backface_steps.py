"""Iterations of the combined medial/backface tracer against sphere, medial and backface tracing on the analytic
scenes whose Φ, M and b are all exact (docs/derivations.md D15; issue 15 item 5).

Rays from a sphere of 1.6× each scene's bounding radius towards uniform points of the inner 60 % of its box;
every tracer uses ε = 1e-4, t_max = 3.5× the bounding radius and the same iteration cap. Prints per scene and
ray set the mean iterations per ray of each tracer, the combined tracer's ratio to medial tracing, and the
crossings (sphere-tracing hits at |cos| > 0.05 to the normal) the combined tracer misses. Iteration counts do
not depend on the machine's load.

    python -m benchmarks.medial_backface_steps [--rays 3000] [--seeds 0 1] [--cap 400]
"""
from __future__ import annotations

import argparse

import jax.numpy as jnp
import numpy as np

from dmf.fields import field_from_scene
from dmf.geometry import scenes
from dmf.render.tracers import Tracer, trace

SCENES = ("sphere", "capsule", "torus", "spheres")  # every scene with exact Φ, M and b
KINDS = ("sphere", "medial", "backface", "medial_backface")


def rays_toward_scene(scene, n: int, seed: int, start: float = 1.6):
    """(origins, unit directions, t_max): n rays from a sphere of `start` × the scene's bounding radius towards
    uniform points of the inner 60 % of its box, and t_max = 3.5 × that radius."""
    lo, hi = (np.asarray(b, np.float64) for b in scene.bounds)
    centre, radius = (lo + hi) / 2, float(np.linalg.norm(hi - lo)) / 2
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    origins = centre + start * radius * u
    targets = centre + 0.6 * (hi - lo) / 2 * rng.uniform(-1, 1, (n, 3))
    d = targets - origins
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return jnp.asarray(origins, jnp.float32), jnp.asarray(d, jnp.float32), 3.5 * radius


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rays", type=int, default=3000)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--cap", type=int, default=400)
    args = ap.parse_args(argv)
    print("| scene | rays (seed) | " + " | ".join(KINDS) + " | combined / medial | crossings missed |")
    print("|---|---|" + "---|" * (len(KINDS) + 2))
    for name in SCENES:
        scene = scenes.get_scene(name)
        field = field_from_scene(scene)
        for seed in args.seeds:
            o, d, t_max = rays_toward_scene(scene, args.rays, seed)
            tracer = Tracer("sphere", t_max=t_max, max_iterations=args.cap)
            out = {k: trace(field, None, o, d, tracer.replace(kind=k)) for k in KINDS}
            means = {k: float(jnp.mean(r.iterations)) for k, r in out.items()}
            st = out["sphere"]
            normal = np.asarray(field.normal(None, o + jnp.where(st.hit, st.t, 0.0)[:, None] * d))
            crossing = np.asarray(st.hit) & (np.abs(np.sum(normal * np.asarray(d), axis=1)) > 0.05)
            missed = int(np.sum(crossing & ~np.asarray(out["medial_backface"].hit)))
            print(f"| {name} | {args.rays} ({seed}) | " + " | ".join(f"{means[k]:.2f}" for k in KINDS)
                  + f" | {means['medial_backface'] / means['medial']:.3f} | {missed} of {int(crossing.sum())} |",
                  flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
