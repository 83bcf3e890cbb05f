"""Several processes (one or more hosts) on JAX's own distributed runtime: the flags, the start, the rows.

    fsg-jax train  ... --coordinator HOST:PORT --num-processes N --process-id I
    fsg-jax tables ... --coordinator HOST:PORT --num-processes N --process-id I

`initialize` is called by those commands' run paths (never at import): with the three flags it starts
``jax.distributed`` with them; with none it lets ``jax.distributed`` detect a cluster it knows (SLURM,
Open MPI, Kubernetes, Cloud TPU) and stays single-process when there is none (or when JAX already ran in
the process). On CPU the processes' collectives
go through gloo. After it, ``jax.devices()`` spans every process and ``jax.local_devices()`` are this
process's.

Data. Every process builds the same global batch order (the samplers are pure functions of seed, epoch and
step) and loads only its rows (`ProcessRows`: rows ``[I * B / N, (I + 1) * B / N)`` of every batch of B);
`global_batch` assembles the global array from them (``jax.make_array_from_process_local_data``).

Start. Before ``jax.distributed.initialize`` the processes meet on the coordinator's port (`rendezvous`, plain
TCP: process 0 listens, the others connect and say who they are) for at most ``--init-timeout`` seconds, so
that a coordinator that never comes up, or a peer that never joins, is one error line naming the address and
the missing process ids instead of JAX's C++ abort after its own ``initialization_timeout`` (which cannot be
caught in Python). JAX's service then takes over the same port.

Failure. A process that dies makes the others' next collective fail (gloo: connection closed) or, when no
collective is running, the coordination service's heartbeat time out; `exit_on_failure` turns either into
one error line and a non-zero exit instead of a hang at interpreter shutdown.
"""

from __future__ import annotations

import contextlib
import errno
import os
import socket
import sys
import time

import numpy as np

from fsg_jax.data.episodes import stack_items

HEARTBEAT_TIMEOUT_S = 30  # a process silent for this long counts as dead (jax's default is 100 s)
INIT_TIMEOUT_S = 120  # how long every process waits for the others to join (jax's default is 300 s)
HELLO = b"fsg-jax-join 1"  # a peer's greeting starts with this (name, protocol version), then "N I"


def add_arguments(parser) -> None:
    g = parser.add_argument_group("several processes (docs/scale-out.md)")
    g.add_argument("--coordinator", metavar="HOST:PORT", default=None,
                   help="address of process 0's coordination service (every process passes the same one)")
    g.add_argument("--num-processes", type=int, default=None, metavar="N", help="number of processes")
    g.add_argument("--process-id", type=int, default=None, metavar="I", help="this process's index, 0..N-1")
    g.add_argument("--heartbeat-timeout", type=int, default=HEARTBEAT_TIMEOUT_S, metavar="S",
                   help=f"seconds after which a silent process counts as dead (default {HEARTBEAT_TIMEOUT_S})")
    g.add_argument("--init-timeout", type=int, default=INIT_TIMEOUT_S, metavar="S",
                   help=f"seconds every process waits for the coordinator and the other processes to join "
                        f"(default {INIT_TIMEOUT_S})")


def initialize(coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None,
               heartbeat_timeout_s: int = HEARTBEAT_TIMEOUT_S, init_timeout_s: int = INIT_TIMEOUT_S) -> int:
    """Start JAX's distributed runtime (before any JAX computation); returns the number of processes.

    All three of `coordinator`, `num_processes`, `process_id` or none of them (cluster auto-detection);
    ``num_processes=1`` alone starts nothing."""
    import jax

    if jax.distributed.is_initialized():  # a second command of the same process
        return jax.process_count()
    given = {"--coordinator": coordinator, "--num-processes": num_processes, "--process-id": process_id}
    if num_processes == 1 and coordinator is None and process_id in (None, 0):
        return 1
    if any(v is not None for v in given.values()):
        missing = [k for k, v in given.items() if v is None]
        if missing:
            raise ValueError(f"{', '.join(missing)} missing: give --coordinator, --num-processes and --process-id "
                             "together (or none, on a cluster jax.distributed detects)")
        if num_processes < 1 or not 0 <= process_id < num_processes:
            raise ValueError(f"--process-id {process_id} must be in 0..{num_processes - 1} (--num-processes "
                             f"{num_processes})")
        host, _, port = coordinator.rpartition(":")
        if not host or not port.isdigit():
            raise ValueError(f"--coordinator {coordinator!r} is not HOST:PORT")
    if heartbeat_timeout_s < 1:
        raise ValueError(f"--heartbeat-timeout must be >= 1 s, got {heartbeat_timeout_s}")
    if init_timeout_s < 1:
        raise ValueError(f"--init-timeout must be >= 1 s, got {init_timeout_s}")
    if coordinator is not None:  # every process alive and agreed before jax's runtime (which aborts on a timeout)
        rendezvous(coordinator, num_processes, process_id, init_timeout_s)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU processes talk through gloo
    s = int(heartbeat_timeout_s)
    kwargs = {"heartbeat_timeout_seconds": s, "shutdown_timeout_seconds": s,
              "initialization_timeout": int(init_timeout_s)}
    if coordinator is None:
        try:
            jax.distributed.initialize(**kwargs)
        except ValueError:  # no cluster environment jax knows: one process
            return 1
        except RuntimeError:  # JAX already ran in this process (an embedding program, tests): it stays one
            return 1
    else:
        jax.distributed.initialize(coordinator, num_processes=num_processes, process_id=process_id, **kwargs)
    return jax.process_count()


