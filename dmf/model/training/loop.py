"""The training loop: jitted solver steps over the pools, the training log, checkpoints and resumption.

A run is a pure function of (geometry, config, seed) unless a time budget stops it: the data key of step
s is fold_in(key, s), and a killed run resumed from its checkpoint continues bitwise where it stopped.
A KeyboardInterrupt (Ctrl-C, or the SIGTERM handler of `dmf train`) writes a checkpoint at the last
completed step and becomes a TrainInterrupted, so that it too resumes bitwise. While the loop runs, SIGINT and
SIGTERM are only recorded, and acted on between steps (`signals_between_steps`).
"""
from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import pathlib
import signal
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm.auto import tqdm

from dmf import atomic
from dmf.errors import DmfInputError
from dmf.model import losses, network
from dmf.model.training.checkpoints import (checkpoint_info, checkpoint_phase, load_checkpoint, run_differences,
                                            save_checkpoint)
from dmf.model.training.config import TrainConfig
from dmf.model.training.pools import Pools, build_pools
from dmf.model.training import steps
from dmf.model.training.solvers import split_constants, state_loss_and_terms

LOG = "train_log.csv"
LOG_COLUMNS = ("step", "loss") + losses.TERMS + ("seconds",)


class TrainInterrupted(KeyboardInterrupt):
    """A KeyboardInterrupt that says where training stopped; a KeyboardInterrupt still, so that callers that
    catch one (or let it end the program) behave as before. ``saved``: a checkpoint was written at ``step``
    by the interrupt (False when nothing had run since the last one). The original interrupt is __cause__."""

    def __init__(self, step: int, total_steps: int, saved: bool):
        super().__init__(f"training interrupted at step {step} of {total_steps}")
        self.step, self.total_steps, self.saved = step, total_steps, saved


class TrainResult(NamedTuple):
    params: dict
    log: list[dict]  # one row per logged step: step, loss, the unweighted terms, seconds of loop time
    seconds: float  # wall time of the call, pools included
    pool_seconds: float
    steps_done: int = 0  # steps run by this call (less than the total when resumed or stopped early)


def _log_row(step: int, state, seconds: float) -> dict:
    loss, terms = state_loss_and_terms(state)
    return {"step": step, "loss": np.nan if loss is None else float(loss),
            **{k: float(v) for k, v in terms.items()}, "seconds": round(seconds, 3)}


def _save_progress(checkpoint_path, params, state, step: int, key_data, phase: str, log: list[dict],
                   run: dict | None) -> None:
    """The log beside the checkpoint, then the checkpoint, so that a resumed run continues both. In this
    order a run killed between the two writes has logged past its checkpoint, which a resumed run trims;
    the other order would lose the rows since the previous checkpoint."""
    write_log(pathlib.Path(checkpoint_path).parent / LOG, log)
    save_checkpoint(checkpoint_path, params, state, step, np.asarray(key_data), phase, run)


