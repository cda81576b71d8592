"""What the medial tracer may trust of a learned field: its settings against sphere tracing of the same model.

    python -m benchmarks.medial_trust --model DIR --mesh MESH [--rays 20000] [--seed 0]
                                      [--settings SETTING ...] [--out R.json]

A setting is `direction/trust/k=v,...`:
- direction: `autodiff` (the library's: the sphere's centre along the autodiff ∇Φ) or `head` (along the
  network's gradient head, the release's choice, which the library used before issue 24);
- trust: `box` (the library's: M = |Φ| outside the box the training samples came from,
  `dmf.model.model_io.sample_box`), `none` (M as learned everywhere), or `gradient=τ` (M = |Φ| where
  |‖g‖ − 1| > τ, g the direction's vector: a distance field's gradient is a unit vector);
- then any `dmf.render.tracers.Tracer` fields, such as `medial_check=0` (the library's default is 1) or
  `understep=0.9`.

The rays are `dmf compare --rays-from-sphere`'s and the metrics `dmf.render.metrics.tracing_metrics`'s (lost,
same depth, misses against the exact mesh of both tracers, iterations per hit and their ratio). docs/levers.md
L6 is this benchmark's table on spot_2k.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys

import numpy as np

DEFAULT_SETTINGS = ("head/none/medial_check=0", "head/none", "autodiff/none/medial_check=0", "autodiff/none",
                    "autodiff/gradient=0.1", "autodiff/gradient=0.2", "autodiff/box/medial_check=0", "autodiff/box")


def parse_setting(text: str) -> tuple[str, str, dict]:
    parts = text.split("/")
    if len(parts) not in (2, 3) or parts[0] not in ("autodiff", "head"):
        raise SystemExit(f"medial_trust: bad setting {text!r} (direction/trust[/k=v,...])")
    trust = parts[1]
    if not (trust in ("none", "box") or trust.startswith("gradient=")):
        raise SystemExit(f"medial_trust: bad trust {trust!r} (none, box or gradient=TAU)")
    options = {}
    for item in (parts[2].split(",") if len(parts) == 3 and parts[2] else []):
        key, value = item.split("=")
        options[key] = float(value)
    return parts[0], trust, options


def variant_field(direction: str, trust: str, params, box):
    """The network's field with the sphere's direction and the region where its M is trusted."""
    import jax.numpy as jnp

    from dmf.fields.field import field_from_network
    from dmf.model import network

    base = field_from_network(params, box if trust == "box" else None)
    if direction == "autodiff" and not trust.startswith("gradient="):
        return base

    def direction_of(x, g_autodiff):
        return network.apply(params, x).grad if direction == "head" else g_autodiff

    def trusted(g, phi, m):
        if trust.startswith("gradient="):
            tau = float(trust.split("=")[1])
            return jnp.where(jnp.abs(jnp.linalg.norm(g, axis=-1) - 1.0) <= tau, m, jnp.abs(phi))
        return m

    def medial(p, x):
        phi, g, m = base.medial(p, x)
        g = direction_of(x, g)
        return phi, g, trusted(g, phi, m)

    def medial_outside(p, x):
        phi, g, m, features = base.medial_outside(p, x)
        g = direction_of(x, g)
        return phi, g, trusted(g, phi, m), features

    return dataclasses.replace(base, name=f"{base.name}:{direction}:{trust}", medial=medial,
                               medial_outside=medial_outside)


def run(model: str, mesh_path: str, rays: int, seed: int, settings: list[str]) -> list[dict]:
    import jax.numpy as jnp

    from dmf.apps.sources import load_field_source
    from dmf.geometry.exact import ExactMesh
    from dmf.geometry.mesh import Mesh, load_mesh
    from dmf.model import model_io
    from dmf.render.metrics import same_depth_tolerance, tracing_metrics
    from dmf.render.tracers import Tracer, trace
    from dmf.render.views import rays_from_sphere

    source = load_field_source(model=model)
    box = model_io.sample_box(model_io.load_model_config(model))
    mesh = load_mesh(mesh_path)
    exact = ExactMesh(Mesh(source.to_field(mesh.vertices), mesh.faces))
    o, d = rays_from_sphere(source.bounds, rays, seed, 1.5)
    lo, hi = (np.asarray(b, np.float64) for b in source.bounds)
    t_max = float(np.max(np.linalg.norm(o - (lo + hi) / 2, axis=1))) + float(np.linalg.norm(hi - lo))
    t_exact, exact_hit, _ = exact.ray_first_hit(o, d)
    exact_hit = exact_hit & (t_exact <= t_max)
    oj, dj = jnp.asarray(o, jnp.float32), jnp.asarray(d, jnp.float32)
    reference = trace(source.field, source.params, oj, dj, Tracer("sphere", t_max=t_max))
    ref = {"hit": np.asarray(reference.hit), "depth": np.asarray(reference.t), "iterations": np.asarray(reference.iterations)}
    tolerance = same_depth_tolerance(source.bounds)
    rows = []
    for text in settings:
        direction, trust, options = parse_setting(text)
        field = variant_field(direction, trust, source.params, box)
        out = trace(field, source.params, oj, dj, Tracer("medial", t_max=t_max, **options))
        traced = {"hit": np.asarray(out.hit), "depth": np.asarray(out.t), "iterations": np.asarray(out.iterations)}
        rows.append({"setting": text, **tracing_metrics(ref, traced, tolerance, exact_hit=exact_hit)})
        m = rows[-1]
        print(f"{text:<34} lost {100 * m['lost']:6.3f}%  same depth {100 * m['same_depth']:6.2f}%  "
              f"ST misses {100 * m['reference_exact_misses']:5.3f}%  medial misses {100 * m['exact_misses']:5.3f}%  "
              f"ratio {m['ratio_per_hit']:.3f}", flush=True)
    return rows


def main(argv=None) -> int:
    from benchmarks.lost_rays import add_model_and_ray_arguments

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_model_and_ray_arguments(p)
    p.add_argument("--settings", nargs="+", default=list(DEFAULT_SETTINGS))
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    for text in args.settings:
        parse_setting(text)  # every setting checked before any tracing
    print(f"load {os.getloadavg()[0]:.1f}")
    rows = run(args.model, args.mesh, args.rays, args.seed, args.settings)
    if args.out:
        from dmf import atomic

        atomic.save_json(args.out, {"command": sys.argv, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
