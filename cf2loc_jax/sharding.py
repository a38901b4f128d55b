"""Device mesh and shardings for data-parallel training and inference.

One data axis over all devices (one device is the trivial mesh): batches are split along
their leading axis, parameters and optimizer state are replicated. Functions are jitted with
these as explicit ``in_shardings``/``out_shardings``, so the same code runs on 1 or N devices.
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


def put_replicated(tree: Any, mesh: Mesh) -> Any:
    return jax.device_put(tree, replicated(mesh))


def pad_rows(batch: dict, size: int) -> tuple[dict, int]:
    """Pad every array's leading axis to ``size`` by repeating the last row (a fixed shape, so
    the last partial batch does not recompile); returns ``(batch, number of real rows)``."""
    n = len(next(iter(batch.values())))
    if n > size:
        raise ValueError(f"batch of {n} rows is larger than {size}")
    if n == size:
        return batch, n
    return {k: np.concatenate([v, np.repeat(v[-1:], size - n, 0)]) for k, v in batch.items()}, n
