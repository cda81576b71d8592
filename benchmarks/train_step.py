"""The cost of one training step, and the levers of issue 13 that change it, measured in one process.

    python -m benchmarks.train_step [--preset default] [--mesh PATH | --scene torus] [--rounds 5]
                                    [--fixed-iterations 30] [--fixed-seconds 20] [--skip-levers]

The objective is the library's own (`training.make_objective` on pools from `training.build_pools`, the LBFGS
phase's batch scale; the SGD phase's objective at scale 1 where the preset has SGD steps), on one fixed batch
key and progress 1, from the initial parameters `training.train` would start from. The pools are the preset's
with their sizes divided by --pool-divisor (default 10, never below a batch): the step indexes them, so their
size does not change its cost, only the time to build them. Default mesh: bunny_20k of the shared folder, else
the built-in torus scene.

Printed, with rounds interleaved (each round times every row once, so load drifts hit all rows alike; medians
over rounds; `uptime`-style load before and after):
- per objective variant: ms per objective value and per value-and-gradient (medians), their ratio, ms per
  jaxopt LBFGS iteration (the mean over the row's iterations, i.e. throughput, the median beside it; the
  library's `training.make_lbfgs`: zoom, maxls 20, history 20; the state is reset every `lbfgs_rotate`
  iterations as training does), achieved GFLOP/s of value-and-gradient (FLOPs from XLA's
  `cost_analysis()` of the compiled value-and-gradient) and its share of a jitted 2048² float32 matmul's
  GFLOP/s measured in the same rounds, and the max relative difference of value and parameter gradient from
  the library default (float32 tolerance is ~1e-6 for the value, ~1e-4 for a gradient);
- objective executions per solver iteration, counted by a `jax.debug.callback` inside the objective of a
  jitted solver update (it fires once per executed value or value-and-gradient in the compiled program,
  while-loop trials included), checked against jaxopt's own num_fun_eval/num_grad_eval;
- line-search settings of jaxopt.LBFGS on the default objective: executions per iteration, ms per iteration,
  the loss after --fixed-iterations iterations and after --fixed-seconds seconds of solver time from the same
  initial parameters and batch (time slices of 2 s round-robin over the settings, so each setting's seconds
  come from the same stretch of load);
- the preset's SGD solver (`training.make_solver`) where it has steps.
The variants are options of the library (losses.loss_terms(input_gradient=, activation=)); no default changes.
"""
from __future__ import annotations

import argparse
import dataclasses as dc
import os
import sys
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from dmf.geometry import load_geometry, shared_mesh
from dmf.model import losses, network, training

with warnings.catch_warnings():  # as dmf.model.training.solvers does: the unmaintained-library notice says nothing here
    warnings.filterwarnings("ignore", message=".*JAXopt is no longer maintained.*", category=DeprecationWarning)
    import jaxopt

MATMUL_N = 2048


def _load() -> str:
    return "load " + " ".join(f"{v:.2f}" for v in os.getloadavg())


def _flops(compiled) -> float | None:
    """XLA's FLOP count of a compiled function, where the backend reports one."""
    try:
        cost = compiled.cost_analysis()
    except Exception:  # noqa: BLE001  (backends without cost analysis)
        return None
    if isinstance(cost, (list, tuple)):
        cost = cost[0] if cost else None
    if not cost or "flops" not in cost:
        return None
    return float(cost["flops"])


def _block(x):
    return jax.block_until_ready(x)


def _time(fn, *args) -> tuple[float, object]:
    t0 = time.perf_counter()
    out = _block(fn(*args))
    return time.perf_counter() - t0, out


def _max_rel(a, b) -> float:
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    scale = max(float(jnp.max(jnp.abs(y))) for y in lb) or 1.0
    return max(float(jnp.max(jnp.abs(x - y))) for x, y in zip(la, lb)) / scale


def _objective(config, jpools, constants, scale, input_gradient, activation):
    """The library objective (training.make_objective) for the defaults; otherwise the same objective with
    losses.total_loss's optional levers switched on."""
    if input_gradient == "reverse" and activation == "softplus":
        return training.make_objective(config, jpools, constants, scale)

    def fun(trainable, key, progress):
        params = {**trainable, "constants": constants}
        batch = training.sample_batch(jpools, key, config, scale)
        return losses.total_loss(params, batch, config.weights, progress, input_gradient, activation)
    return fun


