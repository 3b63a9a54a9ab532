"""Several processes, one job: ``jax.distributed`` for sweeps and tuning validation.

Every process runs the same command. After :func:`initialize`, ``jax.devices()`` lists the
devices of all processes, so the sweep's mesh (``pamjax.sweep.sweep``) and the tuner's
validation batch are sharded over all of them; results are gathered to every process
(:func:`gather`) and only process 0 writes (:func:`is_writer`).

Where the cluster comes from, in this order:

1. flags: ``--coordinator HOST:PORT --num-processes P --process-id I``;
2. environment: ``JAX_COORDINATOR_ADDRESS`` (read by JAX itself) with ``PAMJAX_NUM_PROCESSES``
   and ``PAMJAX_PROCESS_ID`` — what a Kubernetes job or a shell loop can set;
3. SLURM: inside an ``srun`` step with more than one task (``SLURM_STEP_ID`` set,
   ``SLURM_NTASKS`` > 1), JAX's own cluster detection finds coordinator, count and rank.

On CPUs the collectives go over gloo (``jax_cpu_collectives_implementation``). Why a process
never hangs forever: joining waits at most ``timeout`` seconds for the others, and once running,
JAX's coordination service declares a process dead after ``timeout`` seconds without its
heartbeat. In both cases JAX's runtime ends the process itself (SIGABRT, after its own
"Terminating process because the JAX distributed service detected fatal errors" line), which
Python cannot catch; :func:`initialize` therefore says first, on stderr, whom it waits for and
for how long, so that the last lines a user sees explain the stop.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from .errors import InputError


def use_all_cores() -> None:
    """One XLA host device per core, unless the user's XLA_FLAGS already choose.

    XLA's CPU backend runs one computation on one device with intra-op threading, which on this
    model's small fused loops was slower on two cores than on one (BENCHMARKS.md); batches
    sharded over one device per core run 3× faster. Must run before JAX creates its backend.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={os.cpu_count() or 1}".strip()


class ClusterError(InputError):
    """A bad cluster description, or the processes could not find each other."""


@dataclasses.dataclass(frozen=True)
class Cluster:
    """coordinator: ``HOST:PORT`` of process 0's service (None: detected from SLURM);
    num_processes, process_id: P and this process's rank I (None: detected); timeout: s."""

    coordinator: str | None
    num_processes: int | None
    process_id: int | None
    timeout: int = 120


def _env_int(name: str) -> int | None:
    v = os.environ.get(name)
    if v is None or v == "":
        return None
    try:
        return int(v)
    except ValueError:
        raise ClusterError(f"{name}={v!r}: must be an integer") from None


def from_flags_and_env(coordinator=None, num_processes=None, process_id=None, timeout: int = 120) -> Cluster | None:
    """The cluster this process belongs to, or None for a single-process run (nothing set)."""
    if timeout is None or timeout < 1:
        raise ClusterError(f"--dist-timeout {timeout}: must be at least 1 second")
    flags = (coordinator, num_processes, process_id)
    coordinator = coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS") or None
    num_processes = num_processes if num_processes is not None else _env_int("PAMJAX_NUM_PROCESSES")
    process_id = process_id if process_id is not None else _env_int("PAMJAX_PROCESS_ID")
    given = [v is not None for v in (coordinator, num_processes, process_id)]
    if not any(given):
        slurm_tasks = _env_int("SLURM_NTASKS") or 1
        if os.environ.get("SLURM_STEP_ID") is not None and slurm_tasks > 1:
            return Cluster(None, None, None, timeout)
        return None
    if not all(given):
        missing = [n for n, g in zip(("--coordinator", "--num-processes", "--process-id"), given) if not g]
        source = "flags" if any(v is not None for v in flags) else "environment"
        raise ClusterError(
            f"a multi-process run needs all of --coordinator, --num-processes and --process-id "
            f"(or JAX_COORDINATOR_ADDRESS, PAMJAX_NUM_PROCESSES, PAMJAX_PROCESS_ID); "
            f"missing from the {source}: {', '.join(missing)}"
        )
    host, sep, port = coordinator.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ClusterError(f"--coordinator {coordinator!r}: must be HOST:PORT with a port in 1 … 65535")
    if num_processes < 1:
        raise ClusterError(f"--num-processes {num_processes}: must be at least 1")
    if not 0 <= process_id < num_processes:
        raise ClusterError(f"--process-id {process_id}: must be in 0 … {num_processes - 1} (--num-processes {num_processes})")
    return Cluster(coordinator, num_processes, process_id, timeout)


