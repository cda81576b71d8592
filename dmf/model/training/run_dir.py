"""Training a source into a model directory, or a group of sources into one directory each: what `dmf train`,
`dmf demo` and the trained-model cache all run.

    outcome = train_model_directory("torus", pathlib.Path("runs/torus"), RunOptions(preset="quick"))

One run at a time per directory: a lock file there names the running pid and host; a second run is refused,
and the lock of a run that died without removing it is taken over. SIGTERM raises where Ctrl-C raises
KeyboardInterrupt, so that either writes a checkpoint at the current step; both leave as RunInterrupted.

A directory that holds this run's checkpoint is resumed, one that holds this run's finished model is left as
it is, and one that holds another run is refused unless the options say overwrite.

A group (a sequence of sources; dmf.model.training.shapes trains them in one program) gives each shape
OUT/<stem>/ (OUT/<stem>-2/ where stems repeat) in the format of a single run. A source that cannot be loaded
is reported in one line and skipped. The group's checkpoint is OUT/group-checkpoint.npz (one per process of
several), and the sample pools are cached under OUT/.pools by the source's hash.

This is the library half of `dmf train`: its lines on stderr start with "dmf train:" and its errors
(DmfInputError, one line each) name the command's flags, which are how users give these options.
"""
from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import pathlib
import signal
import socket
import sys
import time
from typing import Any, Callable, Mapping, NamedTuple, Sequence

from dmf import atomic, distributed
from dmf.errors import DmfInputError
from dmf.geometry import load_geometry
from dmf.model import network
from dmf.model.training import shapes
from dmf.model.training.checkpoints import CHECKPOINT, NO_RUN_RECORD, checkpoint_info, run_record
from dmf.model.training.config import TrainConfig, preset, with_backface_head
from dmf.model.training.loop import LOG, TrainResult, data_parallel_mesh, read_log, train
from dmf.model.training.model_dir import ExistingRun, discard_model, existing_run, model_config, save_trained_model
from dmf.model.training.pools import build_pools

LOCK = ".dmf-train.lock"
POOL_CACHE = ".pools"
# dmf.apps.ambient_occlusion.AO_FILE (a higher layer): constants fitted to a directory's earlier params, which
# must not outlive them.
AO_FILE = "ao.json"


@dataclasses.dataclass(frozen=True)
class RunOptions:
    """How to train: the preset and what replaces its values, and how to treat what the directory holds."""

    preset: str = "default"
    seed: int = 0
    steps: int | None = None  # main-phase steps (None: the preset's)
    lbfgs_steps: int | None = None  # final LBFGS iterations (None: the preset's)
    checkpoint_every: int | None = None
    time_budget_s: float | None = None  # wall seconds for the main phase, the pools included
    backface_weight: float | None = None  # with the backface head, supervised with this weight
    overrides: Mapping[str, Any] = dataclasses.field(default_factory=dict)  # any other TrainConfig fields
    overwrite: bool = False  # start over in a directory of another run (or of this one)
    show_progress: bool = True
    data_parallel: bool = False  # one source on all devices, each batch split over them


class RunOutcome(NamedTuple):
    directories: tuple[pathlib.Path, ...]  # the model directories, one per source trained (or found finished)
    results: tuple[TrainResult, ...]  # empty when the directories already held these finished runs
    config: TrainConfig
    seconds: float | None  # wall time of the training, the pools included (None: nothing was trained)
    skipped: tuple[str, ...] = ()  # a group's sources (of this process) that were skipped, "SOURCE: why"
    sources: int = 1  # the sources this process was given (a group's own share)


