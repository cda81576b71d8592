"""`dmf train SOURCE`: fit a deep medial field to a mesh (3D) or a PNG silhouette (2D).

A model directory holds one run: the source (a file's sha256, a scene's name), the train config and the seed.
Rerunning the same command resumes its checkpoint, or says the model is finished; a directory of another run
is refused unless --overwrite is given.

One run at a time per directory: a lock file there names the running pid and host; a second run refuses, and
the lock of a run that died without removing it is taken over. Ctrl-C or SIGTERM writes a checkpoint at the
current step and exits 130 or 143; rerunning the same command resumes it.

Once the model is written, a mesh's run fits the MFAO constants of `dmf render/trace --ao mfao` against embree
AO on the training mesh (seconds) and stores them as MODEL_DIR/ao.json; --no-ao-calibration skips it. A
scene or a silhouette, a skipped or a failed calibration leaves the model on the default constants.

Several sources (`dmf train SOURCE SOURCE ... --out DIR`, or `--list FILE`) train together in one program
(`dmf.model.training.shapes`: stacked params, one vmapped step, the shape axis sharded over every device).
Each shape gets DIR/<stem>/ (DIR/<stem>-2/ and so on where stems repeat) in the format of a single-shape run,
usable by every other command. A source that cannot be loaded is reported in one line and skipped; the others
train. The group's checkpoint is DIR/group-checkpoint.npz: rerunning the same command resumes every shape from
it, and the sample pools are cached under DIR/.pools by the source's hash, so a resumed group does not rebuild
them.

This module reads the flags; the run is `dmf.model.training.train_model_directory`'s, the one that `dmf demo`
and the experiments' model cache train with too.
"""
from __future__ import annotations

import argparse
import json
import math
import pathlib
import signal
import sys

from dmf import distributed
from dmf.cli import distributed_options
from dmf.cli.options import PRESET_NAMES
from dmf.errors import DmfInputError

SEED_LIMIT = 2**32  # jax.random.PRNGKey keeps 32 bits without x64: seeds 0 and 2**32 would be one run
DEFAULT_BDF_WEIGHT = 10.0  # dmf.model.training.config.DEFAULT_BACKFACE_WEIGHT, here so that `dmf --help` imports no JAX
AO_FILE = "ao.json"  # dmf.apps.ambient_occlusion.AO_FILE, here so that `dmf --help` imports no JAX
EXIT_CODES = {signal.SIGINT: 130, signal.SIGTERM: 143}  # 128 + the signal, as a shell reports it
# A group that trained some of its sources and skipped others (unreadable, untrainable, or given twice): not 0,
# so that a script can tell it from full success, and not 2, which means nothing was trained.
EXIT_SKIPPED = 3


# Each preset's figures come from the command named beside them (BUILD_NOTES.md has the full tables); written
# here, not read from the presets, so that `dmf --help` imports no JAX.
PRESETS_HELP = """\
presets (2-core x86_64 CPU; sdf_mae_near is `dmf eval`'s mean |SDF error| near the surface, normalised units):
  quick    19,190 params (16 Fourier features, 3 x 64 backbone, 32-wide heads); the default preset's
           recipe (exact SDF and medial-field supervision, LBFGS only) for exactly 600 iterations, small
           sample pools, no time budget. For a first look and `dmf demo`: on the demo's torus 43 s of
           training, sdf_mae_near 0.0014, interior M error 0.016, exterior median 0.033 (`dmf demo`,
           which prints them).
  default  91,750 params (32 Fourier features, 4 x 128, 64-wide heads); exact SDF and medial-field
           supervision from pools precomputed once, LBFGS only (rotating fixed batches, at most 8000
           iterations), stopped by a 300 s wall budget (pools included; --time-budget 560 for longer):
           300 s of LBFGS gave sdf_mae_near 0.0023-0.0031, interior M error 0.022-0.050, exterior median
           0.044-0.069 on six 20k-face meshes
           (`python -m benchmarks.train_quality --preset default --models out/models`).
  paper    445,766 params (the release's net: 64 Fourier features at sigma 16, 6 x 256, two 64-wide head
           layers) and loss weights (self-supervised medial terms, no M supervision); 2000 ArmijoSGD steps at
           batches of 8192, no budget. GPU-sized: on this CPU a 300 s budget runs 20-30 steps, essentially
           untrained (sdf_mae_near 0.016-0.148 on six 20k-face meshes,
           `python -m benchmarks.train_quality --preset paper --budget-s 300`); not timed on a GPU.

scenes that can be trained: capsule sphere spheres torus (the others have no closed-form medial field).

several sources (or --list) train together in one program, one model directory each under --out
(DIR/<stem>/); a source that cannot be loaded or trained, or that repeats an earlier one, is skipped with one
line. Exit status: 0 every source trained; 3 some were skipped (a summary line says how many); 2 a user
error, nothing trained; 130 / 143 interrupted (Ctrl-C / SIGTERM), progress saved. Over several processes (the same
command with --coordinator/--num-processes/--process-id, or under srun/mpirun) process I trains sources
I, I+N, ... on its own devices and writes DIR/group-checkpoint-I-of-N.npz; --out must be shared.
"""


