"""Several processes on JAX's distributed runtime: start-up from flags or from the launcher's environment,
which shapes of a group a process owns, and the few collectives the commands need (agreement, gathering).

    dmf train a.ply b.ply c.ply --out DIR --coordinator host0:12355 --num-processes 2 --process-id 0  # host0
    dmf train a.ply b.ply c.ply --out DIR --coordinator host0:12355 --num-processes 2 --process-id 1  # host1
    srun -n 8 dmf train --list shapes.txt --out DIR     # SLURM: JAX reads rank, size and coordinator from srun
    mpirun -n 8 dmf train --list shapes.txt --out DIR   # Open MPI likewise

Shapes are independent, so a group's processes share no state while they train: process I trains shapes
I, I + N, I + 2N, ... of the group on its own devices and writes only their model directories and its own
checkpoint. The runtime's collectives are used where the processes must agree (the same sources, config and
seed on all of them, checked before anything is written) and, for a render, to gather the image. Without
flags and outside srun/mpirun, nothing starts and a command runs as one process.

This module imports no JAX at the top, so that `dmf --help` stays instant.
"""
from __future__ import annotations

import hashlib
import os
import re
from typing import NamedTuple, Sequence

from dmf.errors import DmfInputError

# Set by srun and by mpirun for every task they start; one task is an ordinary single-process run. An
# salloc shell has SLURM_NTASKS but no step, so a command typed there does not wait for peers that never come.
LAUNCHER_SIZES = (("SLURM_STEP_NUM_TASKS", "srun"), ("OMPI_COMM_WORLD_SIZE", "mpirun"))
JOIN_TIMEOUT_S = 300.0
MESSAGE_BYTES = 480  # one error line per process, gathered as fixed-size bytes (collectives need static shapes)


class Processes(NamedTuple):
    """This process's place among the command's processes."""
    index: int
    count: int

    @property
    def many(self) -> bool:
        return self.count > 1

    @property
    def label(self) -> str:
        # 0-based, as --process-id and the group checkpoint's name group-checkpoint-I-of-N.npz are.
        return f"process {self.index} of {self.count}" if self.many else ""


ONE_PROCESS = Processes(0, 1)


def check_layout(coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None,
                 timeout_s: float = JOIN_TIMEOUT_S) -> None:
    """One-line errors for a layout of processes, before anything is started. They name the `dmf` flags
    that give each value (dmf.cli.distributed_options), the only way users set them."""
    given = [v is not None for v in (coordinator, num_processes, process_id)]
    if any(given) and not all(given):
        raise DmfInputError("--coordinator, --num-processes and --process-id go together: give all three")
    if not (timeout_s > 0 and timeout_s < 1e6):
        raise DmfInputError(f"--join-timeout must be a positive number of seconds, got {timeout_s}")
    if not all(given):
        return
    if (not re.fullmatch(r"(?:[^\s:\[\]]+|\[[0-9A-Fa-f:.]+\]):\d{1,5}", coordinator)
            or not 0 < split_address(coordinator)[1] < 65536):
        raise DmfInputError(f"--coordinator takes HOST:PORT (an IPv6 address in brackets: [::1]:PORT) with a port "
                            f"in 1-65535, got {coordinator!r}")
    if num_processes < 1:
        raise DmfInputError(f"--num-processes must be >= 1, got {num_processes}")
    if not 0 <= process_id < num_processes:
        raise DmfInputError(f"--process-id must be in [0, {num_processes}), got {process_id}")


def split_address(address: str) -> tuple[str, int]:
    """(host, port) of HOST:PORT or [IPv6]:PORT (the host without its brackets)."""
    host, port = address.rsplit(":", 1)
    return (host[1:-1] if host.startswith("[") and host.endswith("]") else host), int(port)


def launcher_size(environ=os.environ) -> tuple[int, str | None]:
    """(tasks, launcher) when this process was started by srun or mpirun with more than one task, else (1, None)."""
    for name, launcher in LAUNCHER_SIZES:
        value = environ.get(name, "")
        if value.isdigit() and int(value) > 1:
            return int(value), launcher
    return 1, None


def initialize(coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None,
               timeout_s: float = JOIN_TIMEOUT_S) -> Processes:
    """Start jax.distributed from an explicit layout (all three of coordinator, num_processes, process_id), or
    from srun's / mpirun's environment, before any JAX computation; the single process otherwise. On CPU the
    collectives are gloo's (XLA's CPU default has none across processes)."""
    check_layout(coordinator, num_processes, process_id, timeout_s)
    timeout_s = float(timeout_s)
    flags = coordinator is not None
    tasks, launcher = launcher_size()
    if not flags and launcher is None:
        return ONE_PROCESS
    if flags and num_processes == 1:
        return ONE_PROCESS
    import sys

    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    # A peer that never comes shows as a silent wait until the timeout: say what is being waited for.
    print(f"dmf: joining {f'{num_processes} processes at {coordinator}' if flags else f'{launcher} ({tasks} tasks)'}"
          f"{f' as process {process_id}' if flags else ''} (waiting up to {timeout_s:g} s for the others)",
          file=sys.stderr, flush=True)
    if flags:
        _reach_coordinator(coordinator, process_id, num_processes, timeout_s)
    try:
        if flags:
            jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                                       process_id=process_id, initialization_timeout=max(1, int(timeout_s)))
        else:
            jax.distributed.initialize(initialization_timeout=max(1, int(timeout_s)))
    except (RuntimeError, ValueError) as e:
        where = f"--coordinator {coordinator}" if flags else f"{launcher}'s environment ({tasks} tasks)"
        reason = (str(e).strip().splitlines() or [type(e).__name__])[0][:200]
        raise DmfInputError(f"could not start {where} as one of several processes: {reason}") from None
    return Processes(jax.process_index(), jax.process_count())