# name -> (input_gradient, activation, time an LBFGS iteration too); the LBFGS update is the slowest thing to
# compile (minutes on 2 loaded cores), so only the rows that could become the step get one.
OBJECTIVES = {
    "library default (reverse ∇Φ, softplus)": ("reverse", "softplus", True),
    "(a) forward ∇Φ (jax.linearize, 3 tangents)": ("forward", "softplus", True),
    "(a') analytic ∇Φ (Jacobian through the layers)": ("analytic", "softplus", True),
    "(c) jax.nn.softplus (the default before issue 13)": ("reverse", "softplus_reference", True),
    "(c) relu + log1p(exp(-β|z|))/β": ("reverse", "relu_log1p", False),
    "(c') squareplus (NOT softplus)": ("reverse", "squareplus", False),
}


def _lbfgs(fun, **kw):
    """jaxopt.LBFGS with the library's settings (training.make_lbfgs) unless kw overrides them."""
    if not kw:
        return training.make_lbfgs(fun)
    settings = {"has_aux": True, "history_size": 20, "linesearch": "zoom", "maxls": 20}
    settings.update(kw)
    return jaxopt.LBFGS(fun=fun, **settings)


# name -> jaxopt.LBFGS keyword overrides ({}: the library's make_lbfgs)
# Measured once and dropped from the default list (torus, 3 iterations from init): zoom init=current (14.3
# executions/iteration, as init=increase), zoom maxls5 (4.0, loss 6.7e11: diverged), hager-zhang (32.3, 80 s for 3
# iterations). Pass --all-linesearches to run them again.
LINESEARCHES = {
    "zoom maxls20 init=increase (library)": {},
    "zoom init=max (step 1 first)": {"linesearch_init": "max"},
    "backtracking maxls20": {"linesearch": "backtracking"},
    "backtracking init=max": {"linesearch": "backtracking", "linesearch_init": "max"},
    "fixed step 1.0 (no search)": {"stepsize": 1.0},
}
MORE_LINESEARCHES = {
    "zoom init=current": {"linesearch_init": "current"},
    "zoom maxls5": {"maxls": 5},
    "hager-zhang": {"linesearch": "hager-zhang"},
}


class Counter:
    """Counts executions of an objective inside compiled code with jax.debug.callback."""

    def __init__(self):
        self.n = 0

    def _bump(self):
        self.n += 1

    def wrap(self, fun):
        def counted(trainable, key, progress):
            jax.debug.callback(self._bump)
            return fun(trainable, key, progress)
        return counted