def initialize_from_args(args) -> int:
    return initialize(getattr(args, "coordinator", None), getattr(args, "num_processes", None),
                      getattr(args, "process_id", None), getattr(args, "heartbeat_timeout", HEARTBEAT_TIMEOUT_S),
                      getattr(args, "init_timeout", INIT_TIMEOUT_S))


# ---- the rendezvous before jax.distributed ----------------------------------------------------------------


def rendezvous(coordinator: str, num_processes: int, process_id: int, timeout_s: float) -> None:
    """Wait (at most `timeout_s`) until all `num_processes` processes reached this point with the same
    `coordinator` and `num_processes`. Raises TimeoutError naming the address and the process ids that did
    not join, ValueError for a peer with other flags. The port is free again when this returns."""
    host, _, port = coordinator.rpartition(":")
    deadline = time.monotonic() + timeout_s
    if process_id == 0:
        _gather(int(port), coordinator, num_processes, deadline, timeout_s)
    else:
        _join(host.strip("[]"), int(port), coordinator, num_processes, process_id, deadline, timeout_s)


def _listen(port: int, coordinator: str) -> socket.socket:
    """A listening socket on `port` of every interface (IPv6 and IPv4 where the host has both)."""
    try:
        try:
            return socket.create_server(("", port), family=socket.AF_INET6, dualstack_ipv6=True)
        except OSError as err:
            if err.errno == errno.EADDRINUSE or not socket.has_ipv6:
                raise
            return socket.create_server(("", port))  # no IPv6 on this host
    except OSError as err:
        raise OSError(f"--coordinator {coordinator}: process 0 cannot listen on port {port} ({err.strerror or err}); "
                      f"is another run using it?") from None


def _gather(port: int, coordinator: str, n: int, deadline: float, timeout_s: float) -> None:
    """Process 0: accept every peer's greeting, then tell each the outcome (b"go", or the error line)."""
    peers: dict[int, socket.socket] = {}
    server = _listen(port, coordinator)
    error = None
    try:
        while len(peers) < n - 1 and error is None:
            left = deadline - time.monotonic()
            if left <= 0:
                missing = [i for i in range(1, n) if i not in peers]
                error = TimeoutError(f"process{'es' if len(missing) > 1 else ''} {', '.join(map(str, missing))} "
                                     f"did not join the coordinator {coordinator} within {timeout_s:g} s "
                                     f"(--init-timeout); start every process with the same --coordinator and "
                                     f"--num-processes")
                break
            server.settimeout(left)
            try:
                conn, _ = server.accept()
            except TimeoutError:
                continue
            pid, problem = _read_greeting(conn, n, peers, deadline)
            if problem:
                _send_and_close(conn, f"error coordinator {coordinator}: {problem}")
                if pid is not None:  # a process with other flags: every process is told, the run cannot start
                    error = ValueError(f"coordinator {coordinator}: {problem}")
                continue
            peers[pid] = conn
        verdict = "go" if error is None else f"{'timeout' if isinstance(error, TimeoutError) else 'error'} {error}"
        for conn in peers.values():
            _send_and_close(conn, verdict)
    finally:
        server.close()
    if error is not None:
        raise type(error)(f"process 0 of {n}: {error}")


def _read_greeting(conn: socket.socket, n: int, peers: dict, deadline: float) -> tuple[int | None, str | None]:
    """(process id, None) of a well-formed greeting; (id or None, the problem) otherwise."""
    conn.settimeout(max(0.1, min(5.0, deadline - time.monotonic())))
    try:
        words = conn.recv(256).split()
    except OSError:
        return None, "no greeting"
    if len(words) != 4 or b" ".join(words[:2]) != HELLO or not all(w.isdigit() for w in words[2:]):
        return None, "not an fsg-jax process"
    their_n, pid = int(words[2]), int(words[3])
    if their_n != n:
        return pid, f"process {pid} was started with --num-processes {their_n}, process 0 with {n}"
    if not 0 < pid < n or pid in peers:
        return pid, f"process id {pid} was given twice or is out of 1..{n - 1}"
    return pid, None


