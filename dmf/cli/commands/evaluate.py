"""`dmf eval DIR`: measure a trained model against the exact ground truth; writes DIR/eval.json."""
from __future__ import annotations

import pathlib
import sys

from dmf.errors import DmfInputError

POINTS = 20000  # dmf.model.evaluate.evaluate(n_points)
SEED = 1  # dmf.model.evaluate.evaluate(seed)
CHAMFER_RESOLUTION = {3: 128, 2: 512}  # dmf.model.evaluate.CHAMFER_RESOLUTION


def register(subparsers) -> None:
    p = subparsers.add_parser("eval", help="evaluate a trained model directory against the exact geometry",
                              description=__doc__)
    p.add_argument("model_dir")
    p.add_argument("--points", type=int, default=POINTS,
                   help=f"near-surface and uniform points (each; default {POINTS})")
    p.add_argument("--seed", type=int, default=SEED)
    p.add_argument("--resolution", type=int, default=None,
                   help=f"marching-cubes grid (default {CHAMFER_RESOLUTION[3]}; {CHAMFER_RESOLUTION[2]} in 2D)")
    p.add_argument("--source", default=None, help="override the source recorded in config.json")
    p.set_defaults(func=run)


def run(args) -> int:
    # The library (jax) is imported here, not at the top, so that `dmf --help` stays instant.
    from dmf import atomic
    from dmf.geometry import load_geometry
    from dmf.model import evaluate, model_io

    if args.points < 100:
        raise DmfInputError("--points must be >= 100")
    # Marching cubes needs a few cells across the shape; below that the Chamfer distance is inf, and it
    # would overwrite a good eval.json.
    if args.resolution is not None and args.resolution < 8:
        raise DmfInputError(f"--resolution must be at least 8, got {args.resolution}")
    params, config = model_io.load_model(args.model_dir)
    # After load_model, so that a missing model directory is reported as that; before the evaluation.
    out = atomic.check_output_file(pathlib.Path(args.model_dir) / "eval.json", "MODEL_DIR")
    recorded = model_io.ModelConfig.from_dict(config)
    source = args.source or recorded.source
    if not source:
        raise DmfInputError(f"{args.model_dir}: config.json records no source; pass --source")
    geometry = load_geometry(source)
    metrics = evaluate.evaluate(params, geometry, n_points=args.points, seed=args.seed, resolution=args.resolution)
    metrics["source"] = str(source)
    metrics["preset"] = recorded.preset
    atomic.save_json(out, metrics)
    summary = {k: metrics[k] for k in ("sdf_mae_near", "medial_mae_inner", "medial_median_outer",
                                       "maximality_violation", "chamfer")}
    print(" ".join(f"{k}={v:.4g}" for k, v in summary.items()), file=sys.stderr)
    # The medial tracer's safety is a tail, not a median (dmf.model.evaluate's docstring): its own line.
    safety = {k: metrics[k] for k in ("unsafe_outside", "unsafe_inside")}
    safety.update({f"medial_overestimate_{q}_{side}": metrics[f"medial_overestimate_{q}_{side}"]
                   for side in ("outside", "inside") for q in ("p95", "p99", "max")})
    print(" ".join(f"{k}={v:.4g}" for k, v in safety.items()), file=sys.stderr)
    return 0