def train(
    geometry,
    config: TrainConfig,
    seed: int = 0,
    checkpoint_path=None,
    resume: bool = True,
    show_progress: bool = True,
    pools: Pools | None = None,
    stop_after: int | None = None,
    log: list[dict] | None = None,
    time_budget_s: float | None = None,
    run: dict | None = None,
    on_checkpoint: Callable[[int], None] | None = None,
    mesh=None,
) -> TrainResult:
    """Train a medial field on the geometry. Resumes from ``checkpoint_path`` if it exists and ``resume``.

    ``stop_after`` ends the run early after that global step (a checkpoint is written there).
    ``time_budget_s`` (default: the config's) ends the run once this call has run that long; the result
    is then not a function of the seed alone, so the resume test uses a preset without one.
    ``run`` (checkpoints.run_record) is written into each checkpoint, and a checkpoint is resumed only if it
    records the same run (DmfInputError otherwise). ``on_checkpoint(step)`` is called after each checkpoint
    is on disk (`dmf train --overwrite` removes the previous model there, not before). A KeyboardInterrupt
    (and its subclasses, such as the SIGTERM of `dmf train`) checkpoints the last completed step, with the
    log rows an uninterrupted run has by then, and is raised again as TrainInterrupted.

    ``mesh`` (a `jax.sharding.Mesh`, e.g. `data_parallel_mesh()`) trains data-parallel: the pools and the
    parameters are replicated on its devices, every batch is sharded along its first axis, and the compiler
    reduces the gradients; the same run as on one device up to float reordering. The checkpoint is the same,
    so a run resumes on any number of devices."""
    resuming = checkpoint_path is not None and resume and pathlib.Path(checkpoint_path).exists()
    if resuming and run is not None:
        differences = run_differences(checkpoint_info(checkpoint_path)[1], run)
        if differences:
            raise DmfInputError(f"{checkpoint_path}: a checkpoint of another run: {'; '.join(differences)}")
    t0 = time.perf_counter()
    if pools is None:
        pools = build_pools(geometry, config, seed)
    pool_seconds = time.perf_counter() - t0
    jpools = Pools(*map(jnp.asarray, pools))
    if mesh is not None:
        replicated = NamedSharding(mesh, PartitionSpec())
        jpools = jax.device_put(jpools, replicated)

    key = jax.random.PRNGKey(seed)
    k_init, k_data = jax.random.split(key)
    params0 = network.init(k_init, dataclasses.replace(config.network, dim=geometry.dim))
    if mesh is not None:
        params0 = jax.device_put(params0, replicated)
    trainable, constants = split_constants(params0)
    total_steps = config.steps + config.lbfgs_steps

    lbfgs_key = jax.random.fold_in(k_data, 2**30)

    def lbfgs_batch_key(step):
        # One fixed batch per block of lbfgs_rotate iterations: LBFGS needs a deterministic objective.
        return jax.random.fold_in(lbfgs_key, (step - config.steps) // max(config.lbfgs_rotate, 1))

    def init_state(phase, trainable, step=0):
        if phase == "sgd":
            return steps.sgd_init(config, mesh, trainable, constants, jpools, k_data)
        return steps.lbfgs_init(config, mesh, trainable, constants, jpools, lbfgs_batch_key(step))

    def params_of(trainable):
        return {**trainable, "constants": constants}

    step = 0
    phase = "sgd" if config.steps > 0 else "lbfgs"
    state = init_state(phase, trainable)
    log = [] if log is None else log
    if resuming:
        template = init_state(checkpoint_phase(checkpoint_path), trainable, config.steps)
        loaded, state, step, _, phase = load_checkpoint(checkpoint_path, template)
        trainable, _ = split_constants({**loaded, "constants": constants})

    def save(trainable, state, step, phase, logs):
        _save_progress(checkpoint_path, params_of(trainable), state, step, k_data, phase, logs[0], run)

    program = LoopProgram(init_state=init_state,
                       sgd_update=lambda tr, st, step: steps.sgd_update(config, mesh, tr, st, constants, jpools, k_data,
                                                                   jnp.asarray(step, jnp.int32)),
                       lbfgs_update=lambda tr, st, step: steps.lbfgs_update(config, mesh, tr, st, constants, jpools,
                                                                       lbfgs_batch_key(step)),
                       log_rows=lambda step, state, seconds: [_log_row(step, state, seconds)],
                       save=save if checkpoint_path is not None else None)
    trainable, state, step, steps_done = run_loop(program, config, trainable, state, step, phase, [log], t0,
                                                  total_steps, stop_after, time_budget_s, show_progress, on_checkpoint)
    return TrainResult(params_of(trainable), log, time.perf_counter() - t0, pool_seconds, steps_done)


def data_parallel_mesh(devices=None) -> Mesh:
    """A one-axis ("batch") mesh over the devices (default all) for `train(..., mesh=...)`."""
    return Mesh(np.asarray(list(jax.devices() if devices is None else devices)), ("batch",))


class LoopProgram(NamedTuple):
    """What `run_loop` needs of a run, one shape or many (`dmf.model.training.shapes`): the solver state of a
    phase, the two updates, the log rows of a step (one per shape) and the checkpoint writer (None: none)."""

    init_state: Callable  # (phase, trainable, step) -> state
    sgd_update: Callable  # (trainable, state, step) -> (trainable, state)
    lbfgs_update: Callable  # (trainable, state, step) -> (trainable, state)
    log_rows: Callable  # (step, state, loop seconds) -> list of rows, one per shape
    save: Callable | None  # (trainable, state, step, phase, logs) -> None


@contextlib.contextmanager
def signals_between_steps():
    """Within the block SIGINT and SIGTERM are recorded, not raised; the yielded function acts on a recorded
    one (the handler that was in place before the block runs: Ctrl-C's KeyboardInterrupt, `dmf train`'s
    SIGTERM → Terminated), and is called between steps; a signal recorded after the last call is acted on when
    the block ends. A KeyboardInterrupt raised where the signal lands can land inside XLA's compilation or a
    JAX garbage-collection callback: issue 25 saw SIGSEGV after "interrupted" in 6 of 6 tries during the
    first LBFGS compile, and once the interrupt swallowed by the callback. Outside the main thread, where
    handlers cannot be set, nothing changes."""
    pending: list[int] = []
    watched = (signal.SIGINT, signal.SIGTERM)
    try:
        previous = {s: signal.signal(s, lambda signum, frame: pending.append(signum)) for s in watched}
    except ValueError:
        yield lambda: None
        return

    def act() -> None:
        if not pending:
            return
        signum = pending[0]
        pending.clear()
        handler = previous[signum]
        if callable(handler):
            handler(signum, None)
        elif handler != signal.SIG_IGN:  # SIG_DFL: what the default does (Python's SIGINT default raises)
            raise KeyboardInterrupt

    try:
        yield act
        act()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def run_loop(program: LoopProgram, config: TrainConfig, trainable, state, step: int, phase: str,
             logs: list[list[dict]], t0: float, total_steps: int, stop_after: int | None,
             time_budget_s: float | None, show_progress: bool, on_checkpoint) -> tuple:
    """The steps from `step` (resumed or 0) to the end, the budget or `stop_after`, with the log and
    checkpoints; (trainable, state, step, steps_done). ``logs`` holds one log per shape, extended in place."""
    for log in logs:
        log[:] = [row for row in log if row["step"] <= step]  # rows logged after the checkpoint are redone

    end = total_steps if stop_after is None else min(total_steps, stop_after)
    bar = tqdm(total=total_steps, initial=step, disable=not show_progress, desc="train", unit="step",
               dynamic_ncols=True, file=None)
    t_loop = time.perf_counter()
    steps_done = 0
    last_saved = step
    budget = config.time_budget_s if time_budget_s is None else time_budget_s
    elapsed_before = logs[0][-1]["seconds"] if logs[0] else 0.0

    def loop_seconds():
        return elapsed_before + time.perf_counter() - t_loop

    def log_step(step, state):
        for log, row in zip(logs, program.log_rows(step, state, loop_seconds())):
            log.append(row)
        return row

    def save(trainable, state, step, phase):
        if program.save is not None:
            program.save(trainable, state, step, phase, logs)
            if on_checkpoint is not None:
                on_checkpoint(step)

    # What an interrupt saves: one tuple, stored once per step after the step has completed, so that an
    # interrupt landing anywhere (between the update and the step count, or between a phase switch and its
    # state) cannot pair a step with the parameters or state of another.
    done = (step, trainable, state, phase)
    try:
        with signals_between_steps() as act_on_signals:
            while step < end:
                act_on_signals()
                if budget is not None and time.perf_counter() - t0 > budget:
                    end = step
                    break  # out of time (the last state is checkpointed below)
                if phase == "sgd" and step >= config.steps:
                    phase = "lbfgs"
                    state = program.init_state(phase, trainable, step)
                elif phase == "lbfgs" and step > config.steps and (step - config.steps) % max(config.lbfgs_rotate, 1) == 0:
                    state = program.init_state(phase, trainable, step)
                if phase == "sgd":
                    trainable, state = program.sgd_update(trainable, state, step)
                else:
                    trainable, state = program.lbfgs_update(trainable, state, step)
                done = (step + 1, trainable, state, phase)
                step += 1
                steps_done += 1
                bar.update(1)
                if step % config.log_every == 0 or step == end:
                    rows = program.log_rows(step, state, loop_seconds())
                    for log, row in zip(logs, rows):
                        log.append(row)
                    terms = {k: v for k, v in rows[0].items() if k not in ("step", "loss", "seconds")}
                    bar.set_postfix({k: f"{v:.2e}" for k, v in list(terms.items())[:4]}, refresh=False)
                    bad = [i for i, row in enumerate(rows) if not np.isfinite(row["loss"])]
                    if bad:
                        which = f" (shape {bad[0]})" if len(rows) > 1 else ""
                        raise FloatingPointError(f"loss became {rows[bad[0]]['loss']} at step {step}{which}")
                if step % config.checkpoint_every == 0 or step == end:
                    save(trainable, state, step, phase)
                    last_saved = step
            # A run stopped by its budget ends between log and checkpoint steps: record where it stopped.
            if steps_done and (not logs[0] or logs[0][-1]["step"] != step):
                log_step(step, state)
            if steps_done and last_saved != step:
                save(trainable, state, step, phase)
    except KeyboardInterrupt as interrupt:
        if isinstance(interrupt, TrainInterrupted):
            raise
        step, trainable, state, phase = done
        saved = program.save is not None and step != last_saved
        if saved:
            # Only the rows an uninterrupted run has: a log step whose row the interrupt pre-empted gets it
            # (from the same state, so the same values), rows past the step are dropped; no off-grid row, so
            # that the resumed run's log is the uninterrupted one's.
            for log in logs:
                log[:] = [row for row in log if row["step"] <= step]
            if (step % config.log_every == 0 or step == end) and (not logs[0] or logs[0][-1]["step"] != step):
                log_step(step, state)
            save(trainable, state, step, phase)
        raise TrainInterrupted(step, total_steps, saved) from interrupt
    finally:
        bar.close()
    return trainable, state, step, steps_done


def write_log(path, log: list[dict]) -> None:
    """The log as CSV, with the columns of LOG_COLUMNS that any row has."""
    cols = [c for c in LOG_COLUMNS if any(c in row for row in log)] if log else ["step", "loss", "seconds"]
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore")
    writer.writeheader()
    for row in log:
        writer.writerow(row)
    atomic.save_text(path, buf.getvalue())


def read_log(path) -> list[dict]:
    p = pathlib.Path(path)
    if not p.exists():
        return []
    with open(p, newline="") as f:
        rows = list(csv.DictReader(f))
    out = []
    for r in rows:
        row = {k: float(v) for k, v in r.items() if v not in ("", None)}
        row["step"] = int(row["step"])
        out.append(row)
    return out