JOIN_GREETING = b"dmf-join"
SELF_GREETING = b"dmf-self"  # process 0's own check that its --coordinator address reaches it


def _reach_coordinator(address: str, process_id: int, num_processes: int, timeout_s: float) -> None:
    """Meet on the coordinator's port before JAX does. JAX's client aborts the interpreter (a C++ check, no
    exception, a stack trace) when the coordinator cannot be reached in time, when its port is taken, or
    when a peer never comes, so each is found here first, as a one-line error on the process that sees it.

    Process 0 listens on the port until the N − 1 others have each sent "dmf-join I N", answers "go" to
    all of them and closes the port, where JAX's coordinator service then starts; the others retry the
    connection until the timeout and wait for the "go". A peer that starts JAX's client a moment before the
    service is up is fine: the client retries until its own timeout."""
    import socket
    import time

    host, port = split_address(address)
    deadline = time.monotonic() + timeout_s
    if process_id == 0:
        _gather_peers(address, host, port, num_processes, deadline, timeout_s)
        return
    # The address as given: process 0 refuses a peer given another one (JAX's client would abort on it).
    greeting = JOIN_GREETING + f" {process_id} {num_processes} {address}\n".encode()
    while True:
        try:
            with socket.create_connection((host, port), timeout=2.0) as s:
                s.sendall(greeting)
                s.settimeout(max(deadline - time.monotonic(), 1.0))
                answer = s.makefile("rb").readline().strip()
        except OSError as e:
            if time.monotonic() > deadline:
                raise DmfInputError(f"--coordinator {address}: nothing answers there after {timeout_s:g} s "
                                    f"({e.strerror or e}); start process 0 with the same --coordinator") from None
            time.sleep(0.5)
            continue
        if answer == b"go":
            return
        if answer.startswith(b"no "):
            raise DmfInputError(f"--coordinator {address}: process 0 refused process {process_id}: "
                                f"{answer[3:].decode(errors='replace')[:200]}")
        if time.monotonic() > deadline:
            raise DmfInputError(f"--coordinator {address}: process 0 did not let process {process_id} in after "
                                f"{timeout_s:g} s (the others did not all come)")
        time.sleep(0.5)


def _listener(address: str, port: int):
    """A socket listening on `port` on every interface, IPv6 and IPv4 where the system has both."""
    import socket

    try:
        if socket.has_dualstack_ipv6():
            return socket.create_server(("", port), family=socket.AF_INET6, dualstack_ipv6=True, reuse_port=False,
                                        backlog=8)
        return socket.create_server(("", port), backlog=8)
    except OSError as e:
        raise DmfInputError(f"--coordinator {address}: process 0 cannot listen on port {port} here "
                            f"({e.strerror or e}); choose a free port") from None


def _reaches_itself(address: str, host: str, port: int) -> None:
    """Process 0's own --coordinator must lead back to it: JAX's coordinator client on process 0 connects to
    that address, and aborts the interpreter when it cannot (an unknown host, another machine's address)."""
    import socket

    try:
        with socket.create_connection((host, port), timeout=5.0) as s:
            s.sendall(SELF_GREETING + b"\n")
    except OSError as e:
        raise DmfInputError(f"--coordinator {address}: process 0 cannot reach its own coordinator address "
                            f"({e.strerror or e}); give process 0 this machine's host name or address") from None