# Called with each written model directory, its params and its geometry (dmf train's MFAO calibration).
AfterSave = Callable[[pathlib.Path, Any, Any], Any]


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C would raise KeyboardInterrupt, so that the loop saves its progress for
    either the same way."""


class RunInterrupted(KeyboardInterrupt):
    """A run stopped by Ctrl-C or SIGTERM once its directory was locked; ``line`` says what was saved."""

    def __init__(self, line: str, terminated: bool):
        super().__init__(line)
        self.line, self.terminated = line, terminated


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


# ---- the configuration and where it goes ------------------------------------------------------------------

def train_config(options: RunOptions, geometries: Sequence) -> TrainConfig:
    """The preset for the sources' dimension with the options' changes; with a backface weight, the head's
    cube holds every geometry (a group shares one network config)."""
    config = preset(options.preset, geometries[0].dim)
    if options.overrides:
        config = dataclasses.replace(config, **options.overrides)
    changes = {name: value for name, value in (("steps", options.steps), ("lbfgs_steps", options.lbfgs_steps),
                                               ("checkpoint_every", options.checkpoint_every),
                                               # In the config, so that config.json and the run record say
                                               # which budget trained the params.
                                               ("time_budget_s", options.time_budget_s)) if value is not None}
    bdf = options.backface_weight
    if bdf is not None and not (math.isfinite(bdf) and bdf > 0):
        raise DmfInputError(f"--bdf takes a positive loss weight, got {bdf:g}")
    config = dataclasses.replace(config, **changes)
    if config.steps + config.lbfgs_steps < 1:
        raise DmfInputError(f"--steps {config.steps} and --lbfgs-steps {config.lbfgs_steps} train nothing "
                            f"(the {options.preset} preset runs {preset(options.preset).steps} + "
                            f"{preset(options.preset).lbfgs_steps}): give one of them >= 1")
    return config if bdf is None else with_backface_head(config, geometries, bdf)


def default_out(source, preset_name: str, run: dict) -> pathlib.Path:
    """runs/<stem>-<sha8>_<preset>: the content hash keeps x/mesh.ply and y/mesh.ply apart."""
    if "sha256" in run["source"]:
        return pathlib.Path("runs") / f"{pathlib.Path(source).stem}-{run['source']['sha256'][:8]}_{preset_name}"
    return pathlib.Path("runs") / f"{source}_{preset_name}"


def check_out(out: pathlib.Path) -> None:
    """The directory may be new and nested (it is made with its parents): what must be writable is the folder
    that its first missing part goes into. Checked before the pools, so a long run cannot die at its first
    checkpoint."""
    first_missing = out
    while not first_missing.exists() and not first_missing.parent.exists():
        first_missing = first_missing.parent
    atomic.check_output_dir(first_missing, "--out")


def check_out_kind(out: pathlib.Path, group: bool) -> None:
    """A single run's --out holds its model's files, a group's holds one folder per shape and the group's
    checkpoints: one folder cannot be both (issue 25: a run and a group once wrote into one --out)."""
    if not out.is_dir():
        return
    from dmf.model.model_io import PARAMS

    if group and any((out / name).exists() for name in (CHECKPOINT, PARAMS)):
        raise DmfInputError(f"--out {out} holds a single run's model; give the group its own folder")
    if not group and (any(out.glob(shapes.GROUP_CHECKPOINT.removesuffix(".npz") + "*.npz"))
                      or any(out.glob(f"*/{PARAMS}"))):
        raise DmfInputError(f"--out {out} holds a group of shapes; give this run its own folder")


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
    if not processes.many:
        return shapes.GROUP_CHECKPOINT
    return f"{shapes.GROUP_CHECKPOINT.removesuffix('.npz')}-{processes.index}-of-{processes.count}.npz"


def lock_name(processes: distributed.Processes) -> str:
    return LOCK if not processes.many else f"{LOCK.removesuffix('.lock')}-{processes.index}-of-{processes.count}.lock"


def untrainable(geometry) -> str | None:
    """Why a loaded source cannot be trained, or None: training supervises M by the exact medial field."""
    from dmf.geometry.scenes import TRAINABLE_SCENE_NAMES

    scene = getattr(geometry, "scene", None)
    if scene is not None and scene.medial is None:
        return (f"scene '{geometry.name}' has no closed-form medial field, which training needs (trainable "
                f"scenes: {', '.join(TRAINABLE_SCENE_NAMES)})")
    return None


def _source_key(src) -> str:
    """Two spellings of one source give one key: a file's resolved path, else the name (a scene)."""
    p = pathlib.Path(str(src))
    return str(p.resolve()) if p.exists() else str(src)


def check_group(sources: Sequence, out, options: RunOptions,
                processes: distributed.Processes = distributed.ONE_PROCESS) -> None:
    """A group's user errors that need nothing loaded (`dmf train` checks them on every process together)."""
    if out is None:
        raise DmfInputError("several sources need --out DIR (each shape's model goes to DIR/<stem>/)")
    if options.data_parallel:
        raise DmfInputError("--data-parallel trains one source on all devices; a group shards its shapes over "
                            "them already")
    if len(sources) < processes.count:
        raise DmfInputError(f"{len(sources)} sources for {processes.count} processes: each process trains at "
                            f"least one shape (give more sources or fewer processes)")
    check_out(pathlib.Path(out))
    check_out_kind(pathlib.Path(out), group=True)


