"""Multi-process (multi-host) start-up and the host side of batch-sharded arrays.

``initialize`` starts ``jax.distributed`` for N cooperating processes, one per host (or several on
one host, as the tests do on 127.0.0.1). On the CPU backend the cross-process collectives (the
gradient all-reduce of data parallelism) need an implementation: gloo, set before the backend
starts. jax 0.10's default already is gloo; setting it explicitly keeps older/newer defaults
(``'none'`` in jax < 0.5) from silently giving a backend that cannot all-reduce across processes.

``process_local(x)`` is the inverse of ``train_step.shard_batch`` on one process: a global array
sharded over the batch axis across processes cannot be fetched with ``np.asarray`` (it spans
devices of other processes); its process-local rows, in order, are what this process loaded.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.experimental import multihost_utils

__all__ = ["initialize", "process_local"]


def initialize(
    coordinator_address: str | None = None,
    num_processes: int = 1,
    process_id: int = 0,
    cpu_collectives: str = "gloo",
) -> None:
    """Start ``jax.distributed`` when ``num_processes > 1`` (a no-op for one process).

    Args:
      coordinator_address: ``host:port`` of process 0. None: let JAX detect the cluster
        (SLURM, Open MPI, TPU pods), which then also supplies the process count and id.
      num_processes, process_id: this job's size and this process's rank in [0, num_processes).
      cpu_collectives: ``jax_cpu_collectives_implementation`` to set first (``'gloo'``, ``'mpi'``).
    Raises:
      ValueError: naming the argument, on a bad address, count or rank.
    """
    if num_processes < 1 or not 0 <= process_id < num_processes:
        raise ValueError(f"process_id {process_id} must be in [0, num_processes {num_processes})")
    if num_processes == 1:
        return
    if coordinator_address:
        host, _, port = coordinator_address.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ValueError(f"coordinator_address {coordinator_address!r} is not host:port")

    if (
        cpu_collectives
        and jax.config.values.get("jax_cpu_collectives_implementation") != cpu_collectives
    ):
        jax.config.update("jax_cpu_collectives_implementation", cpu_collectives)
    if coordinator_address:
        jax.distributed.initialize(
            coordinator_address=coordinator_address,
            num_processes=num_processes,
            process_id=process_id,
        )
    else:
        jax.distributed.initialize()
    # Build the cross-process collective context now, while every process has just left the
    # initialize barrier: gloo gives up when peers reach their first collective > 30 s apart
    # (one process still compiling or loading while another waits).
    multihost_utils.sync_global_devices("dnet_jax.training.distributed.initialize")


def process_local(x) -> np.ndarray:
    """The rows of a batch-sharded (or replicated) ``jax.Array`` held by this process, as numpy.

    For ``x`` of global shape (B, ...) sharded on axis 0 over P processes, returns this process's
    (B/P, ...) block in global row order: exactly the local batch given to ``shard_batch``. A
    fully addressable array (one process) is returned whole. Replicated shards are taken once.
    """
    if getattr(x, "is_fully_addressable", True):
        return np.asarray(x)
    if x.is_fully_replicated:
        return np.asarray(x.addressable_shards[0].data)
    blocks = {}
    for shard in x.addressable_shards:
        start = shard.index[0].start if shard.index and shard.index[0].start is not None else 0
        blocks.setdefault(start, np.asarray(shard.data))
    return np.concatenate([blocks[k] for k in sorted(blocks)], axis=0)
