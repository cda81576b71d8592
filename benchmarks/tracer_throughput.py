"""Tracer throughput on a default-preset-sized network, the fixed 100-step baseline, and the BDF grid figures.

    python -m benchmarks.tracer_throughput [--res 512] [--repeats 3] [--model DIR] [--skip-network]
                                           [--grids 64] [--grid-mesh bunny_20k.ply] [--out results.json]
    python -m benchmarks.tracer_throughput --skip-network --grids --res 256 --compare 3   # issue 13 item 6

Compare section (--compare ROUNDS, issue 13 item 6): render rays/s of sphere and medial tracing, the fixed
100-step Φ-only baseline and a faithful copy of the release's tracer (all heads plus the autodiff input gradient
every step, 100 fixed steps, ×0.95), timed alternately in one process. (Issue 23 removed the previous tracer path
that this section also timed; its figures are docs/levers.md L1.)

Network section (docs/algorithms.md §2, issue 4 item 8):
- the network has `dmf.model.training.preset("default")`'s architecture. Without --model its backbone is the random
  initialisation and every head's output layer is fitted by ridge least squares to the exact fields of
  bunny_2k (Φ, ∇Φ direction, M⁻ and M⁺ from `dmf.geometry.exact`), so the field is bunny-shaped and the iteration
  counts are meaningful; with --model a trained model is used instead.
- rays/s for each tracer at RES² (the marching alone, and the full per-ray render with normals and shading),
  iterations, and the fraction of the dense-matmul peak (a jitted 2048² float32 matmul, measured in the
  same run) that the network evaluations reach (forward FLOPs × evaluations / time).
- the baseline: a fixed 100-step sphere tracer without early exit, as the DMF release runs it, on the same
  network and rays; the speed-up of ours over it.

Grid section: for each N, SDF/raw-BDF/corrected-BDF grid generation times from `--grid-mesh`, mean iterations
of sphere tracing (discrete SDF) and backface tracing (raw and corrected BDF) over 4 orbit views at caps 32 and
1000, the share of the raw BDF's iteration gain that the correction loses, and IoU/normal angle of the
corrected BDF against the discrete SDF. Medians over --repeats; the machine is shared, so see `uptime`.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from dmf.atomic import save_text
from dmf.fields import field_from_network, grids
from dmf.fields.grids import field_from_grid
from dmf.geometry import shared_mesh
from dmf.geometry.exact import ExactMesh
from dmf.geometry.mesh import load_normalized_mesh
from dmf.model import network, training
from dmf.model.model_io import load_model
from dmf.render import render, render_rays
from dmf.render.camera import camera_rays, orbit
from dmf.render.tracers import Tracer, march_queue, medial_step


def _compiled(fn, *args):
    """AOT-compile fn for args; returns (callable, compile seconds) so timed runs exclude compilation."""
    t0 = time.perf_counter()
    c = jax.jit(fn).lower(*args).compile()
    return c, time.perf_counter() - t0


def _timed(fn, repeats):
    times = []
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


_MATMUL = {}


def matmul_peak(runs: int = 5) -> float:
    """Dense-matmul FLOP/s of a jitted 2048² float32 matmul: the best of `runs` (the least contended one on a
    shared machine). Measured again beside every timed item, since the machine's load changes."""
    if not _MATMUL:
        a = jax.random.normal(jax.random.PRNGKey(0), (2048, 2048), jnp.float32)
        b = jax.random.normal(jax.random.PRNGKey(1), (2048, 2048), jnp.float32)
        f = jax.jit(lambda x, y: x @ y)
        f(a, b).block_until_ready()
        _MATMUL.update(f=f, a=a, b=b)
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        _MATMUL["f"](_MATMUL["a"], _MATMUL["b"]).block_until_ready()
        times.append(time.perf_counter() - t0)
    return 2 * 2048 ** 3 / min(times)


def forward_flops(params, heads=("sdf", "grad", "medial_inner", "medial_outer")) -> int:
    """2·fan_in·fan_out per dense layer of the Fourier projection, the backbone and the given heads. The
    sphere-type tracers read only Φ, and XLA drops the unused heads, so they cost the backbone + Φ head."""
    total = 0
    for leaf_path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        names = [getattr(k, "key", "") for k in leaf_path]
        if names[-1] in ("w", "B") and leaf.ndim == 2 and (names[0] != "heads" or names[1] in heads):
            total += 2 * leaf.shape[0] * leaf.shape[1]
    return int(total)


