"""Several processes (one per host, or several on one) as one run, on `jax.distributed`.

A launcher starts the same command in every process and says who is who in the
environment: `JAX_COORDINATOR_ADDRESS` (host:port of process 0), `JAX_NUM_PROCESSES` and
`JAX_PROCESS_ID`; or Slurm / Open MPI's own variables, which JAX reads itself. The run's
mesh then spans every process's devices, process 0 alone writes the run dir (every
process writes its shards of a checkpoint), and the loop's stop decisions (a signal, the
time budget, the target) are agreed between the processes after each chunk.
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.experimental import multihost_utils

# Seconds without a heartbeat after which the survivors stop: a killed process ends the run.
HEARTBEAT_TIMEOUT_S = 20


def _int(name: str) -> int:
    value = os.environ.get(name)
    try:
        return int(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be an integer (JAX_COORDINATOR_ADDRESS is set), got {value!r}") from None


def _launched_by_cluster() -> bool:
    return int(os.environ.get("SLURM_NTASKS", "1")) > 1 or int(os.environ.get("OMPI_COMM_WORLD_SIZE", "1")) > 1


def requested() -> bool:
    """Whether the environment names several processes (a launcher started this one)."""
    return "JAX_COORDINATOR_ADDRESS" in os.environ or _launched_by_cluster()


def initialize() -> bool:
    """Join the processes the environment names (before anything starts a JAX backend);
    True where there are several. One process (nothing set): a no-op."""
    address = os.environ.get("JAX_COORDINATOR_ADDRESS")
    if not requested():
        return False
    if address is not None:
        n, pid = _int("JAX_NUM_PROCESSES"), _int("JAX_PROCESS_ID")
        if n < 1 or not 0 <= pid < n:
            raise ValueError(f"JAX_PROCESS_ID: must be in [0, JAX_NUM_PROCESSES = {n}), got {pid}")
    # XLA:CPU needs a collectives library across processes (tests, CPU clusters); GPUs use NCCL.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    if address is None:
        jax.distributed.initialize(heartbeat_timeout_seconds=HEARTBEAT_TIMEOUT_S)
        return jax.process_count() > 1
    jax.distributed.initialize(address, n, pid, heartbeat_timeout_seconds=HEARTBEAT_TIMEOUT_S)
    return n > 1


def is_main() -> bool:
    """Whether this process writes the run dir (process 0; the only one without jax.distributed)."""
    return jax.process_index() == 0


def agree(*flags: bool) -> tuple[bool, ...]:
    """Each flag True on every process if it is True on any (one process: the flags)."""
    if jax.process_count() == 1:
        return tuple(bool(f) for f in flags)
    every = np.asarray(multihost_utils.process_allgather(np.asarray(flags, bool)))
    return tuple(bool(f) for f in every.reshape(-1, len(flags)).any(axis=0))


def barrier(name: str) -> None:
    """Wait until every process gets here (one process: nothing)."""
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(name)


def gathered(tree):
    """`tree` with every array whole in this process (a seed-sharded array of several
    processes gathered from them; a collective where any is): what the evaluation takes."""
    def whole(x):
        if not isinstance(x, jax.Array) or x.is_fully_addressable:
            return x
        return multihost_utils.process_allgather(x, tiled=True)

    return jax.tree.map(whole, tree)