def _count_lbfgs(fun, trainable, key, progress, iterations, rotate, **kw):
    """(executions per iteration incl. the init at every rotate, jaxopt's own evals per iteration, final value)."""
    counter = Counter()
    solver = _lbfgs(counter.wrap(fun), **kw)
    init = jax.jit(lambda t: solver.init_state(t, key, progress))
    update = jax.jit(lambda t, s: solver.update(t, s, key, progress))
    params, state = trainable, init(trainable)
    own = 0
    for i in range(iterations):
        if i and i % rotate == 0:
            own += int(state.num_grad_eval)
            state = init(params)
        params, state = _block(update(params, state))
    own += int(state.num_grad_eval)
    jax.effects_barrier()
    return counter.n / iterations, own / iterations, params


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="default")
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--mesh", default=None)
    src.add_argument("--scene", default=None)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--reps", type=int, default=3, help="calls of each timed item per round")
    ap.add_argument("--pool-divisor", type=int, default=10)
    ap.add_argument("--fixed-iterations", type=int, default=30)
    ap.add_argument("--all-linesearches", action="store_true")
    ap.add_argument("--fixed-seconds", type=float, default=20.0)
    ap.add_argument("--skip-levers", action="store_true", help="the library default only")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    if args.mesh:
        source = args.mesh
    elif args.scene:
        source = args.scene
    else:
        bunny = shared_mesh("bunny_20k.ply")
        source = str(bunny) if bunny.is_file() else "torus"
    geometry = load_geometry(source)
    config = training.preset(args.preset, geometry.dim)
    div = max(args.pool_divisor, 1)
    big = max(config.lbfgs_batch_scale, 1)
    config = dc.replace(
        config,
        pool_surface=max(config.pool_surface // div, config.surface_batch * big),
        pool_volume=max(config.pool_volume // div, config.volume_batch * big),
        pool_medial=max(config.pool_medial // div, config.medial_batch * big),
    )
    print(f"train_step: source {source}, preset {args.preset}, {os.cpu_count()} CPUs, jax {jax.__version__} "
          f"({jax.default_backend()}), {_load()}", flush=True)
    t0 = time.perf_counter()
    pools = training.build_pools(geometry, config, args.seed)
    jpools = training.Pools(*map(jnp.asarray, pools))
    print(f"pools (surface {config.pool_surface}, volume {config.pool_volume}, medial {config.pool_medial}) in "
          f"{time.perf_counter() - t0:.1f} s", flush=True)

    # The initial parameters and data key of training.train.
    k_init, k_data = jax.random.split(jax.random.PRNGKey(args.seed))
    params0 = network.init(k_init, dc.replace(config.network, dim=geometry.dim))
    trainable, constants = training.split_constants(params0)
    print(f"network: {network.param_count(params0)} params; LBFGS batch scale {config.lbfgs_batch_scale} "
          f"(surface {config.surface_batch * big}, volume {config.volume_batch * big}, medial "
          f"{config.medial_batch * big})", flush=True)
    has_lbfgs = config.lbfgs_steps > 0
    scale = config.lbfgs_batch_scale if has_lbfgs else 1
    key = jax.random.fold_in(jax.random.fold_in(k_data, 2**30), 0)  # the first LBFGS block's batch key
    progress = jnp.float32(1.0)
    rotate = max(config.lbfgs_rotate, 1)

    names = list(OBJECTIVES)[:1] if args.skip_levers else list(OBJECTIVES)
    rows = {}
    t0 = time.perf_counter()
    for name in names:
        mode, activation, with_lbfgs = OBJECTIVES[name]
        fun = _objective(config, jpools, constants, scale, mode, activation)
        value_fn = jax.jit(lambda t, k, p, fun=fun: fun(t, k, p)[0]).lower(trainable, key, progress).compile()
        vag_fn = jax.jit(jax.value_and_grad(fun, has_aux=True)).lower(trainable, key, progress).compile()
        rows[name] = {"value": value_fn, "vag": vag_fn, "flops": _flops(vag_fn), "t_value": [], "t_vag": [],
                      "t_iter": [], "lbfgs": with_lbfgs, "evals": 0}
        if with_lbfgs:
            solver = _lbfgs(fun)
            init = jax.jit(lambda t, solver=solver: solver.init_state(t, key, progress))
            update = jax.jit(lambda t, s, solver=solver: solver.update(t, s, key, progress))
            state = init(trainable)
            params, state = _block(update(trainable, state))  # compile
            rows[name].update({"init": init, "update": update, "params": params, "state": state, "iters": 1})
    print(f"compiled {len(rows)} objective variants in {time.perf_counter() - t0:.0f} s, {_load()}", flush=True)

    # Same-point checks against the library default.
    ref_name = names[0]
    (ref_v, _), ref_g = rows[ref_name]["vag"](trainable, key, progress)
    for name, r in rows.items():
        (v, _), g = r["vag"](trainable, key, progress)
        r["dvalue"] = abs(float(v - ref_v)) / abs(float(ref_v))
        r["dgrad"] = _max_rel(g, ref_g)

    a = jax.random.normal(jax.random.PRNGKey(0), (MATMUL_N, MATMUL_N), jnp.float32)
    b = jax.random.normal(jax.random.PRNGKey(1), (MATMUL_N, MATMUL_N), jnp.float32)
    matmul = jax.jit(lambda x, y: x @ y).lower(a, b).compile()
    _block(matmul(a, b))
    t_matmul = []

    sgd = None
    if config.steps > 0:
        sgd_fun = training.make_objective(config, jpools, constants)
        sgd_solver = training.make_solver(config, sgd_fun)
        sgd_update = jax.jit(lambda t, s, k: sgd_solver.update(t, s, k, progress))
        sgd_state = sgd_solver.init_state(trainable, jax.random.fold_in(k_data, 0), progress)
        sgd_params, sgd_state = _block(sgd_update(trainable, sgd_state, jax.random.fold_in(k_data, 0)))
        sgd = {"update": sgd_update, "params": sgd_params, "state": sgd_state, "step": 1, "t": []}

    load_before = _load()
    for _ in range(args.rounds):
        t_matmul.append(min(_time(matmul, a, b)[0] for _ in range(args.reps)))
        for name, r in rows.items():
            for _ in range(args.reps):
                r["t_value"].append(_time(r["value"], trainable, key, progress)[0])
            for _ in range(args.reps):
                r["t_vag"].append(_time(r["vag"], trainable, key, progress)[0])
            for _ in range(args.reps if r["lbfgs"] else 0):
                if r["iters"] % rotate == 0:
                    r["state"] = r["init"](r["params"])
                    r["evals"] += 1
                before = int(r["state"].num_grad_eval)
                dt, (r["params"], r["state"]) = _time(r["update"], r["params"], r["state"])
                r["evals"] += int(r["state"].num_grad_eval) - before
                r["t_iter"].append(dt)
                r["iters"] += 1
        if sgd is not None:
            for _ in range(args.reps):
                dt, (sgd["params"], sgd["state"]) = _time(
                    sgd["update"], sgd["params"], sgd["state"], jax.random.fold_in(k_data, sgd["step"]))
                sgd["t"].append(dt)
                sgd["step"] += 1
    peak = 2.0 * MATMUL_N**3 / float(np.median(t_matmul)) / 1e9
    print(f"\nrounds: {args.rounds} × {args.reps} calls each; {load_before} before, {_load()} after")
    print(f"jitted {MATMUL_N}² float32 matmul: {peak:.1f} GFLOP/s (median over rounds; best "
          f"{2.0 * MATMUL_N**3 / min(t_matmul) / 1e9:.1f})")
    print("FLOPs: XLA cost_analysis() of the compiled value-and-gradient" if rows[ref_name]["flops"] else
          "FLOPs: cost_analysis() unavailable on this backend")
    ref = rows[ref_name]
    ref_vag, ref_iter = float(np.median(ref["t_vag"])), float(np.mean(ref["t_iter"]))
    print(f"LBFGS iterations: training's (library make_lbfgs, reset every {rotate}) continued across rounds from "
          f"the initial parameters, {args.rounds * args.reps} per row; executions/iteration over those same "
          f"iterations from jaxopt's num_grad_eval (the callback counter below checks it)")
    header = ("objective variant", "value ms", "v&g ms", "v&g/value", "LBFGS ms/iter mean (median)", "exec/iter",
              "v&g speed-up",
              "iter speed-up", "v&g GFLOP", "GFLOP/s", "% matmul", "Δvalue rel", "Δgrad rel")
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for name, r in rows.items():
        tv, tg = (float(np.median(r[k])) for k in ("t_value", "t_vag"))
        ti = float(np.mean(r["t_iter"])) if r["t_iter"] else float("nan")
        ti_med = float(np.median(r["t_iter"])) if r["t_iter"] else float("nan")
        epi = r["evals"] / len(r["t_iter"]) if r["t_iter"] else float("nan")
        gf = r["flops"] / 1e9 if r["flops"] else float("nan")
        rate = gf / tg
        print(f"| {name} | {tv * 1e3:.1f} | {tg * 1e3:.1f} | {tg / tv:.2f} | {ti * 1e3:.1f} ({ti_med * 1e3:.1f}) | {epi:.2f} | "
              f"{ref_vag / tg:.2f} | {ref_iter / ti:.2f} | {gf:.2f} | {rate:.1f} | {100 * rate / peak:.0f} % | "
              f"{r['dvalue']:.1e} | {r['dgrad']:.1e} |")
    if sgd is not None:
        print(f"SGD solver ({config.solver}, scale-1 objective): {np.median(sgd['t']) * 1e3:.1f} ms per step")
    else:
        print(f"SGD solver: the {args.preset} preset has no SGD steps (steps=0)")
    sys.stdout.flush()

    # ---- executions per iteration (debug.callback counter in the compiled update) --------------------
    ref_fun = _objective(config, jpools, constants, scale, "reverse", "softplus")
    check = Counter()
    cv = jax.jit(jax.value_and_grad(check.wrap(ref_fun), has_aux=True))
    _block(cv(trainable, key, progress)), _block(cv(trainable, key, progress))
    jax.effects_barrier()
    print(f"\ncounter check: 2 calls of the jitted value-and-gradient counted {check.n} executions")
    if sgd is not None:
        counter = Counter()
        solver = training.make_solver(config, counter.wrap(training.make_objective(config, jpools, constants)))
        upd = jax.jit(lambda t, s, k: solver.update(t, s, k, progress))
        p, s = trainable, solver.init_state(trainable, jax.random.fold_in(k_data, 0), progress)
        jax.effects_barrier()
        counter.n = 0
        n_sgd = 50
        for i in range(n_sgd):
            p, s = _block(upd(p, s, jax.random.fold_in(k_data, i)))
        jax.effects_barrier()
        print(f"SGD ({config.solver}): {counter.n / n_sgd:.2f} objective executions per step over {n_sgd} steps")
    if args.skip_levers:
        n = args.fixed_iterations
        per_it, own, _ = _count_lbfgs(ref_fun, trainable, key, progress, n, rotate)
        print(f"LBFGS (library): {per_it:.2f} executions per iteration over {n} iterations (jaxopt's own "
              f"num_grad_eval: {own:.2f})")
        return 0

    # ---- (b) line-search settings: executions, ms/iteration, loss at fixed iterations and fixed time -----
    value_at = rows[ref_name]["value"]
    value0 = float(value_at(trainable, key, progress))
    print(f"\n(b) jaxopt.LBFGS line searches on the library objective, same initial parameters and batch "
          f"(no rotation), loss at init {value0:.5g}")
    n = args.fixed_iterations
    per_it, own, _ = _count_lbfgs(ref_fun, trainable, key, progress, n, rotate)
    print(f"library LBFGS, {n} iterations from init, reset every {rotate}: {per_it:.2f} executions per iteration "
          f"counted by the callback, {own:.2f} by jaxopt's num_grad_eval (init_state's execution included)",
          flush=True)
    ls = {}
    t0 = time.perf_counter()
    searches = {**LINESEARCHES, **(MORE_LINESEARCHES if args.all_linesearches else {})}
    for name, kw in searches.items():
        per_it = own = None
        solver = _lbfgs(ref_fun, **kw)
        state = solver.init_state(trainable, key, progress)
        # Compiled here, so that no timed slice includes the compilation.
        update = jax.jit(lambda t, s, solver=solver: solver.update(t, s, key, progress)).lower(
            trainable, state).compile()
        ls[name] = {"update": update, "params": trainable, "state": state, "iters": 0, "seconds": 0.0,
                    "per_it": per_it, "own": own, "at_n": None, "at_t": None, "t_iter": []}
    print(f"(compiled and counted in {time.perf_counter() - t0:.0f} s, {_load()})", flush=True)
    slice_s = 2.0
    load_before = _load()
    while any(r["iters"] < args.fixed_iterations or r["seconds"] < args.fixed_seconds for r in ls.values()):
        for r in ls.values():
            t_slice = time.perf_counter()
            while time.perf_counter() - t_slice < slice_s and (
                    r["iters"] < args.fixed_iterations or r["seconds"] < args.fixed_seconds):
                dt, (params, state) = _time(r["update"], r["params"], r["state"])
                if r["seconds"] + dt > args.fixed_seconds and r["at_t"] is None:
                    r["at_t"] = (r["iters"], r["params"])  # the last iterate finished within the time
                r["params"], r["state"] = params, state
                r["seconds"] += dt
                r["iters"] += 1
                r["t_iter"].append(dt)
                if r["iters"] == args.fixed_iterations:
                    r["at_n"] = (r["seconds"], params)
                    r["per_it"] = float(state.num_grad_eval) / r["iters"]
    print(f"{load_before} before, {_load()} after")
    header = ("line search", f"exec/iter @ {n} it", "exec/iter @ end", "ms/iter mean (median)", "iter/s",
              f"loss @ {args.fixed_iterations} it", f"s to {args.fixed_iterations} it",
              f"loss @ {args.fixed_seconds:g} s", f"it in {args.fixed_seconds:g} s")
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for name, r in ls.items():
        if r["at_t"] is None:
            r["at_t"] = (r["iters"], r["params"])
        loss_n = float(value_at(r["at_n"][1], key, progress))
        loss_t = float(value_at(r["at_t"][1], key, progress))
        med = float(np.median(r["t_iter"]))
        mean = r["seconds"] / r["iters"]
        end_per_it = float(r["state"].num_grad_eval) / r["iters"]
        print(f"| {name} | {r['per_it']:.2f} | {end_per_it:.2f} | {mean * 1e3:.1f} ({med * 1e3:.1f}) | {1 / mean:.2f} | {loss_n:.5g} | "
              f"{r['at_n'][0]:.1f} | {loss_t:.5g} | {r['at_t'][0]} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
