"""Why the medial tracer loses a ray: the first step of each lost ray that crosses the exact surface.

    python -m benchmarks.lost_rays --model DIR --mesh MESH [--rays 20000] [--seed 0] [--medial-check C]
                                   [--limit 300] [--out R.json]

The rays are `dmf compare --rays-from-sphere`'s. A ray is lost when sphere tracing of the model hits and the
medial tracer (the library's settings, --medial-check as given) misses. Each lost ray is replayed step by step
with the tracer's own step rule (`dmf.render.steps.medial_step`, × understep), and at the first step whose
segment crosses the exact mesh (Φ* < 0 on 100 points of it), the learned values at its start are set against
the exact ones (libigl): Φ and Φ*, M and M*, and the angle between the exact spoke and two directions, the
gradient head's and the autodiff ∇Φ's. A tilted medial sphere reaches into the surface by about k(1 − cos α)
(k = M − |Φ|), so a large angle names the direction as the cause, M > M* names the radius. The replay has no
bracket and no back-check: it finds the step that first crossed, which is what both exist to catch.
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

QUANTILES = (10, 50, 90)


def crossing_steps(model: str, mesh_path: str, rays: int, seed: int, medial_check: float, limit: int) -> dict:
    import jax
    import jax.numpy as jnp

    from dmf.apps.sources import load_field_source
    from dmf.geometry.exact import ExactMesh
    from dmf.geometry.mesh import Mesh, load_mesh
    from dmf.model import network
    from dmf.render.steps import medial_step
    from dmf.render.tracers import Tracer, trace
    from dmf.render.views import rays_from_sphere

    source = load_field_source(model=model)
    mesh = load_mesh(mesh_path)
    exact = ExactMesh(Mesh(source.to_field(mesh.vertices), mesh.faces))
    o, d = rays_from_sphere(source.bounds, rays, seed, 1.5)
    lo, hi = (np.asarray(b, np.float64) for b in source.bounds)
    t_max = float(np.max(np.linalg.norm(o - (lo + hi) / 2, axis=1))) + float(np.linalg.norm(hi - lo))
    oj, dj = jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32)
    medial_tracer = Tracer("medial", t_max=t_max, medial_check=medial_check)
    sphere = trace(source.field, source.params, oj, dj, medial_tracer.replace(kind="sphere"))
    medial = trace(source.field, source.params, oj, dj, medial_tracer)
    lost = np.flatnonzero(np.asarray(sphere.hit) & ~np.asarray(medial.hit))
    params = source.params
    values = jax.jit(lambda x: (network.apply(params, x), jax.vmap(jax.grad(lambda p: network.apply(params, p).sdf))(x)))
    cap = 10.0 * t_max
    # The box the training samples were drawn from (TrainConfig.box_pad: 0.1 each side, normalised units).
    box_lo, box_hi = lo - 0.1, hi + 0.1
    rows = []
    for r in lost[:limit]:
        t = 0.0
        for _ in range(medial_tracer.max_iterations):
            x = o[r] + t * d[r]
            out, grad = values(jnp.asarray(x[None], jnp.float32))
            phi, m = float(out.sdf[0]), float(network.signed_medial(out)[0])
            if phi <= medial_tracer.epsilon:
                break
            step = medial_tracer.understep * float(medial_step(out.sdf, grad, network.signed_medial(out), dj[r][None], cap)[0])
            segment = o[r] + np.linspace(t, t + step, 100)[:, None] * d[r]
            if np.any(exact.signed_distance(segment)[0] < 0):
                sdf, closest, face = exact.signed_distance(x[None])
                spoke = exact.spoke_direction(x[None], sdf, closest, face)[0]
                m_exact = float(exact.medial_field(x[None])[0][0])
                head, ad = np.asarray(out.grad[0], np.float64), np.asarray(grad[0], np.float64)
                rows.append({"phi": phi, "phi_exact": float(sdf[0]), "m": m, "m_exact": m_exact, "step": step,
                             "head_cos": float(head @ spoke / np.linalg.norm(head)), "head_norm": float(np.linalg.norm(head)),
                             "autodiff_cos": float(ad @ spoke / np.linalg.norm(ad)),
                             "autodiff_norm": float(np.linalg.norm(ad)),
                             "outside_box": float(np.any((x < box_lo) | (x > box_hi)))})
                break
            t += step
            if t > t_max:
                break
    return {"rays": rays, "sphere_hits": int(np.asarray(sphere.hit).sum()), "lost": int(lost.size), "steps": rows}


def summary(result: dict) -> list[str]:
    rows = result["steps"]
    lines = [f"{result['rays']} rays: sphere tracing hits {result['sphere_hits']}, medial loses {result['lost']}; "
             f"{len(rows)} first crossing steps found"]
    if not rows:
        return lines
    for key in rows[0]:
        v = np.asarray([row[key] for row in rows], np.float64)
        q = np.nanpercentile(np.where(np.isinf(v), np.nan, v), QUANTILES)
        lines.append(f"  {key:<14}" + "  ".join(f"p{p} {x:9.4f}" for p, x in zip(QUANTILES, q)))
    head = np.asarray([row["head_cos"] for row in rows])
    ad = np.asarray([row["autodiff_cos"] for row in rows])
    over = np.asarray([row["m"] > row["m_exact"] for row in rows])
    lines.append(f"  head more than 25° off: {np.mean(head < np.cos(np.radians(25))):.0%}; autodiff ∇Φ: "
                 f"{np.mean(ad < np.cos(np.radians(25))):.0%}; M > M*: {over.mean():.0%}")
    return lines


def add_model_and_ray_arguments(p: argparse.ArgumentParser) -> None:
    """--model, --mesh and `dmf compare --rays-from-sphere`'s ray count and seed (this and medial_trust)."""
    p.add_argument("--model", required=True)
    p.add_argument("--mesh", required=True)
    p.add_argument("--rays", type=int, default=20000)
    p.add_argument("--seed", type=int, default=0)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_model_and_ray_arguments(p)
    p.add_argument("--medial-check", type=float, default=0.0, help="the traced medial tracer's back-check (default 0)")
    p.add_argument("--limit", type=int, default=300, help="lost rays replayed at most (default 300)")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    print(f"load {os.getloadavg()[0]:.1f}")
    result = crossing_steps(args.model, args.mesh, args.rays, args.seed, args.medial_check, args.limit)
    for line in summary(result):
        print(line)
    if args.out:
        from dmf import atomic

        atomic.save_json(args.out, {"command": sys.argv, **result})
    return 0


if __name__ == "__main__":
    sys.exit(main())
