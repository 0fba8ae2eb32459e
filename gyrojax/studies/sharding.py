r"""A study's batch over every device of every process: one `Mesh` axis ("batch").

`batch_mesh` orders the devices by process, so each process owns a contiguous run of
the mesh's slots (`local_slots`). The runner (`gyrojax.studies.runner`) hands JAX only
the rows of its own slots (`from_local`, `jax.make_array_from_process_local_data`),
reads back only its own rows (`local_rows`): the compiled chunk has no collective, so
processes never wait on each other while they simulate. Unbatched leaves are
replicated (`PartitionSpec()`, `to_global`). `maybe_initialize_distributed` starts
`jax.distributed` when asked (`gyrojax.distributed.initialize`); `is_writer` is
process 0, which writes the study's files.
docs/design.md §14 has the layout and how to launch a study on several processes.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ..distributed import distributed_requested as distributed_requested
from ..distributed import initialize

BATCH = "batch"


def maybe_initialize_distributed(coordinator=None, num_processes=None, process_id=None) -> bool:
    """`gyrojax.distributed.initialize` (once): True when several processes cooperate."""
    return initialize(coordinator, num_processes, process_id)


def batch_mesh() -> Mesh:
    """A one-axis `Mesh` ("batch") over every device, ordered by (process, device id)."""
    devices = sorted(jax.devices(), key=lambda d: (d.process_index, d.id))
    return Mesh(np.asarray(devices), (BATCH,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec(BATCH))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def local_slots(mesh: Mesh) -> range:
    """The mesh slots (device positions) of this process: a contiguous range."""
    me = jax.process_index()
    mine = [i for i, d in enumerate(mesh.devices.flat) if d.process_index == me]
    return range(mine[0], mine[-1] + 1)


def from_local(rows: np.ndarray, sharding: NamedSharding, global_rows=None) -> jax.Array:
    """A global array from this process's rows (those of its slots; all when replicated)."""
    rows = np.asarray(rows)
    if sharding.spec == PartitionSpec():
        return to_global(rows, sharding)
    shape = (global_rows, *rows.shape[1:])
    return jax.make_array_from_process_local_data(sharding, rows, shape)


def local_rows(x: jax.Array) -> np.ndarray:
    """This process's rows of an array sharded on its first axis, in order."""
    shards = sorted(x.addressable_shards, key=lambda s: s.index[0].start or 0)
    return np.concatenate([np.asarray(s.data) for s in shards], axis=0)


def to_global(value: np.ndarray, sharding: NamedSharding) -> jax.Array:
    """A global array from a host array every process holds in full (its shards only)."""
    value = np.asarray(value)
    return jax.make_array_from_callback(value.shape, sharding, lambda index: value[index])


def is_writer() -> bool:
    """Only process 0 writes the study's files."""
    return jax.process_index() == 0
