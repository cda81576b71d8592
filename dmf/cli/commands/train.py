"""`dmf train SOURCE`: fit a deep medial field to a mesh (3D) or a PNG silhouette (2D)."""
from __future__ import annotations

import dataclasses
import pathlib
import sys
import time

from dmf.errors import DmfInputError
from dmf.source_options import PRESET_NAMES


def register(subparsers) -> None:
    p = subparsers.add_parser("train", help="train a deep medial field on a mesh or a PNG silhouette",
                              description=__doc__)
    p.add_argument("source", help="mesh file (.ply/.obj/.off/.stl), PNG silhouette (dark = inside) or analytic scene name")
    p.add_argument("--out", default=None, help="model directory (default runs/<source>_<preset>)")
    p.add_argument("--preset", default="default", choices=PRESET_NAMES, metavar="PRESET",
                   help="one of: %(choices)s (default %(default)s)")
    p.add_argument("--steps", type=int, default=None, help="main-phase steps (default: the preset's)")
    p.add_argument("--lbfgs-steps", type=int, default=None, help="final LBFGS iterations (default: the preset's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--checkpoint-every", type=int, default=None, help="steps between checkpoints")
    p.add_argument("--no-resume", action="store_true", help="ignore an existing DIR/checkpoint.npz")
    p.add_argument("--time-budget", type=float, default=None,
                   help="seconds of wall time for the main phase (pools included); then LBFGS, if any")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _remaining(budget, t0):
    """The budget counts from the command's start, so the pools' time comes out of it."""
    return None if budget is None else budget - (time.perf_counter() - t0)


def run(args) -> int:
    # The library (jax, jaxopt) is imported here, not at the top, so that `dmf --help` stays instant.
    from dmf.geometry import load_geometry
    from dmf.model import network, training

    if args.steps is not None and args.steps < 0:
        raise DmfInputError("--steps must be >= 0")
    if args.checkpoint_every is not None and args.checkpoint_every < 1:
        raise DmfInputError("--checkpoint-every must be >= 1")
    geometry = load_geometry(args.source)
    config = training.preset(args.preset, geometry.dim)
    changes = {}
    if args.steps is not None:
        changes["steps"] = args.steps
    if args.lbfgs_steps is not None:
        changes["lbfgs_steps"] = args.lbfgs_steps
    if args.checkpoint_every is not None:
        changes["checkpoint_every"] = args.checkpoint_every
    config = dataclasses.replace(config, **changes)
    out = pathlib.Path(args.out or f"runs/{pathlib.Path(args.source).stem}_{args.preset}")
    out.mkdir(parents=True, exist_ok=True)
    checkpoint = out / "checkpoint.npz"
    log = [] if args.no_resume else training.read_log(out / training.LOG)
    t0 = time.perf_counter()
    print(f"dmf train: building sample pools for {args.source}", file=sys.stderr)
    pools = training.build_pools(geometry, config, args.seed)
    result = training.train(geometry, config, seed=args.seed, checkpoint_path=checkpoint,
                            resume=not args.no_resume, show_progress=not args.quiet, pools=pools, log=log,
                            time_budget_s=_remaining(args.time_budget if args.time_budget is not None else config.time_budget_s, t0))
    config_dict = training.model_config(result.params, config, preset=args.preset, source=args.source,
                                        geometry=geometry, seed=args.seed)
    metrics = {
        "steps": config.steps + config.lbfgs_steps,
        "steps_done": result.steps_done,
        "param_count": network.param_count(result.params),
        "wall_s": round(time.perf_counter() - t0, 3),
        "pool_s": round(result.pool_seconds, 3),
        "final": result.log[-1] if result.log else {},
    }
    training.save_trained_model(out, result.params, config_dict, result.log, metrics)
    print(f"dmf train: wrote {out}", file=sys.stderr)
    return 0