def register(subparsers) -> None:
    p = subparsers.add_parser("train", help="train a deep medial field on a mesh or a PNG silhouette",
                              description=__doc__, epilog=PRESETS_HELP,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("source", nargs="*", metavar="SOURCE",
                   help="mesh file (.ply/.obj/.off/.stl), PNG silhouette (dark = inside) or analytic scene name; "
                        "several (or --list) train together, one model directory each under --out")
    p.add_argument("--list", default=None, metavar="FILE",
                   help="a text file of sources, one per line (blank lines and # comments skipped), trained "
                        "together with any given as arguments; a relative path is taken from the list's folder "
                        "when a file is there, else from the current folder (or as a scene name)")
    p.add_argument("--out", default=None,
                   help="model directory (default runs/<stem>-<first 8 hex of the file's sha256>_<preset>, "
                        "runs/<scene>_<preset> for a scene)")
    p.add_argument("--preset", default="default", choices=PRESET_NAMES, metavar="PRESET",
                   help="one of: %(choices)s (default %(default)s; each is described below)")
    p.add_argument("--steps", type=int, default=None, help="main-phase steps (default: the preset's)")
    p.add_argument("--lbfgs-steps", type=int, default=None, help="final LBFGS iterations (default: the preset's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--checkpoint-every", type=int, default=None, help="steps between checkpoints")
    p.add_argument("--overwrite", "--no-resume", dest="overwrite", action="store_true",
                   help="start over in an --out that holds another run (or this one); its old model files are "
                        "removed once the new run has written its first checkpoint")
    p.add_argument("--time-budget", type=float, default=None,
                   help="seconds of wall time for the main phase (pools included); then LBFGS, if any")
    p.add_argument("--data-parallel", action="store_true",
                   help="one source on all devices: each batch split over them, the parameters replicated (a "
                        "group of sources shards its shapes instead)")
    p.add_argument("--bdf", nargs="?", type=float, const=DEFAULT_BDF_WEIGHT, default=None, metavar="WEIGHT",
                   help="add the backface head b ≥ Φ, supervised by the exact backface distance of the source (a "
                        f"mesh, or a scene that has one), with this loss weight (default {DEFAULT_BDF_WEIGHT:g}); "
                        "`dmf render/trace --tracer backface` then work on the model")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    distributed_options.add_arguments(p)
    p.add_argument("--no-ao-calibration", dest="ao_calibration", action="store_false",
                   help=f"do not fit the MFAO constants (MODEL_DIR/{AO_FILE}) on the mesh after training; the model "
                        "then uses the defaults (`dmf ao calibrate` fits them later)")
    p.set_defaults(func=run)


def check_arguments(args) -> None:
    """The arguments' user errors that need nothing loaded (one line each, exit 2)."""
    if args.steps is not None and args.steps < 0:
        raise DmfInputError(f"--steps must be >= 0, got {args.steps}")
    if args.lbfgs_steps is not None and args.lbfgs_steps < 0:
        raise DmfInputError(f"--lbfgs-steps must be >= 0, got {args.lbfgs_steps}")
    if args.checkpoint_every is not None and args.checkpoint_every < 1:
        raise DmfInputError(f"--checkpoint-every must be >= 1, got {args.checkpoint_every}")
    if args.time_budget is not None and not (math.isfinite(args.time_budget) and args.time_budget > 0):
        raise DmfInputError(f"--time-budget must be a positive number of seconds, got {args.time_budget}")
    if not 0 <= args.seed < SEED_LIMIT:
        raise DmfInputError(f"--seed must be in [0, 2**32), got {args.seed}")
    if args.out is not None and pathlib.Path(args.out).exists() and not pathlib.Path(args.out).is_dir():
        raise DmfInputError(f"--out must be a directory, got the file {args.out}")


def run_options(args):
    """The library's RunOptions from the parsed flags."""
    from dmf.model.training import RunOptions

    return RunOptions(preset=args.preset, seed=args.seed, steps=args.steps, lbfgs_steps=args.lbfgs_steps,
                      checkpoint_every=args.checkpoint_every, time_budget_s=args.time_budget,
                      backface_weight=getattr(args, "bdf", None), overwrite=args.overwrite,
                      show_progress=not args.quiet, data_parallel=getattr(args, "data_parallel", False))


def sources_of(args) -> list[str]:
    """The command's sources: its arguments, then --list's lines (relative paths there are relative to the
    list's folder when a file is found there)."""
    sources = [args.source] if isinstance(args.source, str) else list(args.source or [])
    if getattr(args, "list", None) is not None:
        path = pathlib.Path(args.list)
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise DmfInputError(f"--list {args.list}: cannot read it ({getattr(e, 'strerror', None) or e})") from None
        for line in text.splitlines():
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            beside = path.parent / line
            sources.append(str(beside) if not pathlib.Path(line).is_absolute() and beside.exists() else line)
        if not sources:
            raise DmfInputError(f"--list {args.list} names no source (one path or scene name per line)")
    if not sources:
        raise DmfInputError("no source given: name a mesh, a PNG silhouette or a scene (or --list FILE)")
    return sources


# The arguments a group's processes may be given differently: the process's own index, its output verbosity,
# how long it waits for the others to join, and the source list's spelling (the sources it names are
# compared instead).
PER_PROCESS_ARGUMENTS = ("process_id", "quiet", "func", "source", "list", "join_timeout")


def group_arguments(args, sources) -> str:
    """What every process of a group must have been given alike: every argument but PER_PROCESS_ARGUMENTS (a
    flag added later is compared too; --bdf once was not, and two processes trained one group with and
    without the backface head)."""
    given = {k: v for k, v in vars(args).items() if k not in PER_PROCESS_ARGUMENTS}
    return json.dumps({"sources": list(sources), **given}, sort_keys=True, default=repr)


def run(args) -> int:
    check_arguments(args)
    distributed_options.check_arguments(args)
    sources = sources_of(args)
    processes = distributed_options.initialize(args)
    group = len(sources) != 1 or args.list is not None
    if not group and processes.many:
        raise DmfInputError(f"one source cannot be shared by {processes.count} processes: each process trains "
                            f"its own shapes of a group (give several sources or --list); --data-parallel "
                            f"spreads one source over one process's devices")
    # The library (jax, jaxopt) is imported here, not at the top, so that `dmf --help` stays instant.
    from dmf.model.training import RunInterrupted, train_model_directory

    options = run_options(args)
    after_save = None
    if getattr(args, "ao_calibration", True):
        def after_save(directory, params, geometry):
            # Imported once a model is written: the rendering side is not needed before.
            from dmf.apps.ao_views import calibrate_trained_model

            calibrate_trained_model(directory, params, geometry, args.seed)
    out = pathlib.Path(args.out) if args.out is not None else None
    if group:
        agree_on_group(args, sources, options, processes)
    try:
        outcome = train_model_directory(sources if group else sources[0], out, options, after_save=after_save,
                                        processes=processes)
    except RunInterrupted as interrupt:
        print(interrupt.line, file=sys.stderr)
        return EXIT_CODES[signal.SIGTERM if interrupt.terminated else signal.SIGINT]
    if group:
        where = f" ({processes.label})" if processes.many else ""
        done = outcome.sources - len(outcome.skipped)
        if outcome.skipped:
            print(f"dmf train{where}: {done} of {outcome.sources} sources trained, {len(outcome.skipped)} skipped "
                  f"(each named above); exit status {EXIT_SKIPPED}", file=sys.stderr)
            return EXIT_SKIPPED
        print(f"dmf train{where}: all {outcome.sources} sources trained", file=sys.stderr)
    return 0


def agree_on_group(args, sources, options, processes: distributed.Processes) -> None:
    """Every process of a group checks its arguments and stops on anyone's error, then leaves the runtime:
    from here on each process trains its own shapes and needs nothing from the others."""
    from dmf.model.training.run_dir import check_group

    error = None
    try:
        check_group(sources, args.out, options, processes)
    except DmfInputError as e:
        error = e
    distributed.agree(group_arguments(args, sources), "sources or options", processes)
    distributed.all_succeed(error, processes)
    distributed.leave(processes)
