"""Data-parallel sharding on a 1-D device mesh, with optional FSDP-style parameter sharding.

Everything here is plain `jax.sharding` plus `jax.jit`: a mesh with one axis, `DATA_AXIS`, over
all visible devices (all hosts). Batches are split along their leading axis over that mesh axis;
parameters are replicated, or, with `fsdp=True`, large arrays are split along one of their axes
over the same mesh axis so that each device holds a slice (XLA inserts the gathers).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

PyTree = Any

DATA_AXIS = "data"
# Arrays smaller than this many elements stay replicated under FSDP: splitting biases and
# norms saves no memory worth the extra collectives.
DEFAULT_MIN_FSDP_SIZE = 2**18


def initialize_distributed(
    coordinator_address: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
) -> bool:
    """Join a multi-host job through `jax.distributed`; a no-op for a single process.

    Arguments default to the environment variables JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES
    and JAX_PROCESS_ID. Must be called before any other JAX call on every host. Returns True
    when this process is (now) part of a multi-process job, False when it runs alone.
    """
    if coordinator_address is None:
        coordinator_address = os.environ.get("JAX_COORDINATOR_ADDRESS")
    if num_processes is None:
        num_processes = int(os.environ.get("JAX_NUM_PROCESSES", "1"))
    if process_id is None and "JAX_PROCESS_ID" in os.environ:
        process_id = int(os.environ["JAX_PROCESS_ID"])
    if num_processes <= 1:
        return False
    if coordinator_address is None:
        raise ValueError(
            f"num_processes={num_processes} needs a coordinator address "
            "(argument or JAX_COORDINATOR_ADDRESS)"
        )
    if not jax.distributed.is_initialized():
        jax.distributed.initialize(
            coordinator_address=coordinator_address,
            num_processes=num_processes,
            process_id=process_id,
        )
    return True


def make_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh with axis `DATA_AXIS` over `devices` (default: every device of every host)."""
    devices = jax.devices() if devices is None else list(devices)
    if not devices:
        raise ValueError("make_mesh needs at least one device")
    return Mesh(np.asarray(devices), (DATA_AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
    """The sharding that keeps a full copy of an array on every device of `mesh`."""
    return NamedSharding(mesh, PartitionSpec())


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """The sharding that splits an array's leading (batch) axis over `DATA_AXIS`."""
    return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def _leaf_sharding(leaf, mesh: Mesh, fsdp: bool, min_fsdp_size: int) -> NamedSharding:
    shape = tuple(np.shape(leaf))
    n = mesh.shape[DATA_AXIS]
    if not fsdp or n == 1 or int(np.prod(shape, dtype=np.int64)) < min_fsdp_size:
        return replicated(mesh)
    # Split the largest axis that the device count divides; replicate when none does.
    candidates = [axis for axis, size in enumerate(shape) if size % n == 0]
    if not candidates:
        return replicated(mesh)
    axis = max(candidates, key=lambda a: shape[a])
    spec = [None] * len(shape)
    spec[axis] = DATA_AXIS
    return NamedSharding(mesh, PartitionSpec(*spec))


def param_shardings(
    tree: PyTree, mesh: Mesh, *, fsdp: bool = False, min_fsdp_size: int = DEFAULT_MIN_FSDP_SIZE
) -> PyTree:
    """A pytree of `NamedSharding`s matching `tree` (arrays or `jax.ShapeDtypeStruct`s).

    With `fsdp=False` every leaf is replicated. With `fsdp=True` each leaf of at least
    `min_fsdp_size` elements is split over `DATA_AXIS` along its largest axis divisible by the
    device count; other leaves are replicated. Applies to any state pytree (params, optimiser
    moments, EMA), since the rule depends only on each leaf's shape.
    """
    return jax.tree.map(lambda leaf: _leaf_sharding(leaf, mesh, fsdp, min_fsdp_size), tree)


def replicate(tree: PyTree, mesh: Mesh) -> PyTree:
    """Put a full copy of every leaf of `tree` on every device of `mesh`."""
    return jax.device_put(tree, replicated(mesh))


def shard_batch(batch: Mapping[str, np.ndarray], mesh: Mesh) -> dict[str, jax.Array]:
    """Split a host batch along its leading axis over the mesh.

    `batch` maps names to arrays that all share the leading dimension: this process's share of
    the global batch (the whole batch on one host). The global batch size must be a multiple of
    the mesh's device count.
    """
    if not batch:
        raise ValueError("shard_batch got an empty batch")
    sizes = {name: (np.shape(x)[0] if np.ndim(x) else None) for name, x in batch.items()}
    if None in sizes.values() or len(set(sizes.values())) != 1:
        raise ValueError(
            f"every batch array needs the same leading (batch) dimension; got {sizes}"
        )
    local_size = next(iter(sizes.values()))
    global_size = local_size * jax.process_count()
    n = mesh.size
    if global_size % n != 0:
        raise ValueError(
            f"batch size {global_size} is not divisible by the {n} devices of the data mesh; "
            f"choose a batch size that is a multiple of {n}"
        )
    sharding = batch_sharding(mesh)
    return {
        name: jax.make_array_from_process_local_data(sharding, np.asarray(x))
        for name, x in batch.items()
    }
