"""Device mesh and shardings for data-parallel training and inference.

One data axis over all devices (one device is the trivial mesh): batches are split along
their leading axis, parameters and optimizer state are replicated. Functions are jitted with
these as explicit ``in_shardings``/``out_shardings``, so the same code runs on 1 or N devices.
In a multi-process run (:mod:`cf2loc_jax.core.distributed`) the mesh spans every process's devices;
a process holds the rows :func:`process_rows` of each global batch and feeds only those
(:func:`put_local_batch`).
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

DATA_AXIS = "data"


def make_mesh(num_devices: int | None = None) -> Mesh:
    """A 1-d ``('data',)`` mesh over the first ``num_devices`` devices (default: all)."""
    devices = jax.devices()
    n = len(devices) if num_devices is None else int(num_devices)
    if not 1 <= n <= len(devices):
        raise ValueError(f"asked for {n} devices, {len(devices)} available")
    if n != len(devices) and jax.process_count() > 1:
        raise ValueError(f"a multi-process run uses all {len(devices)} devices, not {n}")
    # Auto axes: the compiler propagates shardings from in_/out_shardings (recent JAX makes
    # ``make_mesh`` axes Explicit by default, which would put shardings into every type).
    auto = (jax.sharding.AxisType.Auto,)
    if n == len(devices):
        return jax.make_mesh((n,), (DATA_AXIS,), axis_types=auto)
    return Mesh(np.asarray(devices[:n]), (DATA_AXIS,), axis_types=auto)


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def batch_sharded(mesh: Mesh) -> NamedSharding:
    """Leading axis split over the data axis."""
    return NamedSharding(mesh, P(DATA_AXIS))


def check_batch_size(batch_size: int, mesh: Mesh) -> None:
    n = mesh.shape[DATA_AXIS]
    if batch_size % n:
        raise ValueError(f"global batch size {batch_size} is not divisible by {n} devices")


def put_batch(batch: Any, mesh: Mesh) -> Any:
    """Host batch (numpy pytree, global batch on the leading axis) onto the mesh, split by rows."""
    sharding = batch_sharded(mesh)
    return jax.tree.map(lambda x: jax.device_put(np.asarray(x), sharding), batch)


def process_rows(mesh: Mesh, batch_size: int) -> tuple[int, int]:
    """``(shard, num_shards)``: this process holds rows ``[shard * b, (shard + 1) * b)`` of every
    global batch of ``batch_size`` rows, ``b = batch_size // num_shards`` (``(0, 1)`` in a
    single-process run)."""
    check_batch_size(batch_size, mesh)
    index = batch_sharded(mesh).addressable_devices_indices_map((batch_size,))
    rows = sorted({r for (sl,) in index.values() for r in range(*sl.indices(batch_size))})
    start, size = rows[0], len(rows)
    if rows != list(range(start, start + size)) or start % size or batch_size % size:
        raise ValueError(f"this process's devices hold rows {rows[:4]}... of {batch_size}, not one equal block")
    return start // size, batch_size // size


def put_local_batch(batch: Any, mesh: Mesh, batch_size: int) -> Any:
    """This process's rows (:func:`process_rows`) of a global batch of ``batch_size`` rows onto
    the mesh, as global arrays split by rows (``jax.make_array_from_process_local_data``)."""
    sharding = batch_sharded(mesh)
    return jax.tree.map(lambda x: jax.make_array_from_process_local_data(
        sharding, np.asarray(x), (batch_size, *np.shape(x)[1:])), batch)


def put_replicated(tree: Any, mesh: Mesh) -> Any:
    """Every leaf replicated over the mesh. In a multi-process run each process builds the global
    array from its own host copy (``jax.make_array_from_process_local_data``): a ``device_put`` of
    an array committed to one local device into a mesh spanning other processes' devices asks for
    a cross-host transfer, which XLA:CPU refuses."""
    sharding = replicated(mesh)
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)

    def put(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return x if x.sharding.is_equivalent_to(sharding, x.ndim) else jax.device_put(x, sharding)
        return jax.make_array_from_process_local_data(sharding, np.asarray(x))

    return jax.tree.map(put, tree)


def pad_rows(batch: dict, size: int) -> tuple[dict, int]:
    """Pad every array's leading axis to ``size`` by repeating the last row (a fixed shape, so
    the last partial batch does not recompile); returns ``(batch, number of real rows)``."""
    n = len(next(iter(batch.values())))
    if n > size:
        raise ValueError(f"batch of {n} rows is larger than {size}")
    if n == size:
        return batch, n
    return {k: np.concatenate([v, np.repeat(v[-1:], size - n, 0)]) for k, v in batch.items()}, n
