"""The flags of several processes (`dmf render`, `dmf train`): --coordinator, --num-processes, --process-id
and --join-timeout, read into dmf.distributed's plain functions. Imports no JAX, like dmf.distributed."""
from __future__ import annotations

import argparse
import json

from dmf import distributed


def add_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("several processes (jax.distributed; srun and mpirun are detected without flags)")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="address of process 0's coordination service (the same on every process)")
    g.add_argument("--num-processes", type=int, default=None, metavar="N", help="how many processes take part")
    g.add_argument("--process-id", type=int, default=None, metavar="I", help="this process's index, 0 to N-1")
    g.add_argument("--join-timeout", type=float, default=distributed.JOIN_TIMEOUT_S, metavar="S",
                   help=f"seconds to wait for the other processes at the start "
                        f"(default {distributed.JOIN_TIMEOUT_S:g})")


def _layout(args) -> dict:
    # getattr: a command may build its Namespace by hand (tests, `dmf demo`) without these flags.
    return {"coordinator": getattr(args, "coordinator", None), "num_processes": getattr(args, "num_processes", None),
            "process_id": getattr(args, "process_id", None),
            "timeout_s": getattr(args, "join_timeout", distributed.JOIN_TIMEOUT_S)}


def check_arguments(args) -> None:
    """The flags' one-line errors, before anything is started."""
    distributed.check_layout(**_layout(args))


def initialize(args) -> distributed.Processes:
    """`distributed.initialize` from the flags (or srun's / mpirun's environment without them)."""
    return distributed.initialize(**_layout(args))


def agree_on_arguments(args, processes: distributed.Processes) -> None:
    """`distributed.agree` on a command's parsed arguments, all but --process-id."""
    given = {k: v for k, v in sorted(vars(args).items()) if k not in ("process_id", "func")}
    distributed.agree(json.dumps(given, sort_keys=True, default=repr), "arguments", processes)