# ---- one writer per directory ---------------------------------------------------------------------------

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


def _locked_run(out: pathlib.Path, lock: str, total: int, body: Callable[[], RunOutcome]) -> RunOutcome:
    """body() with `out` made and locked and SIGTERM raising, so that an interrupt checkpoints; an interrupt
    leaves as RunInterrupted."""
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        with out_lock(out, lock), sigterm_raises():
            return body()
    except KeyboardInterrupt as interrupt:
        raise RunInterrupted(interrupted_line(interrupt, total),
                             isinstance(interrupt.__cause__ or interrupt, Terminated)) from interrupt
    finally:
        # A run that wrote nothing (refused, or stopped before its first checkpoint) leaves no empty directory.
        if created and out.is_dir() and not any(out.iterdir()):
            with contextlib.suppress(OSError):  # another process of a group may have just written into it
                out.rmdir()


# ---- resume or refuse -----------------------------------------------------------------------------------

class Resumption(NamedTuple):
    finished: bool  # every directory holds the finished model of its run: nothing to do
    step: int | None  # the checkpoint's step to resume from (None: start from step 0)


def _refuse_another_run(directory: pathlib.Path, existing: ExistingRun, way_out: str) -> None:
    if existing.differences == (NO_RUN_RECORD,):
        raise DmfInputError(f"--out {directory} holds {existing.holds} with {NO_RUN_RECORD}; {way_out}")
    if existing.differences:
        raise DmfInputError(f"--out {directory} holds {existing.holds} of another run, differing in "
                            f"{', '.join(existing.differences)}; {way_out}")


def resume_or_refuse(out: pathlib.Path, directories: Sequence[pathlib.Path], runs: Sequence[dict],
                     group: dict | None = None, group_checkpoint: pathlib.Path | None = None,
                     foreign_checkpoints: Sequence[str] = ()) -> Resumption:
    """What to do with the directories' contents: nothing (each holds its run's finished model), resume a
    checkpoint of these runs (a single run's own, or the group's `group_checkpoint` recording `group`), or
    start over; DmfInputError when they hold another run, which only overwriting may replace.
    `foreign_checkpoints` are group checkpoints of another layout of processes in `out`."""
    try:
        existing = [existing_run(d, r) for d, r in zip(directories, runs)]
    except DmfInputError as e:
        raise DmfInputError(f"--out {out}: {e}; --overwrite starts over") from None
    if all(e.holds == "a finished model" and not e.differences for e in existing):
        return Resumption(True, None)
    if group is not None and group_checkpoint.is_file():
        step, recorded = checkpoint_info(group_checkpoint)
        differences = shapes.group_differences(recorded, group)
        if differences:
            raise DmfInputError(f"--out {out} holds a checkpoint of another group ({'; '.join(differences[:3])}); "
                                f"--overwrite starts over there (or give another --out)")
        return Resumption(False, step)
    way_out = "--overwrite starts over there" + (" (or give another --out)" if group is None else "")
    for d, e in zip(directories, existing):
        _refuse_another_run(d, e, way_out)
    if foreign_checkpoints:
        raise DmfInputError(f"--out {out} holds {', '.join(foreign_checkpoints)}, the checkpoint of a run with "
                            f"another number of processes; rerun it with that layout, or --overwrite starts over")
    if group is None and existing[0].holds == "a checkpoint":
        return Resumption(False, existing[0].step)
    return Resumption(False, None)


# ---- the entry point ------------------------------------------------------------------------------------

def train_model_directory(source, out, options: RunOptions, *, geometry=None, after_save: AfterSave | None = None,
                          processes: distributed.Processes = distributed.ONE_PROCESS) -> RunOutcome:
    """Train `source` (a mesh or PNG path, or a scene name) into the model directory `out` (None: default_out),
    or, given a sequence of sources, each into out/<name>/ in one program (the shapes this process owns of
    `processes`). `geometry`: the single source already loaded. `after_save(directory, params, geometry)` runs
    once every model of the call is written. RunInterrupted on Ctrl-C or SIGTERM, with a checkpoint written."""
    if isinstance(source, (str, os.PathLike)):
        return _train_single(source, out, options, geometry, after_save)
    return _train_group(list(source), out, options, processes, after_save)


