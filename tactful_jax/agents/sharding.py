"""Data parallelism over devices (and hosts): the batch of scenes is split, everything else replicated.

JAX's SPMD partitioner does the rest: a jitted function whose scene-batched inputs are sharded on
their leading axis over a 1-D `("data",)` mesh runs each device's scenes locally, and reductions
over the batch (losses, gradients, normaliser statistics, minibatch gathers) become collectives.
The math is the single-device math, so results do not depend on the device count beyond
floating-point reassociation (tested with virtual CPU devices).

Across hosts, call `initialize_distributed()` first (`jax.distributed.initialize`, which reads
the cluster from the environment: SLURM, or JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES /
JAX_PROCESS_ID); `jax.devices()` then lists every host's devices and the same mesh spans them.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "data"


def data_mesh(devices=None) -> Mesh:
    """A 1-D mesh over `devices` (default: all devices of all hosts)."""
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("data_mesh needs at least one device")
    return Mesh(np.array(devices), (AXIS,))


def check_divisible(batch: int, mesh: Mesh, what: str = "num_envs") -> None:
    n = mesh.devices.size
    if batch % n:
        raise ValueError(f"{what} ({batch}) must be divisible by the number of devices ({n}) to shard scenes")


def batch_shardings(tree, batch: int, mesh: Mesh):
    """Shardings for `tree` (arrays or shape structs): leaves whose leading axis is `batch` are split
    over the mesh, every other leaf is replicated."""
    split, whole = NamedSharding(mesh, PartitionSpec(AXIS)), NamedSharding(mesh, PartitionSpec())
    return jax.tree.map(lambda x: split if (x.ndim >= 1 and x.shape[0] == batch) else whole, tree)


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def initialize_distributed(**kwargs) -> None:
    """Join a multi-host run (see the module docstring); a no-op for one process."""
    jax.distributed.initialize(**kwargs)