def _send_and_close(conn: socket.socket, text: str) -> None:
    """Send one line and wait briefly for the peer to close first (so that the port is not left in TIME_WAIT)."""
    try:
        conn.settimeout(2.0)
        conn.sendall(text.encode() + b"\n")
        conn.shutdown(socket.SHUT_WR)
        conn.recv(16)
    except OSError:
        pass
    finally:
        conn.close()


def _join(host: str, port: int, coordinator: str, n: int, pid: int, deadline: float, timeout_s: float) -> None:
    """Process 1..N-1: connect (retrying until process 0 listens), greet, wait for process 0's verdict."""
    conn = None
    while conn is None:
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError(f"process {pid} of {n}: no coordinator at {coordinator} within {timeout_s:g} s "
                               f"(--init-timeout): process 0 did not start, or the address is wrong or unreachable")
        try:
            conn = socket.create_connection((host, port), timeout=min(left, 5.0))
        except OSError:
            time.sleep(min(0.2, max(left, 0.0)))
    with conn:
        # process 0 answers by its own deadline; wait a little longer, so that its line (naming who is missing) wins
        conn.settimeout(max(0.1, deadline - time.monotonic()) + 5.0)
        try:
            conn.sendall(HELLO + f" {n} {pid}\n".encode())
            reply = conn.recv(4096).decode(errors="replace").strip()
        except TimeoutError:
            reply = "timeout " + (f"joined the coordinator {coordinator}, but not every process joined within "
                                  f"{timeout_s:g} s (--init-timeout)")
        except OSError:
            reply = ""
    kind, _, text = reply.partition(" ")
    if kind == "go":
        return
    if kind == "timeout":
        raise TimeoutError(f"process {pid} of {n}: {text}")
    if kind == "error":
        raise ValueError(f"process {pid} of {n}: {text}")
    raise ConnectionError(f"process {pid} of {n}: the coordinator {coordinator} closed the connection before every "
                          f"process joined (did process 0 stop?)")


def process_index() -> int:
    import jax

    return jax.process_index()


def process_count() -> int:
    import jax

    return jax.process_count()


def is_primary() -> bool:
    """Whether this process writes the shared outputs (metrics, plots, tables, progress bars)."""
    return process_index() == 0


def sync(name: str) -> None:
    """Wait until every process got here (nothing with one process)."""
    if process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def local_rows(batch_size: int) -> tuple[int, int]:
    """[lo, hi) of this process's rows of a global batch of `batch_size`."""
    n, i = process_count(), process_index()
    if batch_size % n:
        raise ValueError(f"config.train.batch_size {batch_size} is not divisible by {n} processes")
    per = batch_size // n
    return i * per, (i + 1) * per


class ProcessRows:
    """An `EpisodeSampler` seen through this process's rows [lo, hi) of each batch (same `position`,
    `steps_per_epoch`; `batch` builds only those items)."""

    def __init__(self, sampler, lo: int, hi: int):
        self.sampler, self.lo, self.hi = sampler, int(lo), int(hi)
        self.steps_per_epoch = sampler.steps_per_epoch

    def position(self, global_step: int) -> tuple[int, int]:
        return self.sampler.position(global_step)

    def batch_items(self, epoch: int, step: int, pool=None) -> list[dict]:
        return self.sampler.batch_items(epoch, step, pool, (self.lo, self.hi))

    def batch(self, epoch: int, step: int, pool=None) -> dict:
        return stack_items(self.batch_items(epoch, step, pool))


def global_batch(local: dict, sharding) -> dict:
    """The global batch (sharded on its leading axis) from this process's rows of it."""
    import jax

    return {k: jax.make_array_from_process_local_data(sharding, np.asarray(v)) for k, v in local.items()}


@contextlib.contextmanager
def exit_on_failure(command: str):
    """For a command's run path: with several processes, an error ends this process at once with one line
    naming the process (exit 2 for input errors, 1 otherwise), skipping the shutdown barrier that would wait
    for a dead peer. With one process errors propagate unchanged."""
    try:
        yield
    except BaseException as err:  # noqa: BLE001 - every failure must end the process group
        if isinstance(err, SystemExit) and not err.code or process_count() <= 1:
            raise
        text = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        if "gloo" in text.lower() or "connection" in text.lower() or "heartbeat" in text.lower():
            text = (f"lost contact with another process ({text}): it died or its host is unreachable; rerun every "
                    f"process with the same flags to resume")
        print(f"fsg-jax {command}: error: process {process_index()} of {process_count()}: {text}", file=sys.stderr,
              flush=True)
        sys.stdout.flush()
        os._exit(2 if isinstance(err, (OSError, ValueError, FloatingPointError)) else 1)
