"""Data parallelism: one "data" mesh axis over all devices; state replicated, batch sharded.

With ``jax.jit`` over global arrays, every batch reduction (BatchNorm statistics, the loss mean,
the bit-error histogram) is over the whole global batch, so N devices compute what one device
computes for the same batch.  Multi-host runs call ``jax.distributed.initialize()`` first
(``distributed=True`` in the config); each host then feeds its own slice of the batch.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P


def maybe_initialize_distributed(enabled: bool) -> None:
    if enabled:
        jax.distributed.initialize()


def make_mesh(devices=None) -> Mesh:
    """A 1-D mesh named "data" over ``devices`` (default: all devices of all hosts)."""
    return Mesh(np.array(jax.devices() if devices is None else devices), ("data",))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def batch_sharded(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P("data"))


def check_batch_size(global_batch: int, mesh: Mesh) -> None:
    n = mesh.devices.size
    if global_batch % n:
        raise ValueError(f"batch size {global_batch} is not divisible by the {n} devices")


def process_slice(global_batch: int) -> slice:
    """The rows of the global batch this host loads."""
    per = global_batch // jax.process_count()
    return slice(jax.process_index() * per, (jax.process_index() + 1) * per)


def to_global(batch: dict, mesh: Mesh) -> dict:
    """Host-local NumPy batch -> global jax.Arrays sharded along the batch axis."""
    sharding = batch_sharded(mesh)
    return {k: jax.make_array_from_process_local_data(sharding, np.asarray(v))
            for k, v in batch.items()}
