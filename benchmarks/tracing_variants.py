"""Medial tracer variants on one scene's trained model: iterations, depth agreement and tunnelling.

    python -m benchmarks.tracing_variants [--scene bunny_20k] [--res 160] [--views 8]
                                          [--variant JSON ...] [--models out/models]

Each variant is a JSON dict of `dmf.render.tracers.Tracer` fields for the medial tracer (e.g. '{"medial_check": 1.0}',
'{"understep": 1.0}', '{"medial_scale": 0.8}'), plus "cone": c, which sets the hit test of *both* tracers to
|f| < ε + cone·t with the pixel footprint (c × half a pixel's angle, ε = that footprint at the near side of the
bounding sphere). Rays, views and the exact-hit reference are those of experiments.tracing_iterations (default
preset model, trained and cached there if missing). Prints one line per variant: ST and medial mean iterations,
their ratio, depth agreement, tunnelling and sphere tracing's own tunnelling.
"""
from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np

from dmf.fields import field_from_network
from dmf.geometry import MeshGeometry, shared_mesh
from dmf.model.training import trained_model
from dmf.render.camera import camera_rays
from dmf.render.metrics import view_metrics
from dmf.render.tracers import Tracer
from dmf.render.views import bounding_sphere_start, framed_views, render_rays_np

DEFAULT_VARIANTS = ['{}', '{"understep": 1.0}', '{"medial_scale": 0.8}', '{"medial_check": 1.0, "medial_retry": 0.0}',
                    '{"medial_check": 1.0}', '{"medial_check": 1.5}', '{"medial_check": 1.0, "understep": 1.0}',
                    '{"cone": 1.0}', '{"medial_check": 1.0, "cone": 1.0}']


MAX_ITERATIONS = 100


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="bunny_20k", help="a mesh in ../shared/meshes (no suffix) or a mesh path")
    ap.add_argument("--res", type=int, default=160)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--variant", nargs="+", default=DEFAULT_VARIANTS)
    ap.add_argument("--models", type=pathlib.Path, default=pathlib.Path("out/models"))
    args = ap.parse_args(argv)
    path = pathlib.Path(args.scene)
    if not path.is_file():
        path = shared_mesh(f"{args.scene}.ply")
    if not path.is_file():
        raise SystemExit(f"no mesh {args.scene!r} (looked for {path})")
    geometry = MeshGeometry(path)
    model = trained_model(geometry, path, "default", args.models, 0, show_progress=True)
    field = field_from_network()
    lo, hi = geometry.lo, geometry.hi
    centre = (lo + hi) / 2
    radius = 1.05 * float(np.linalg.norm(hi - lo)) / 2
    cams, _, distance = framed_views((lo, hi), args.views, args.res)
    half_pixel = float(cams[0].tan_half_fov) / args.res  # half of one pixel's angle (2·tan(fov/2)/res)
    rays = []
    for cam in cams:
        o, d = (np.asarray(a, np.float64) for a in camera_rays(cam))
        start, entered, _ = bounding_sphere_start(o, d, centre, radius)
        _, exact_hit, _ = geometry.exact.ray_first_hit(start, d)
        rays.append((start, d, entered, np.asarray(exact_hit, bool) & entered))

    def tracers(variant: dict):
        variant = dict(variant)
        cone = float(variant.pop("cone", 0.0))
        base = {"epsilon": 1e-4, "t_max": 2 * radius, "max_iterations": MAX_ITERATIONS}
        if cone:
            base.update(cone=cone * half_pixel, epsilon=max(1e-4, cone * half_pixel * (distance - radius)))
        return Tracer("sphere", **base), Tracer("medial", **{**base, **variant})

    print(f"{path.name}, {args.views} views at {args.res}², model {model.directory}")
    for text in args.variant:
        sphere_tr, medial_tr = tracers(json.loads(text))
        keys = ("sphere_mean", "medial_mean", "depth_agreement", "tunnelling", "sphere_tunnelling")
        sums = np.zeros(len(keys))
        for start, d, entered, exact_hit in rays:
            s = render_rays_np(field, model.params, start, d, sphere_tr)
            m = render_rays_np(field, model.params, start, d, medial_tr)
            metrics = view_metrics(s, m, exact_hit, entered, max_iterations=MAX_ITERATIONS)
            sums += [metrics[k] for k in keys]
        st, med, agree, tun, st_tun = sums / len(rays)
        print(f"{text}: ST {st:.3f}, medial {med:.3f}, ratio {med / st:.3f}, depth agreement {agree:.4f}, "
              f"tunnelling {100 * tun:.3f}%, ST tunnelling {100 * st_tun:.3f}%", flush=True)


if __name__ == "__main__":
    main()