def _gather_peers(address: str, host: str, port: int, num_processes: int, deadline: float, timeout_s: float) -> None:
    import socket
    import time

    joined: dict[int, socket.socket] = {}
    with _listener(address, port) as listener:
        _reaches_itself(address, host, port)
        try:
            while len(joined) < num_processes - 1:
                left = deadline - time.monotonic()
                if left <= 0:
                    missing = [str(i) for i in range(1, num_processes) if i not in joined]
                    raise DmfInputError(f"--coordinator {address}: process{'es' if len(missing) > 1 else ''} "
                                        f"{', '.join(missing)} of {num_processes} did not join within "
                                        f"{timeout_s:g} s; start them with the same --coordinator")
                listener.settimeout(min(left, 1.0))
                try:
                    conn, _ = listener.accept()
                except socket.timeout:
                    continue
                conn.settimeout(5.0)
                try:
                    words = conn.makefile("rb").readline().split()
                except OSError:
                    conn.close()
                    continue
                if words == [SELF_GREETING]:
                    conn.close()
                    continue
                refusal = join_refusal(words, num_processes, joined, address)
                if refusal is not None:
                    try:
                        conn.sendall(b"no " + refusal.encode() + b"\n")
                    except OSError:
                        pass
                    conn.close()
                    if refusal.startswith(("a process started with", "a process given")):
                        raise DmfInputError(f"--coordinator {address}: {refusal}")
                    continue
                joined[int(words[1])] = conn
            for conn in joined.values():
                try:
                    conn.sendall(b"go\n")
                except OSError:
                    pass
        finally:
            for conn in joined.values():
                conn.close()


def join_refusal(words: list[bytes], num_processes: int, joined: dict, address: str) -> str | None:
    """Why a join request is refused (None: it is let in)."""
    if len(words) != 4 or words[0] != JOIN_GREETING or not words[1].isdigit() or not words[2].isdigit():
        return "not a dmf process"  # a port scan or a stray client: ignored
    index, count, given = int(words[1]), int(words[2]), words[3].decode(errors="replace")
    if count != num_processes:
        return f"a process started with --num-processes {count}, process 0 with {num_processes}"
    if given != address:
        return f"a process given --coordinator {given[:100]}, process 0 {address}: give every process the same one"
    if not 0 < index < num_processes:
        return f"process id {index} is out of range"
    if index in joined:
        return f"process id {index} is taken"
    return None


def owned(count: int, processes: Processes) -> list[int]:
    """The group members process I trains: I, I + N, ... (dealt in turn, so that sizes sorted in a list
    spread evenly)."""
    return list(range(processes.index, count, processes.count))


def _gather_bytes(data: bytes, size: int):
    import numpy as np
    from jax.experimental import multihost_utils

    buf = np.zeros(size, np.uint8)
    raw = data[:size]
    buf[:len(raw)] = np.frombuffer(raw, np.uint8)
    return np.asarray(multihost_utils.process_allgather(buf))  # (processes, size)


def agree(text: str, what: str, processes: Processes) -> None:
    """Every process must have been given the same `text` (its arguments, say): a hash of it is gathered,
    and a difference is one error line on every process."""
    if not processes.many:
        return
    digests = _gather_bytes(hashlib.sha256(text.encode()).digest(), 32)
    differ = [i for i in range(len(digests)) if bytes(digests[i]) != bytes(digests[0])]
    if differ:
        raise DmfInputError(f"the processes were given different {what}: process{'es' if len(differ) > 1 else ''} "
                            f"{', '.join(str(i) for i in differ)} differ from process 0 (start every process with "
                            f"the same command, apart from --process-id)")


def all_succeed(error: DmfInputError | None, processes: Processes) -> None:
    """A collective check point: if any process met a user error, every process raises it (the first one's
    line, naming the process), so that no process waits in a collective for a peer that has stopped."""
    if not processes.many:
        if error is not None:
            raise error
        return
    lines = _gather_bytes(str(error).encode()[:MESSAGE_BYTES - 1] + b"\0" if error is not None else b"", MESSAGE_BYTES)
    for i, row in enumerate(lines):
        message = bytes(row).split(b"\0")[0].decode(errors="replace")
        if message:
            raise DmfInputError(message if i == processes.index else f"process {i}: {message}")


def checked_together(prepare, processes: Processes):
    """prepare()'s result; a user error (DmfInputError) in it on any process is raised on every process
    (`all_succeed`), so that none goes on to a collective that its stopped peer will never join."""
    try:
        result, error = prepare(), None
    except DmfInputError as e:
        result, error = None, e
    all_succeed(error, processes)
    return result


def leave(processes: Processes) -> None:
    """Leave the runtime (jax.distributed.shutdown, a barrier of every process): for work that needs no
    collective after its start, such as a group's training. Process 0 hosts the coordination service, and a
    peer that misses its heartbeats aborts the others, so a process that stayed would be stopped by a
    killed peer and would stop every peer when it finished first; once out, each process runs on its own
    devices alone, and a killed one resumes from its own checkpoint."""
    if processes.many:
        import jax

        jax.distributed.shutdown()


def host_arrays(tree):
    """A pytree of jax.Arrays on the host as numpy, the shards of other processes gathered (an all-gather)
    where an array is not fully addressable here."""
    import jax
    import numpy as np
    from jax.experimental import multihost_utils

    def one(a):
        if a is None:
            return None
        if isinstance(a, jax.Array) and not a.is_fully_addressable:
            return np.asarray(multihost_utils.process_allgather(a, tiled=True))
        return np.asarray(jax.device_get(a))
    return jax.tree_util.tree_map(one, tree, is_leaf=lambda x: x is None)


def local_devices() -> Sequence:
    import jax

    return jax.local_devices()