class JoinError(RuntimeError):
    """The processes of a multi-process run could not start together (not the user's input: exit code 1)."""


def initialize(cluster: Cluster) -> None:
    """Join the cluster; must run before JAX creates a backend (the ``pamjax`` command does)."""
    import sys

    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    where = cluster.coordinator or "the SLURM step's coordinator"
    print(
        f"pamjax: process {cluster.process_id if cluster.process_id is not None else '?'} of "
        f"{cluster.num_processes or '?'}: joining the cluster at {where}; if the other processes do not join "
        f"within {cluster.timeout} s (--dist-timeout), or one of them stops answering later, this process "
        "stops",
        file=sys.stderr,
        flush=True,
    )
    try:
        jax.distributed.initialize(
            coordinator_address=cluster.coordinator,
            num_processes=cluster.num_processes,
            process_id=cluster.process_id,
            initialization_timeout=cluster.timeout,
            heartbeat_timeout_seconds=cluster.timeout,
        )
    except Exception as e:  # JAX raises XlaRuntimeError/RuntimeError/ValueError here
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise JoinError(
            f"process {cluster.process_id} of {cluster.num_processes} could not join the cluster at "
            f"{where} within {cluster.timeout} s (--dist-timeout): {first}"
        ) from None


def process_count() -> int:
    import jax

    return jax.process_count()


def process_index() -> int:
    import jax

    return jax.process_index()


def is_writer() -> bool:
    """True on the process that writes the outputs (process 0; every process when alone)."""
    return process_index() == 0


def gather(tree):
    """NumPy copies of a pytree of (possibly globally sharded) arrays, on every process."""
    import jax

    if process_count() == 1:
        return jax.tree.map(np.asarray, tree)
    from jax.experimental import multihost_utils

    return jax.tree.map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))


def agree(values: np.ndarray) -> np.ndarray:
    """Process 0's ``values`` on every process (e.g. which checkpointed chunks exist)."""
    if process_count() == 1:
        return np.asarray(values)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.broadcast_one_to_all(np.asarray(values)))


def join(cluster: Cluster | None) -> None:
    """Join ``cluster`` (None: alone, nothing to do) and say on stderr how many devices there are."""
    if cluster is None:
        return
    import sys

    import jax

    jax.config.update("jax_enable_x64", True)
    initialize(cluster)
    print(
        f"process {jax.process_index()} of {jax.process_count()}: {len(jax.devices())} devices in all, "
        f"{jax.local_device_count()} here",
        file=sys.stderr,
    )


def writes(cluster: Cluster | None) -> bool:
    """False on the processes of a multi-process run other than 0: they compute but write nothing."""
    return cluster is None or is_writer()


def start_together(cluster: Cluster | None, check):
    """Run ``check()`` (the output-folder and resume checks) on the writer and tell every process
    whether it passed, so that a refusal by process 0 stops the others with a message instead of
    a hang. Returns what ``check()`` returned on the writer, None on the other processes."""
    from .errors import UsageError

    error, result = None, None
    if writes(cluster):
        try:
            result = check()
        except InputError as e:
            error = e
    if cluster is not None:
        ok = bool(agree(np.array([error is None]))[0])
        if not ok and error is None:
            raise UsageError("process 0 refused to start (its reason is on its stderr); nothing was written")
    if error is not None:
        raise error
    return result


def not_the_writer(cluster: Cluster | None, out) -> bool:
    """On a process other than 0: say so on stderr and return True (the caller writes nothing)."""
    if writes(cluster):
        return False
    import sys

    import jax

    print(f"process {jax.process_index()} of {jax.process_count()}: done; process 0 writes {out}", file=sys.stderr)
    return True
