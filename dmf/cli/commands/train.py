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
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import os
import pathlib
import signal
import socket
import sys
import time

from dmf import distributed
from dmf.errors import DmfInputError
from dmf.source_options import PRESET_NAMES

SEED_LIMIT = 2**32  # jax.random.PRNGKey keeps 32 bits without x64: seeds 0 and 2**32 would be one run
LOCK = ".dmf-train.lock"
DEFAULT_BDF_WEIGHT = 10.0  # dmf.model.training.config.DEFAULT_BACKFACE_WEIGHT, here so that `dmf --help` imports no JAX
# The end-of-training MFAO calibration: ~10 s for the quick preset's net on a 1k-face torus on this 2-core CPU at
# load 6-8 (the fit 4.8 s of it, mostly its JAX compile); `dmf ao calibrate` refits with 4096 x 256.
AO_POINTS, AO_RAYS = 2048, 128
AO_FILE = "ao.json"  # dmf.apps.ambient_occlusion.AO_FILE, written here so that `dmf --help` imports no JAX
EXIT_CODES = {signal.SIGINT: 130, signal.SIGTERM: 143}  # 128 + the signal, as a shell reports it


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C would raise KeyboardInterrupt, so that the loop saves its progress for
    either the same way."""


# Each preset's figures come from the command named beside them (BUILD_NOTES.md has the full tables); written
# here, not read from the presets, so that `dmf --help` imports no JAX.
PRESETS_HELP = """\
presets (2-core x86_64 CPU; sdf_mae_near is `dmf eval`'s mean |SDF error| near the surface, normalised units):
  quick    3,934 params (8 Fourier features, 2 x 32 backbone, 16-wide heads); 200 ArmijoSGD steps then
           400 LBFGS iterations, small sample pools, no time budget. A recognisable shape for a first look
           and `dmf demo`; M is crude. `dmf train torus --preset quick`: 66 s (load 3.5), sdf_mae_near
           0.0072; `dmf train bunny_20k.ply --preset quick`: 49 s with a render (load 3), sdf_mae_near
           0.0050; both sphere-trace cleanly at 128^2 (`dmf render --tracer sphere --res 128`).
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

several sources (or --list) train together in one program, one model directory each under --out
(DIR/<stem>/); a source that cannot be loaded is skipped with one line. Over several processes (the same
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
                        "together with any given as arguments")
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
    distributed.add_arguments(p)
    p.add_argument("--no-ao-calibration", dest="ao_calibration", action="store_false",
                   help="do not fit the MFAO constants (MODEL_DIR/ao.json) on the mesh after training; the model "
                        "then uses the defaults (`dmf ao calibrate` fits them later)")
    p.set_defaults(func=run)


def _remaining(budget, t0):
    """The budget counts from the command's start, so the pools' time comes out of it."""
    return None if budget is None else budget - (time.perf_counter() - t0)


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


def default_out(source, preset: str, run: dict) -> pathlib.Path:
    """runs/<stem>-<sha8>_<preset>: the content hash keeps x/mesh.ply and y/mesh.ply apart."""
    if "sha256" in run["source"]:
        return pathlib.Path("runs") / f"{pathlib.Path(source).stem}-{run['source']['sha256'][:8]}_{preset}"
    return pathlib.Path("runs") / f"{source}_{preset}"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's process
    return True


def _lock_owner(path: pathlib.Path) -> tuple[int, str] | None:
    """(pid, host) from a lock file, or None when it cannot be read as one."""
    try:
        pid, host = path.read_text().split(maxsplit=1)
        return int(pid), host.strip()
    except (OSError, ValueError):
        return None


@contextlib.contextmanager
def out_lock(out: pathlib.Path, name: str = LOCK):
    """Hold `out/name` (default LOCK, created with O_EXCL, holding "pid host") for the block, removing it afterwards, also
    on an error or an interrupt. A lock whose pid is gone on this host is reported and taken over."""
    path = out / name
    host = socket.gethostname()
    for _ in range(3):  # a stale lock is removed and creation retried; a racing run may win the retry
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            owner = _lock_owner(path)
            if owner is None:
                raise DmfInputError(f"--out {out} is locked by {path}, which names no pid (a run may be creating "
                                    f"it); if no dmf train is using {out}, remove that file") from None
            pid, owner_host = owner
            if owner_host != host:
                raise DmfInputError(f"--out {out} is in use by dmf train pid {pid} on host {owner_host} "
                                    f"({path}); if that run is gone, remove the file") from None
            if _pid_alive(pid):
                raise DmfInputError(f"--out {out} is in use by dmf train pid {pid} (lock {path}); wait for it "
                                    f"or give another --out") from None
            print(f"dmf train: taking over the stale lock {path} of pid {pid}, which is no longer running",
                  file=sys.stderr)
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
            continue
        except OSError as e:
            raise DmfInputError(f"--out {out}: cannot create the lock {path} ({e.strerror or e})") from None
        try:
            with os.fdopen(fd, "w") as f:
                f.write(f"{os.getpid()} {host}\n")
        except BaseException as e:
            path.unlink()  # a lock that names no pid would refuse every later run
            if isinstance(e, OSError):  # a full disk or quota: the run could not write its checkpoints either
                raise DmfInputError(f"--out {out}: cannot write the lock {path} ({e.strerror or e})") from None
            raise
        break
    else:
        raise DmfInputError(f"--out {out}: could not take the lock {path}; another run keeps taking it")
    try:
        yield
    finally:
        if _lock_owner(path) == (os.getpid(), host):  # never remove a lock another run has taken over
            path.unlink()


@contextlib.contextmanager
def sigterm_raises():
    """SIGTERM raises Terminated for the block, then the previous handler is back. Outside the main thread,
    where signal.signal refuses, SIGTERM keeps its handler."""
    def handler(signum, frame):
        raise Terminated()
    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def interrupted_line(interrupt: KeyboardInterrupt, total: int) -> str:
    """The one line of an interrupted run; the loop's TrainInterrupted says whether it wrote a checkpoint."""
    step, saved = getattr(interrupt, "step", None), getattr(interrupt, "saved", False)
    if saved:
        return (f"dmf train: interrupted at step {step} of {total}; checkpoint written, rerun the same command "
                f"to resume")
    if step:
        return (f"dmf train: interrupted at step {step} of {total}, where the checkpoint already is; rerun the "
                f"same command to resume")
    # Before a step completed (pools, compilation) or after the loop (the model files): nothing to add.
    return "dmf train: interrupted; nothing to save since the last checkpoint, rerun the same command to go on"


def with_backface_extent(config, geometries, args):
    """With --bdf, the config with the backface head over these shapes (`training.with_backface_head`)."""
    from dmf.model import training

    bdf = getattr(args, "bdf", None)
    return config if bdf is None else training.with_backface_head(config, geometries, bdf)


def config_of(args, dim: int):
    """(TrainConfig, total steps): the preset for the dimension with the command's overrides."""
    from dmf.model import training

    config = training.preset(args.preset, dim)
    changes = {}
    if args.steps is not None:
        changes["steps"] = args.steps
    if args.lbfgs_steps is not None:
        changes["lbfgs_steps"] = args.lbfgs_steps
    if args.checkpoint_every is not None:
        changes["checkpoint_every"] = args.checkpoint_every
    if args.time_budget is not None:
        # In the config, so that config.json and the run record say which budget trained the params.
        changes["time_budget_s"] = args.time_budget
    bdf = getattr(args, "bdf", None)
    if bdf is not None:
        if not (math.isfinite(bdf) and bdf > 0):
            raise DmfInputError(f"--bdf takes a positive loss weight, got {bdf:g}")
    config = dataclasses.replace(config, **changes)
    total = config.steps + config.lbfgs_steps
    if total < 1:
        raise DmfInputError(f"--steps {config.steps} and --lbfgs-steps {config.lbfgs_steps} train nothing "
                            f"(the {args.preset} preset runs {training.preset(args.preset).steps} + "
                            f"{training.preset(args.preset).lbfgs_steps}): give one of them >= 1")
    return config, total


def check_out(out: pathlib.Path) -> None:
    """--out may be new and nested (it is made with its parents): what must be writable is the folder that its
    first missing part goes into. Checked before the pools, so a long run cannot die at its first checkpoint."""
    from dmf import atomic

    first_missing = out
    while not first_missing.exists() and not first_missing.parent.exists():
        first_missing = first_missing.parent
    atomic.check_output_dir(first_missing, "--out")


def run(args) -> int:
    check_arguments(args)
    distributed.check_arguments(args)
    sources = sources_of(args)
    processes = distributed.initialize(args)
    if len(sources) != 1 or args.list is not None:
        return run_group(args, sources, processes)
    if processes.many:
        raise DmfInputError(f"one source cannot be shared by {processes.count} processes: each process trains "
                            f"its own shapes of a group (give several sources or --list); --data-parallel "
                            f"spreads one source over one process's devices")
    args.source = sources[0]
    # The library (jax, jaxopt) is imported here, not at the top, so that `dmf --help` stays instant.
    from dmf.geometry import load_geometry
    from dmf.model import training

    geometry = load_geometry(args.source)
    config, total = config_of(args, geometry.dim)
    config = with_backface_extent(config, [geometry], args)
    run_record = training.run_record(args.source, config, args.seed)
    out = pathlib.Path(args.out) if args.out else default_out(args.source, args.preset, run_record)
    check_out(out)
    return run_in_out(out, total, lambda: _train(args, geometry, config, total, run_record, out))


def run_in_out(out: pathlib.Path, total: int, body, lock: str = LOCK) -> int:
    """body() with --out made and locked (out/lock) and SIGTERM raising, so that an interrupt checkpoints;
    the interrupt's one line and exit code."""
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        with out_lock(out, lock), sigterm_raises():
            return body()
    except KeyboardInterrupt as interrupt:
        print(interrupted_line(interrupt, total), file=sys.stderr)
        return EXIT_CODES[signal.SIGTERM if isinstance(interrupt.__cause__ or interrupt, Terminated)
                          else signal.SIGINT]
    finally:
        # A run that wrote nothing (refused, or stopped before its first checkpoint) leaves no empty --out.
        if created and out.is_dir() and not any(out.iterdir()):
            with contextlib.suppress(OSError):  # another process of a group may have just written into it
                out.rmdir()


def _train(args, geometry, config, total: int, run_record: dict, out: pathlib.Path) -> int:
    """The run, once --out is locked: resume or refuse, train, write the model."""
    # Deferred like run()'s imports (and already loaded by then).
    from dmf.model import network, training

    checkpoint = out / training.CHECKPOINT
    resume = False
    if not args.overwrite:
        try:
            existing = training.existing_run(out, run_record)
        except DmfInputError as e:
            raise DmfInputError(f"--out {out}: {e}; --overwrite starts over") from None
        if existing.differences == (training.NO_RUN_RECORD,):
            raise DmfInputError(f"--out {out} holds {existing.holds} with {training.NO_RUN_RECORD}; "
                                f"--overwrite starts over there (or give another --out)")
        if existing.differences:
            raise DmfInputError(f"--out {out} holds {existing.holds} of another run, differing in "
                                f"{', '.join(existing.differences)}; --overwrite starts over there (or give another --out)")
        if existing.holds == "a finished model":
            print(f"dmf train: {out} already holds the finished model of this run (same source, config and seed); "
                  f"nothing to do (--overwrite trains it again)", file=sys.stderr)
            return 0
        if existing.holds == "a checkpoint":
            resume = True
            print(f"dmf train: resuming step {existing.step} of {total} from {checkpoint}", file=sys.stderr)

    log = training.read_log(out / training.LOG) if resume else []
    t0 = time.perf_counter()
    print(f"dmf train: building sample pools for {args.source}", file=sys.stderr)
    pools = training.build_pools(geometry, config, args.seed)
    # Overwriting: the old model stays until the new run's first checkpoint is on disk, so a run killed
    # before then loses nothing; after it, the directory must not show the old model under the new run.
    on_checkpoint = (lambda step: training.discard_model(out)) if args.overwrite else None
    result = training.train(geometry, config, seed=args.seed, checkpoint_path=checkpoint,
                            resume=resume, show_progress=not args.quiet, pools=pools, log=log,
                            time_budget_s=_remaining(config.time_budget_s, t0), run=run_record,
                            on_checkpoint=on_checkpoint,
                            mesh=training.data_parallel_mesh() if getattr(args, "data_parallel", False) else None)
    if not result.log:
        raise DmfInputError(f"--time-budget {config.time_budget_s:g} s ran out before the first step "
                            f"(the sample pools took {time.perf_counter() - t0:.1f} s); nothing written")
    config_dict = training.model_config(result.params, config, preset=args.preset, source=args.source,
                                        geometry=geometry, seed=args.seed)
    metrics = {
        "steps": total,
        "steps_done": result.steps_done,
        "param_count": network.param_count(result.params),
        "wall_s": round(time.perf_counter() - t0, 3),
        "pool_s": round(result.pool_seconds, 3),
        "final": result.log[-1] if result.log else {},
    }
    # An ao.json already here was fitted to other params (an --overwrite of an older run): gone before the new
    # model is, so that neither a skipped nor a failed calibration leaves it beside the new model.
    stale_ao = out / AO_FILE
    stale_ao.unlink(missing_ok=True)
    training.save_trained_model(out, result.params, config_dict, result.log, metrics)
    print(f"dmf train: wrote {out}", file=sys.stderr)
    if getattr(args, "ao_calibration", True):
        calibrate_ao(out, result.params, geometry, args.seed)
    return 0


def calibrate_ao(out: pathlib.Path, params, geometry, seed: int) -> bool:
    """Fit the MFAO constants of the trained network against embree AO on its training mesh and store them as
    out/ao.json (atomically). After the model is saved, so an interrupted calibration leaves a whole model.

    Skipped (the model keeps the default constants) without a mesh: a silhouette has no AO, and an analytic
    scene has no triangles to ray-trace the reference on. A failure is one warning line, never a failed run:
    the model is already written and usable. Ctrl-C / SIGTERM still interrupt (they are not Exceptions)."""
    from dmf.geometry import MeshGeometry

    if not isinstance(geometry, MeshGeometry):
        return False
    print(f"dmf train: calibrating MFAO against embree AO at {AO_POINTS} surface points ({AO_RAYS} rays each) "
          f"-> {out / AO_FILE}", file=sys.stderr)
    try:
        from dmf.apps import ambient_occlusion as ao
        from dmf.apps.ao_views import field_medial_numpy
        from dmf.fields import field_from_network

        medial_at, normal_at = field_medial_numpy(field_from_network(), params)
        constants, report = ao.calibrate_on_mesh(medial_at, normal_at, geometry.exact, AO_POINTS, AO_RAYS, seed)
        report["mesh"] = geometry.path
        ao.save_constants(out, constants, report)
    except Exception as e:  # noqa: BLE001 - any failure: the model stands, with the defaults
        reason = (str(e).strip().splitlines() or [""])[0]  # one line, whatever the exception says
        print(f"dmf train: warning: MFAO calibration failed ({type(e).__name__}: {reason}); {out} uses the default AO "
              f"constants ('dmf ao calibrate' retries)", file=sys.stderr)
        return False
    return True


# ---- several sources in one program ---------------------------------------------------------------------

POOL_CACHE = ".pools"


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


def shape_names(sources) -> list[str]:
    """A directory name per source: its stem, with -2, -3, ... where stems repeat."""
    names, seen = [], {}
    for src in sources:
        stem = pathlib.Path(str(src)).stem or "shape"
        seen[stem] = seen.get(stem, 0) + 1
        names.append(stem if seen[stem] == 1 else f"{stem}-{seen[stem]}")
    # A later stem may equal an earlier suffixed name ("a", "a", "a-2"): suffix until unique.
    taken: set[str] = set()
    for i, n in enumerate(names):
        base, j = n, 2
        while names[i] in taken:
            names[i] = f"{base}-{j}"
            j += 1
        taken.add(names[i])
    return names


def group_checkpoint_name(processes: distributed.Processes) -> str:
    """One process: group-checkpoint.npz; process I of N: group-checkpoint-I-of-N.npz (its own shapes only)."""
    from dmf.model.training import shapes

    if not processes.many:
        return shapes.GROUP_CHECKPOINT
    stem = shapes.GROUP_CHECKPOINT.removesuffix(".npz")
    return f"{stem}-{processes.index}-of-{processes.count}.npz"


def lock_name(processes: distributed.Processes) -> str:
    return LOCK if not processes.many else f"{LOCK.removesuffix('.lock')}-{processes.index}-of-{processes.count}.lock"


def _group_arguments(args, sources) -> str:
    """What every process of a group must have been given alike (all but --process-id)."""
    import json

    keys = ("out", "preset", "steps", "lbfgs_steps", "seed", "checkpoint_every", "overwrite", "time_budget",
            "coordinator", "num_processes")
    return json.dumps({"sources": list(sources), **{k: getattr(args, k, None) for k in keys}}, sort_keys=True)


def run_group(args, sources: list[str], processes: distributed.Processes = distributed.ONE_PROCESS) -> int:
    from dmf.geometry import load_geometry
    from dmf.model import training
    from dmf.model.training import shapes

    error = None
    try:
        if args.out is None:
            raise DmfInputError("several sources need --out DIR (each shape's model goes to DIR/<stem>/)")
        if getattr(args, "data_parallel", False):
            raise DmfInputError("--data-parallel trains one source on all devices; a group shards its shapes over "
                                "them already")
        if len(sources) < processes.count:
            raise DmfInputError(f"{len(sources)} sources for {processes.count} processes: each process trains at "
                                f"least one shape (give more sources or fewer processes)")
        check_out(pathlib.Path(args.out))
    except DmfInputError as e:
        error = e
    distributed.agree(_group_arguments(args, sources), "sources or options", processes)
    distributed.all_succeed(error, processes)
    # From here on each process trains its own shapes and needs nothing from the others.
    distributed.leave(processes)
    out = pathlib.Path(args.out)
    # Names come from the whole list, so that a shape's directory is the same whichever process trains it and
    # whichever other source fails to load.
    all_names = shape_names(sources)
    mine = distributed.owned(len(sources), processes)
    where = f" ({processes.label})" if processes.many else ""
    geometries, kept, names = [], [], []
    for i in mine:
        src = sources[i]
        try:
            geometry = load_geometry(src)
        except DmfInputError as e:
            print(f"dmf train{where}: skipping {src}: {e}", file=sys.stderr)
            continue
        if geometries and geometry.dim != geometries[0].dim:
            print(f"dmf train{where}: skipping {src}: a {geometry.dim}D source in a group of "
                  f"{geometries[0].dim}D ones", file=sys.stderr)
            continue
        geometries.append(geometry)
        kept.append(src)
        names.append(all_names[i])
    if not geometries:
        raise DmfInputError(f"none of the {len(mine)} sources{where} could be loaded; nothing trained")
    config, total = config_of(args, geometries[0].dim)
    # A group shares one network config: the cube holds all of this process's shapes.
    config = with_backface_extent(config, geometries, args)
    runs = [training.run_record(src, config, args.seed) for src in kept]
    group = shapes.group_run_record(runs, names)
    return run_in_out(out, total, lambda: _train_group(args, geometries, kept, names, runs, group, config, total,
                                                       out, processes), lock=lock_name(processes))


def _train_group(args, geometries, sources, names, runs, group, config, total: int, out: pathlib.Path,
                 processes: distributed.Processes = distributed.ONE_PROCESS) -> int:
    import jax

    from dmf.model import network, training
    from dmf.model.training import shapes

    checkpoint = out / group_checkpoint_name(processes)
    where = f" ({processes.label})" if processes.many else ""
    others = sorted(p.name for p in out.glob(shapes.GROUP_CHECKPOINT.removesuffix(".npz") + "*.npz")
                    if p.name != checkpoint.name)
    dirs = [out / n for n in names]
    resume = False
    if not args.overwrite:
        try:
            existing = [training.existing_run(d, r) for d, r in zip(dirs, runs)]
        except DmfInputError as e:
            raise DmfInputError(f"--out {out}: {e}; --overwrite starts over") from None
        if all(e.holds == "a finished model" and not e.differences for e in existing):
            print(f"dmf train{where}: {out} already holds the finished models of these {len(dirs)} runs; nothing to "
                  f"do (--overwrite trains them again)", file=sys.stderr)
            return 0
        if checkpoint.is_file():
            step, recorded = training.checkpoint_info(checkpoint)
            differences = shapes.group_differences(recorded, group)
            if differences:
                raise DmfInputError(f"--out {out} holds a checkpoint of another group ({'; '.join(differences[:3])}); "
                                    f"--overwrite starts over there (or give another --out)")
            resume = True
            print(f"dmf train{where}: resuming step {step} of {total} for {len(dirs)} shapes from {checkpoint}",
                  file=sys.stderr)
        else:
            for d, e in zip(dirs, existing):
                if e.holds != "nothing" and e.differences:
                    raise DmfInputError(f"--out {d} holds {e.holds} of another run, differing in "
                                        f"{', '.join(e.differences)}; --overwrite starts over there")
            if others:
                raise DmfInputError(f"--out {out} holds {', '.join(others)}, the checkpoint of a run with another "
                                    f"number of processes; rerun it with that layout, or --overwrite starts over")

    logs = [training.read_log(d / training.LOG) for d in dirs] if resume else [[] for _ in dirs]
    t0 = time.perf_counter()
    # A process trains its shapes on its own devices: shapes share nothing, so no step waits on another process.
    mesh = shapes.shape_mesh(distributed.local_devices())
    print(f"dmf train{where}: {len(dirs)} shapes on {mesh.devices.size} device(s) "
          f"({shapes.padded_count(len(dirs), mesh)} slots); building sample pools", file=sys.stderr)
    pools = shapes.build_pools_parallel(geometries, config, args.seed, source_ids=[r["source"] for r in runs],
                                        cache_dir=out / POOL_CACHE)

    def discard_old_models(step):
        for d in dirs:
            training.discard_model(d)
        for name in others:  # another layout's checkpoints would refuse the next run
            (out / name).unlink(missing_ok=True)
    result = shapes.train_shapes(geometries, config, seed=args.seed, checkpoint_path=checkpoint, resume=resume,
                                 show_progress=not args.quiet, pools=pools, logs=logs,
                                 time_budget_s=_remaining(config.time_budget_s, t0), run=group, log_dirs=dirs,
                                 on_checkpoint=discard_old_models if args.overwrite else None, mesh=mesh)
    if not result[0].log:
        raise DmfInputError(f"--time-budget {config.time_budget_s:g} s ran out before the first step "
                            f"(the sample pools took {time.perf_counter() - t0:.1f} s); nothing written")
    wall = round(time.perf_counter() - t0, 3)
    for d, name, src, geometry, res in zip(dirs, names, sources, geometries, result):
        config_dict = training.model_config(res.params, config, preset=args.preset, source=src, geometry=geometry,
                                            seed=args.seed)
        metrics = {"steps": total, "steps_done": res.steps_done, "param_count": network.param_count(res.params),
                   "wall_s": wall, "pool_s": round(res.pool_seconds, 3), "final": res.log[-1] if res.log else {},
                   "group": {"shapes": len(dirs), "devices": int(mesh.devices.size), "name": name,
                             "processes": jax.process_count(), "process": jax.process_index()}}
        (d / AO_FILE).unlink(missing_ok=True)
        training.save_trained_model(d, res.params, config_dict, res.log, metrics)
        print(f"dmf train{where}: wrote {d}", file=sys.stderr)
    if getattr(args, "ao_calibration", True):
        for d, geometry, res in zip(dirs, geometries, result):
            calibrate_ao(d, res.params, geometry, args.seed)
    return 0