def _remaining(budget, t0):
    """The budget counts from the run's start, so the pools' time comes out of it."""
    return None if budget is None else budget - (time.perf_counter() - t0)


def _metrics(total: int, result: TrainResult, wall_s: float, **extra) -> dict:
    return {"steps": total, "steps_done": result.steps_done, "param_count": network.param_count(result.params),
            "wall_s": wall_s, "pool_s": round(result.pool_seconds, 3), "final": result.log[-1] if result.log else {},
            **extra}


def _save(directory: pathlib.Path, result: TrainResult, config_dict: dict, metrics: dict, where: str) -> None:
    # An ao.json already here was fitted to other params (an overwrite of an older run): gone before the new
    # model is, so that neither a skipped nor a failed calibration leaves it beside the new model.
    (directory / AO_FILE).unlink(missing_ok=True)
    save_trained_model(directory, result.params, config_dict, result.log, metrics)
    print(f"dmf train{where}: wrote {directory}", file=sys.stderr)


def _nothing_trained(config: TrainConfig, t0: float) -> DmfInputError:
    return DmfInputError(f"--time-budget {config.time_budget_s:g} s ran out before the first step "
                         f"(the sample pools took {time.perf_counter() - t0:.1f} s); nothing written")


def _train_single(source, out, options: RunOptions, geometry, after_save) -> RunOutcome:
    geometry = load_geometry(source) if geometry is None else geometry
    reason = untrainable(geometry)
    if reason is not None:
        raise DmfInputError(reason)
    config = train_config(options, [geometry])
    total = config.steps + config.lbfgs_steps
    run = run_record(source, config, options.seed)
    out = default_out(source, options.preset, run) if out is None else pathlib.Path(out)
    check_out(out)
    check_out_kind(out, group=False)

    def body() -> RunOutcome:
        checkpoint = out / CHECKPOINT
        resumption = Resumption(False, None)
        if not options.overwrite:
            resumption = resume_or_refuse(out, [out], [run])
            if resumption.finished:
                print(f"dmf train: {out} already holds the finished model of this run (same source, config and "
                      f"seed); nothing to do (--overwrite trains it again)", file=sys.stderr)
                return RunOutcome((out,), (), config, None)
            if resumption.step is not None:
                print(f"dmf train: resuming step {resumption.step} of {total} from {checkpoint}", file=sys.stderr)
        resume = resumption.step is not None
        log = read_log(out / LOG) if resume else []
        t0 = time.perf_counter()
        print(f"dmf train: building sample pools for {source}", file=sys.stderr)
        pools = build_pools(geometry, config, options.seed)
        # Overwriting: the old model stays until the new run's first checkpoint is on disk, so a run killed
        # before then loses nothing; after it, the directory must not show the old model under the new run.
        on_checkpoint = (lambda step: discard_model(out)) if options.overwrite else None
        result = train(geometry, config, seed=options.seed, checkpoint_path=checkpoint, resume=resume,
                       show_progress=options.show_progress, pools=pools, log=log,
                       time_budget_s=_remaining(config.time_budget_s, t0), run=run, on_checkpoint=on_checkpoint,
                       mesh=data_parallel_mesh() if options.data_parallel else None)
        if not result.log:
            raise _nothing_trained(config, t0)
        config_dict = model_config(result.params, config, preset=options.preset, source=source, geometry=geometry,
                                   seed=options.seed)
        seconds = time.perf_counter() - t0
        _save(out, result, config_dict, _metrics(total, result, round(seconds, 3)), "")
        if after_save is not None:
            after_save(out, result.params, geometry)
        return RunOutcome((out,), (result,), config, seconds)

    return _locked_run(out, LOCK, total, body)