def _hidden(layers, h, beta, drop_last):
    names = sorted(layers, key=lambda k: int(k.split("_")[1]))
    if drop_last:
        names = names[:-1]
    for name in names:
        h = jax.nn.softplus(beta * (h @ layers[name]["w"] + layers[name]["b"][None, :])) / beta
    return h


def fitted_default_network(seed: int = 0, n_points: int = 12000):
    """The default preset's architecture, random backbone, output layers fitted to bunny_2k's exact fields."""
    config = training.preset("default").network
    params = network.init(jax.random.PRNGKey(seed), config)
    mesh, _ = load_normalized_mesh(shared_mesh("bunny_2k.ply"))
    exact = ExactMesh(mesh)
    rng = np.random.default_rng(seed)
    surf, _ = exact.sample_surface(n_points // 2, seed)
    x = np.concatenate([surf + rng.normal(scale=0.03, size=surf.shape),
                        rng.uniform(-0.6, 0.6, size=(n_points - len(surf), 3))])
    phi, closest, _ = exact.signed_distance(x)
    spoke = exact.spoke_direction(x)
    grad = spoke * np.sign(phi)[:, None]
    cap = float(params["constants"]["exterior_cap"])
    m, _, _ = exact.medial_field(x, cap=cap)
    # dmf.model.network's medial heads predict a radius h (M = smooth max(h, |Φ|)): h⁻ = softplus(z⁻), h⁺ = cap·σ(z⁺).
    radius = np.clip(np.nan_to_num(m, posinf=cap), 1e-3, None)
    outer = np.clip(radius / cap, 1e-3, 0.999)
    targets = {"sdf": phi[:, None], "grad": grad,
               "medial_inner": np.log(np.expm1(np.clip(radius, 1e-3, 5.0)))[:, None],
               "medial_outer": np.log(outer / (1 - outer))[:, None]}
    weights = {"sdf": np.ones(len(x)), "grad": np.ones(len(x)), "medial_inner": (phi < 0).astype(float),
               "medial_outer": (phi > 0).astype(float)}
    beta = float(params["constants"]["softplus_beta"])
    h = _hidden(params["backbone"], network.encode(params, jnp.asarray(x, jnp.float32)), beta, drop_last=False)
    heads = dict(params["heads"])
    for name, target in targets.items():
        layers = dict(heads[name])
        feats = np.asarray(_hidden(layers, h, beta, drop_last=True), np.float64)
        a = np.concatenate([feats, np.ones((len(feats), 1))], 1) * weights[name][:, None]
        w = np.linalg.solve(a.T @ a + 1e-5 * np.eye(a.shape[1]), a.T @ (target * weights[name][:, None]))
        last = sorted(layers, key=lambda k: int(k.split("_")[1]))[-1]
        layers[last] = {"w": jnp.asarray(w[:-1], jnp.float32), "b": jnp.asarray(w[-1], jnp.float32)}
        heads[name] = layers
    params = dict(params, heads=heads)
    fit = np.asarray(network.apply(params, jnp.asarray(x, jnp.float32)).sdf)
    near = np.abs(phi) < 0.05
    return params, {"sdf_mae": float(np.abs(fit - phi).mean()), "sdf_mae_near": float(np.abs(fit - phi)[near].mean()),
                    "config": config.as_dict(), "source": "random backbone, ridge-fitted heads (bunny_2k)"}


def fixed_step_baseline(field, params, origins, directions, steps: int, chunk: int):
    """The release's tracer: `steps` sphere-tracing steps for every ray, no early exit."""

    def chunk_fn(od):
        o, d = od

        def body(_, t):
            return t + field.sdf(params, o + t[:, None] * d)

        return jax.lax.fori_loop(0, steps, body, jnp.zeros(o.shape[0], jnp.float32))

    n = origins.shape[0]
    k = n // chunk
    return jax.lax.map(chunk_fn, (origins.reshape(k, chunk, 3), directions.reshape(k, chunk, 3))).reshape(n)


def release_baseline(params, origins, directions, steps: int = 100, chunk: int = 4096):
    """A faithful copy of the DMF release's medial tracer (`rendering.py`, `trace_rays`; /work/shared/reference
    PEERS.md): `steps` fixed steps for every ray, no early exit; each step evaluates all four heads plus the
    autodiff input gradient (`with_sdf_grad`), centres the medial sphere with the gradient head, and multiplies
    the step by 0.95; a ray is converged (frozen) at |Φ| < 1e-4 or t > 4. Under one jax.jit (the release's loop
    is eager Python, 2.5× slower again). The autodiff gradient is carried as the normal, so XLA keeps it."""
    cap = 10.0 * 4.0

    def chunk_fn(od):
        o, d = od

        def body(_, carry):
            t, _normal = carry
            x = o + t[:, None] * d
            out, vjp = jax.vjp(lambda p: network.apply(params, p), x)
            (grad,) = vjp(network.NetworkOutput(jnp.ones_like(out.sdf), jnp.zeros_like(out.grad),
                                                jnp.zeros_like(out.sdf), jnp.zeros_like(out.sdf)))
            phi = out.sdf
            converged = (jnp.abs(phi) < 1e-4) | (t > 4.0)
            forward = medial_step(phi, out.grad, network.signed_medial(out), d, cap)
            step = jnp.where(phi > 0, forward, phi) * 0.95
            return jnp.where(converged, t, t + step), grad

        return jax.lax.fori_loop(0, steps, body, (jnp.zeros(o.shape[0], jnp.float32), jnp.zeros_like(o)))

    n = origins.shape[0]
    k = n // chunk
    t, normal = jax.lax.map(chunk_fn, (origins.reshape(k, chunk, 3), directions.reshape(k, chunk, 3)))
    return t.reshape(n), normal.reshape(n, 3)


def compare_section(args, rounds: int):
    """Issue 13 item 6: rays/s of the full per-ray render (march, Newton step, normals, shading) for sphere and
    medial tracing, with the fixed 100-step Φ-only baseline and the release-faithful baseline, timed alternately
    round after round in one process; medians of the per-round rays/s. The fixed-step baselines do the same work for every ray,
    so they are timed on the first --baseline-rays rays of the view (a multiple of their chunk, min(4096, rays))."""
    if args.model:
        params, _ = load_model(args.model)
        source = f"trained model {args.model}"
    else:
        params, info = fitted_default_network()
        source = info["source"]
    field = field_from_network()
    origins, directions = camera_rays(orbit(30.0, 20.0, 1.6, fov_degrees=40.0, width=args.res))
    n = int(origins.shape[0])
    nb = int(min(args.baseline_rays, n))
    ob, db = origins[:nb], directions[:nb]
    bc = min(4096, nb)
    fns, rays, iters = {}, {}, {}
    for kind in ("sphere", "medial"):
        tr = Tracer(kind, epsilon=1e-4, t_max=4.0, max_iterations=100, lanes=args.lanes)
        fns[kind] = (_compiled(lambda p, o, d, tr=tr: render_rays(field, p, o, d, tr, chunk_size=args.chunk),
                               params, origins, directions)[0], (params, origins, directions))
        rays[kind] = n
    fns["fixed 100 steps, Φ only"] = (_compiled(lambda p, o, d: fixed_step_baseline(field, p, o, d, 100, bc),
                                                params, ob, db)[0], (params, ob, db))
    fns["release (all heads + ∇Φ, 100 steps)"] = (_compiled(lambda p, o, d: release_baseline(p, o, d, chunk=bc),
                                                            params, ob, db)[0], (params, ob, db))
    rays["fixed 100 steps, Φ only"] = rays["release (all heads + ∇Φ, 100 steps)"] = nb
    load_start = os.getloadavg()
    times = {k: [] for k in fns}
    outputs = {}
    for _ in range(rounds):
        for k, (f, a) in fns.items():
            t, outputs[k] = _timed(lambda: f(*a), 1)
            times[k].append(t)
    load_end = os.getloadavg()
    per_round = {k: [rays[k] / t for t in v] for k, v in times.items()}
    rate = {k: float(np.median(v)) for k, v in per_round.items()}
    ratio = lambda a, b: float(np.median([x / y for x, y in zip(per_round[a], per_round[b])]))  # noqa: E731
    for k in ("sphere", "medial"):
        o = outputs[k]
        iters[k] = {"iterations_mean": float(np.asarray(o.iterations).mean()),
                    "hit_fraction": float(np.asarray(o.hit).mean())}
    out = {"source": source, "res": args.res, "rays": n, "baseline_rays": nb, "rounds": rounds, "lanes": args.lanes,
           "chunk": args.chunk, "load_start": load_start, "load_end": load_end, "times_s": times,
           "rays_per_s": rate, "tracing": iters, "medial_over_sphere": ratio("medial", "sphere")}
    lines = [f"rays/s at {args.res}², medians of {rounds} interleaved rounds (load {load_start[0]:.2f} → "
             f"{load_end[0]:.2f}; {source}):",
             f"  {'':38s} {'rays/s':>9s}  iterations  hit"]
    for k, r in rate.items():
        it = iters.get(k)
        extra = f"  {it['iterations_mean']:10.2f}  {it['hit_fraction']:.3f}" if it else f"  (first {nb} rays)"
        lines.append(f"  {k:38s} {r:9.0f}{extra}")
    lines.append(f"  medial/sphere x{out['medial_over_sphere']:.2f}")
    print("\n".join(lines), file=sys.stderr)
    return out


def interleaved_ratio(args, rounds: int):
    """Ours (sphere and medial marching through the lane pool) against the fixed 100-step baseline, timed
    alternately round after round on the same network and rays, so that a shared machine's changing load hits
    both alike; the median of the per-round ratios."""
    params, info = fitted_default_network() if not args.model else (None, None)
    if args.model:
        params, _ = load_model(args.model)
    field = field_from_network()
    origins, directions = camera_rays(orbit(30.0, 20.0, 1.6, fov_degrees=40.0, width=args.res))
    fns = {"baseline": _compiled(lambda p, o, d: fixed_step_baseline(field, p, o, d, 100, args.chunk),
                                 params, origins, directions)[0]}
    for kind in ("sphere", "medial"):
        tr = Tracer(kind, epsilon=1e-4, t_max=4.0, max_iterations=100, lanes=args.lanes)
        fns[kind] = _compiled(lambda p, o, d, tr=tr: march_queue(field, p, o, d, tr, tr.lanes), params, origins, directions)[0]
    times = {k: [] for k in fns}
    for _ in range(rounds):
        for k, f in fns.items():
            t, _ = _timed(lambda: f(params, origins, directions), 1)
            times[k].append(t)
    ratios = {k: [b / t for b, t in zip(times["baseline"], times[k])] for k in ("sphere", "medial")}
    out = {"rays": int(origins.shape[0]), "times": times, "ratios": ratios,
           "median_ratio": {k: float(np.median(v)) for k, v in ratios.items()}}
    print(f"interleaved over {rounds} rounds at {args.res}²: baseline/sphere x{out['median_ratio']['sphere']:.2f}, "
          f"baseline/medial x{out['median_ratio']['medial']:.2f} ({times})", file=sys.stderr)
    return out


def network_section(args, repeats):
    if args.model:
        params, cfg = load_model(args.model)
        info = {"source": f"trained model {args.model}", "config": cfg.get("network")}
    else:
        t0 = time.perf_counter()
        params, info = fitted_default_network()
        info["fit_s"] = time.perf_counter() - t0
    field = field_from_network()
    cam = orbit(30.0, 20.0, 1.6, fov_degrees=40.0, width=args.res)
    origins, directions = camera_rays(cam)
    n = origins.shape[0]
    flops_all = forward_flops(params)
    flops_sdf = forward_flops(params, heads=("sdf",))
    peak = matmul_peak()
    print(f"matmul peak {peak / 1e9:.1f} GFLOP/s; network forward {flops_all} FLOP/point ({flops_sdf} for Φ only)",
          file=sys.stderr)
    results = {"network": info, "rays": n, "forward_flops_per_point": flops_all, "forward_flops_sdf_only": flops_sdf,
               "matmul_peak_flops": peak, "tracers": {}}
    eps, t_max, cap = 1e-4, 4.0, 100
    for kind in ("sphere", "relaxed", "enhanced", "medial"):
        flops = flops_all if kind == "medial" else flops_sdf
        tr = Tracer(kind, epsilon=eps, t_max=t_max, max_iterations=cap, lanes=args.lanes)
        march, compile_s = _compiled(lambda p, o, d, tr=tr: march_queue(field, p, o, d, tr, tr.lanes),
                                     params, origins, directions)
        peak_here = matmul_peak()
        march_s, (_, hit, iters) = _timed(lambda: march(params, origins, directions), repeats)
        peak_here = max(peak_here, matmul_peak())
        if kind in ("sphere", "medial"):
            full, _ = _compiled(lambda p, o, d, tr=tr: render_rays(field, p, o, d, tr, chunk_size=args.chunk),
                                params, origins, directions)
            full_s, _ = _timed(lambda: full(params, origins, directions), repeats)
        else:
            full_s = float("nan")
        evals = int(np.asarray(iters).sum())
        rec = {"march_s": march_s, "march_rays_per_s": n / march_s, "render_s": full_s, "render_rays_per_s": n / full_s,
               "compile_s": compile_s, "iterations_mean": float(np.asarray(iters).mean()),
               "iterations_hit_mean": float(np.asarray(iters)[np.asarray(hit)].mean()) if np.any(hit) else float("nan"),
               "hit_fraction": float(np.asarray(hit).mean()), "evaluations": evals,
               "matmul_peak_beside": peak_here, "march_flops_fraction_of_peak": evals * flops / march_s / peak_here}
        results["tracers"][kind] = rec
        print(f"{kind:9s} march {n / march_s:9.0f} rays/s ({march_s:.2f} s, {rec['march_flops_fraction_of_peak']:.1%} of peak), "
              f"render {n / full_s:9.0f} rays/s, iterations {rec['iterations_mean']:.2f} (hit {rec['iterations_hit_mean']:.2f}), "
              f"hit {rec['hit_fraction']:.3f}", file=sys.stderr)
    # The same sphere tracer as vmapped per-ray while loops (each chunk runs until its slowest ray is done).
    tr = Tracer("sphere", epsilon=eps, t_max=t_max, max_iterations=cap, lanes=0)
    vm, _ = _compiled(lambda p, o, d: render_rays(field, p, o, d, tr, chunk_size=args.chunk), params, origins, directions)
    vm_s, _ = _timed(lambda: vm(params, origins, directions), repeats)
    results["sphere_vmapped_while_render_s"] = vm_s
    # The baseline: 100 fixed steps for every ray.
    base, _ = _compiled(lambda p, o, d: fixed_step_baseline(field, p, o, d, 100, args.chunk), params, origins, directions)
    peak_here = matmul_peak()
    base_s, _ = _timed(lambda: base(params, origins, directions), repeats)
    peak_here = max(peak_here, matmul_peak())
    results["baseline_fixed_100_s"] = base_s
    results["baseline_matmul_peak_beside"] = peak_here
    results["baseline_flops_fraction_of_peak"] = 100 * n * flops_sdf / base_s / peak_here
    results["sphere_vmapped_while_speedup_vs_fixed_100"] = base_s / vm_s
    for kind, rec in results["tracers"].items():
        rec["speedup_vs_fixed_100_march"] = base_s / rec["march_s"]
        rec["speedup_vs_fixed_100_render"] = base_s / rec["render_s"]
    print(f"baseline fixed 100 steps: {base_s:.2f} s ({n / base_s:.0f} rays/s, "
          f"{results['baseline_flops_fraction_of_peak']:.1%} of peak); vmapped-while sphere render {vm_s:.2f} s",
          file=sys.stderr)
    for kind, rec in results["tracers"].items():
        print(f"  {kind:9s} speed-up over the baseline: march x{rec['speedup_vs_fixed_100_march']:.1f}, "
              f"render x{rec['speedup_vs_fixed_100_render']:.1f}", file=sys.stderr)
    return results


def grid_section(args, repeats):
    given = pathlib.Path(args.grid_mesh)
    mesh, _ = load_normalized_mesh(given if given.is_file() else shared_mesh(args.grid_mesh))
    exact = ExactMesh(mesh)
    out = {"mesh": args.grid_mesh, "faces": int(len(mesh.faces)), "resolutions": {}}
    render_jit = jax.jit(render)
    for n in args.grids:
        t0 = time.perf_counter()
        grid, info = grids.sample_mesh_grids(exact, n, raw_bdf=True)
        grid = grid._replace(bdf_raw=grid.bdf)
        corrected, cinfo = grids.correct_bdf(exact, grid, subdivisions=args.subdivisions, progress=True)
        info.update(cinfo)
        info["total_s"] = time.perf_counter() - t0
        rec = {"generation": info, "caps": {}}
        views = [orbit(az, 20.0, 2.0, width=args.grid_res) for az in (0.0, 90.0, 180.0, 270.0)]
        for cap in (32, 1000):
            it = {"sdf": [], "raw": [], "raw_band": [], "corrected": []}
            quality = []
            for cam in views:
                kw = dict(epsilon=1e-4, t_max=4.0, max_iterations=cap)
                ims = render_jit(field_from_grid("sdf"), grid, cam, Tracer("sphere", **kw))
                imr = render_jit(field_from_grid("bdf"), grids.with_bdf(grid, grid.bdf_raw), cam, Tracer("backface", **kw))
                imc = render_jit(field_from_grid("bdf"), grids.with_bdf(corrected, corrected.bdf), cam, Tracer("backface", **kw))
                imb = render_jit(field_from_grid("bdf"), grids.with_bdf(corrected, corrected.bdf_raw_band), cam, Tracer("backface", **kw))
                for key, im in (("sdf", ims), ("raw", imr), ("raw_band", imb), ("corrected", imc)):
                    it[key].append(float(np.asarray(im.iterations).mean()))
                hs, hc = np.asarray(ims.hit), np.asarray(imc.hit)
                both = hs & hc
                cos = np.clip(np.sum(np.asarray(ims.normal)[both] * np.asarray(imc.normal)[both], -1), -1, 1)
                quality.append({"iou": float((hs & hc).sum() / (hs | hc).sum()),
                                "median_normal_deg": float(np.median(np.degrees(np.arccos(cos)))),
                                "iou_raw": float((hs & np.asarray(imr.hit)).sum() / (hs | np.asarray(imr.hit)).sum()),
                                "iou_raw_band": float((hs & np.asarray(imb.hit)).sum() / (hs | np.asarray(imb.hit)).sum())})
            means = {k: float(np.mean(v)) for k, v in it.items()}
            gain = means["sdf"] - means["raw_band"]
            lost = (means["corrected"] - means["raw_band"]) / gain if gain > 0 else None
            rec["caps"][cap] = {"iterations_mean": means, "per_view": it, "raw_band_gain_lost": lost, "quality": quality}
            print(f"grid {n}³ cap {cap}: iterations sdf {means['sdf']:.2f}, raw bdf {means['raw']:.2f}, raw bdf with "
                  f"the SDF band {means['raw_band']:.2f}, corrected {means['corrected']:.2f}; share of the raw (banded) "
                  f"gain lost: {'n/a' if lost is None else f'{lost:.0%}'}; IoU {min(q['iou'] for q in quality):.4f}, "
                  f"median normal {max(q['median_normal_deg'] for q in quality):.3f}° "
                  f"(raw IoU {min(q['iou_raw'] for q in quality):.4f})", file=sys.stderr)
        print(f"grid {n}³ generation: sdf {info['sdf_s']:.1f} s, raw bdf {info['raw_bdf_s']:.1f} s, correction "
              f"{info['correction_s']:.1f} s", file=sys.stderr)
        out["resolutions"][n] = rec
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--res", type=int, default=512)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--lanes", type=int, default=4096)
    p.add_argument("--chunk", type=int, default=16384)
    p.add_argument("--model", default=None)
    p.add_argument("--skip-network", action="store_true")
    p.add_argument("--grids", type=int, nargs="*", default=[64])
    p.add_argument("--grid-mesh", default="bunny_20k.ply", help="a mesh of ../shared/meshes, or a mesh path")
    p.add_argument("--grid-res", type=int, default=256)
    p.add_argument("--subdivisions", type=int, default=2)
    p.add_argument("--interleave", type=int, default=0, metavar="ROUNDS",
                   help="also time sphere/medial against the baseline alternately for ROUNDS rounds")
    p.add_argument("--compare", type=int, default=0, metavar="ROUNDS",
                   help="issue 13 item 6: sphere/medial render against both baselines, ROUNDS rounds")
    p.add_argument("--baseline-rays", type=int, default=16384,
                   help="--compare: rays of the view that the fixed-step baselines trace (a multiple of 4096, "
                        "or fewer)")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    results = {"machine": os.uname().nodename, "cpus": os.cpu_count(), "jax": jax.__version__,
               "devices": [str(d) for d in jax.devices()], "load_average_start": os.getloadavg()}
    if not args.skip_network:
        results["network"] = network_section(args, args.repeats)
    if args.compare:
        results["compare"] = compare_section(args, args.compare)
    if args.interleave:
        results["interleaved"] = interleaved_ratio(args, args.interleave)
    if args.grids:
        results["grids"] = grid_section(args, args.repeats)
    results["load_average_end"] = os.getloadavg()
    text = json.dumps(results, indent=2, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))
    if args.out:
        save_text(args.out, text + "\n")
    print(text)


if __name__ == "__main__":
    main()