def _train_group(sources: list, out, options: RunOptions, processes: distributed.Processes,
                 after_save) -> RunOutcome:
    import jax

    check_group(sources, out, options, processes)
    out = pathlib.Path(out)
    # Names come from the whole list, so that a shape's directory is the same whichever process trains it and
    # whichever other source fails to load.
    all_names = shape_names(sources)
    mine = distributed.owned(len(sources), processes)
    where = f" ({processes.label})" if processes.many else ""
    first = {}
    for i, src in enumerate(sources):
        first.setdefault(_source_key(src), i)
    geometries, kept, names, skipped = [], [], [], []

    def skip(src, why):
        print(f"dmf train{where}: skipping {src}: {why}", file=sys.stderr)
        skipped.append(f"{src}: {why}")

    for i in mine:
        src = sources[i]
        j = first[_source_key(src)]
        if j != i:
            skip(src, f"the same source as source {j + 1} ({sources[j]})")
            continue
        try:
            geometry = load_geometry(src)
        except DmfInputError as e:
            skip(src, e)
            continue
        reason = untrainable(geometry)
        if reason is not None:
            skip(src, reason)
            continue
        if geometries and geometry.dim != geometries[0].dim:
            skip(src, f"a {geometry.dim}D source in a group of {geometries[0].dim}D ones")
            continue
        geometries.append(geometry)
        kept.append(src)
        names.append(all_names[i])
    if not geometries:
        raise DmfInputError(f"none of the {len(mine)} sources{where} could be trained; nothing trained")
    config = train_config(options, geometries)
    total = config.steps + config.lbfgs_steps
    runs = [run_record(src, config, options.seed) for src in kept]
    group = shapes.group_run_record(runs, names)
    dirs = [out / n for n in names]

    def body() -> RunOutcome:
        checkpoint = out / group_checkpoint_name(processes)
        others = sorted(p.name for p in out.glob(shapes.GROUP_CHECKPOINT.removesuffix(".npz") + "*.npz")
                        if p.name != checkpoint.name)
        resumption = Resumption(False, None)
        if not options.overwrite:
            resumption = resume_or_refuse(out, dirs, runs, group, checkpoint, others)
            if resumption.finished:
                print(f"dmf train{where}: {out} already holds the finished models of these {len(dirs)} runs; "
                      f"nothing to do (--overwrite trains them again)", file=sys.stderr)
                return RunOutcome(tuple(dirs), (), config, None, tuple(skipped), len(mine))
            if resumption.step is not None:
                print(f"dmf train{where}: resuming step {resumption.step} of {total} for {len(dirs)} shapes from "
                      f"{checkpoint}", file=sys.stderr)
        resume = resumption.step is not None
        logs = [read_log(d / LOG) for d in dirs] if resume else [[] for _ in dirs]
        t0 = time.perf_counter()
        # A process trains its shapes on its own devices: shapes share nothing, so no step waits on another.
        mesh = shapes.shape_mesh(distributed.local_devices())
        print(f"dmf train{where}: {len(dirs)} shapes on {mesh.devices.size} device(s) "
              f"({shapes.padded_count(len(dirs), mesh)} slots); building sample pools", file=sys.stderr)
        pools = shapes.build_pools_parallel(geometries, config, options.seed, source_ids=[r["source"] for r in runs],
                                            cache_dir=out / POOL_CACHE)

        def discard_old_models(step):
            for d in dirs:
                discard_model(d)
            for name in others:  # another layout's checkpoints would refuse the next run
                (out / name).unlink(missing_ok=True)
        results = shapes.train_shapes(geometries, config, seed=options.seed, checkpoint_path=checkpoint,
                                      resume=resume, show_progress=options.show_progress, pools=pools, logs=logs,
                                      time_budget_s=_remaining(config.time_budget_s, t0), run=group, log_dirs=dirs,
                                      on_checkpoint=discard_old_models if options.overwrite else None, mesh=mesh)
        if not results[0].log:
            raise _nothing_trained(config, t0)
        seconds = time.perf_counter() - t0
        for d, name, src, geometry, result in zip(dirs, names, kept, geometries, results):
            config_dict = model_config(result.params, config, preset=options.preset, source=src, geometry=geometry,
                                       seed=options.seed)
            group_info = {"shapes": len(dirs), "devices": int(mesh.devices.size), "name": name,
                          "processes": jax.process_count(), "process": jax.process_index()}
            _save(d, result, config_dict, _metrics(total, result, round(seconds, 3), group=group_info), where)
        if after_save is not None:
            for d, geometry, result in zip(dirs, geometries, results):
                after_save(d, result.params, geometry)
        return RunOutcome(tuple(dirs), tuple(results), config, seconds, tuple(skipped), len(mine))

    return _locked_run(out, lock_name(processes), total, body)
