"""Multi-process (multi-host) runs on JAX's own distributed runtime.

``--multihost`` calls ``jax.distributed.initialize`` before anything else touches JAX. With no
further flag JAX finds the cluster itself (SLURM: ``srun``; Open MPI: ``mpirun``; the others JAX
detects); ``--coordinator HOST:PORT --num-processes N --process-id I`` name it explicitly (any
launcher, or several processes on one machine). After that ``jax.devices()`` lists every
process's devices, so :func:`cf2loc_jax.core.sharding.make_mesh` spans them all; each process feeds
its own rows of every global batch; only the primary process (index 0) writes files that are not
checkpoints (config, metrics, pictures). CPU processes talk through gloo collectives.

Evaluation (validation inside training, ``evaluate --multihost``) is embarrassingly parallel:
:func:`split_queries` gives each process a contiguous block of the query list
(:func:`query_share`, grain's even split), runs it on the process's own devices (no collective
per batch, so shares of different sizes cannot deadlock) and merges the per-query results in
the global order (one all-gather of their bytes: lossless for every dtype), so every process
holds what one process computes on all queries. The batch size stays a global one: each device
gets the rows it gets in a one-process run over the whole mesh (:func:`local_batch_size`). The per-query keys come from the query's
dataset index (:func:`cf2loc_jax.localization.inference.query_keys`), never from its position in a batch.
"""

from __future__ import annotations

import argparse
import functools
import re
from typing import Any, Callable, TypeVar

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh

from cf2loc_jax.core.errors import InputError

T = TypeVar("T")
CPU_COLLECTIVES = "gloo"
_ADDRESS = re.compile(r"^\[?[A-Za-z0-9_.:-]+\]?:\d{1,5}$")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The multi-host flags (shared by the CLIs that can run over several processes)."""
    g = parser.add_argument_group("multi-host")
    g.add_argument("--multihost", action="store_true",
                   help="join a multi-process run (cluster detected by JAX: SLURM, Open MPI, ...)")
    g.add_argument("--coordinator", default=None, help="HOST:PORT of process 0 (implies --multihost)")
    g.add_argument("--num-processes", type=int, default=None, help="number of processes (with --coordinator)")
    g.add_argument("--process-id", type=int, default=None, help="this process's index (with --coordinator)")


def requested(args: argparse.Namespace) -> bool:
    return bool(args.multihost or args.coordinator or args.num_processes is not None or args.process_id is not None)


def check_arguments(args: argparse.Namespace) -> None:
    """Refuse inconsistent multi-host flags with one line."""
    explicit = (args.coordinator, args.num_processes, args.process_id)
    if any(v is not None for v in explicit) and any(v is None for v in explicit):
        raise InputError("--coordinator, --num-processes and --process-id go together (or none: cluster detection)")
    if args.coordinator is None:
        return
    if not _ADDRESS.match(args.coordinator):
        raise InputError(f"--coordinator must be HOST:PORT, got {args.coordinator!r}")
    if args.num_processes < 1:
        raise InputError(f"--num-processes must be at least 1, got {args.num_processes}")
    if not 0 <= args.process_id < args.num_processes:
        raise InputError(f"--process-id must be in [0, {args.num_processes}), got {args.process_id}")


def initialize(args: argparse.Namespace) -> bool:
    """``jax.distributed.initialize`` as the flags ask (before any JAX computation); returns
    whether it ran. A cluster that cannot be found or joined is one line, not a traceback."""
    if not requested(args):
        return False
    check_arguments(args)
    if "jax_cpu_collectives_implementation" in jax.config.values:
        jax.config.update("jax_cpu_collectives_implementation", CPU_COLLECTIVES)
    try:
        jax.distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    except (ValueError, RuntimeError) as e:  # no cluster detected / coordinator unreachable
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InputError(f"cannot start the multi-host runtime: {first}")
    return True


def is_primary() -> bool:
    """Whether this process writes the run's non-checkpoint files (process 0)."""
    return jax.process_index() == 0


# --------------------------------------------------------------------------- split evaluation


def query_share(num_queries: int, index: int, count: int) -> slice:
    """The queries process ``index`` of ``count`` evaluates: a contiguous block, the first
    ``num_queries % count`` blocks one longer (grain's ``even_split`` without dropping)."""
    if not 0 <= index < count:
        raise ValueError(f"process {index} of {count}")
    base, extra = divmod(num_queries, count)
    start = base * index + min(index, extra)
    return slice(start, start + base + (index < extra))


@functools.lru_cache(maxsize=8)
def local_mesh(mesh: Mesh) -> Mesh:
    """The part of ``mesh`` on this process's devices (``mesh`` itself in a one-process run)."""
    if jax.process_count() == 1:
        return mesh
    mine = [d for d in mesh.devices.flat if d.process_index == jax.process_index()]
    return Mesh(np.asarray(mine), mesh.axis_names, axis_types=mesh.axis_types)


def local_copy(tree: Any) -> Any:
    """This process's copy of replicated arrays (a training state that spans every process), for
    computations on :func:`local_mesh`; arrays already on this process's devices pass through."""

    def one(x):
        if not isinstance(x, jax.Array) or x.is_fully_addressable:
            return x
        if not x.is_fully_replicated:
            raise ValueError(f"an array sharded as {x.sharding} has no full copy on this process")
        return x.addressable_data(0)

    return jax.tree.map(one, tree)


def _row_bytes(leaves: list[np.ndarray], rows: int) -> np.ndarray:
    """``[rows, bytes]``: each leaf's rows as raw bytes, side by side."""
    return np.concatenate([np.ascontiguousarray(x).reshape(rows, -1).view(np.uint8) for x in leaves], axis=1)


def _from_row_bytes(data: np.ndarray, like: list[np.ndarray]) -> list[np.ndarray]:
    out, offset = [], 0
    for x in like:
        width = x[:1].nbytes
        out.append(np.ascontiguousarray(data[:, offset:offset + width]).view(x.dtype).reshape(-1, *x.shape[1:]))
        offset += width
    return out


def gather_rows(tree: T, rows: int, counts: list[int]) -> T:
    """Concatenate, in process order, the first ``counts[p]`` rows of process ``p``'s ``tree``
    (numpy arrays, ``rows`` rows each, the same shapes past the first axis and dtypes on every
    process); every process gets the result. Collective: every process must call it."""
    leaves, treedef = jax.tree.flatten(tree)
    leaves = [np.asarray(x) for x in leaves]
    bad = [x.shape for x in leaves if x.ndim == 0 or len(x) != rows]
    if bad:
        raise ValueError(f"per-query results must have {rows} rows, got shapes {bad[:3]}")
    width = max(counts)
    data = _row_bytes(leaves, rows)[:width]
    data = np.concatenate([data, np.zeros((width - len(data), data.shape[1]), np.uint8)])
    everyone = np.asarray(multihost_utils.process_allgather(data))  # [processes, width, bytes]
    merged = np.concatenate([everyone[p, :n] for p, n in enumerate(counts)])
    return jax.tree.unflatten(treedef, _from_row_bytes(merged, leaves))


def local_batch_size(batch_size: int, mesh: Mesh) -> int:
    """This process's part of a global batch of ``batch_size`` rows over ``mesh`` (rounded up to
    whole rows per device): every device gets the rows it gets in one program over the mesh."""
    per_device = -(-batch_size // mesh.devices.size)
    return per_device * local_mesh(mesh).devices.size


def split_queries(run: Callable[[np.ndarray, Mesh, int], T], queries: np.ndarray, mesh: Mesh, batch_size: int) -> T:
    """``run(queries, mesh, batch_size)`` (per-query results: a pytree of numpy arrays with one
    row per query, in order), computed as each process running ``run(its share, its local mesh,
    its part of the batch)`` and the results merged: every process returns the rows of all
    ``queries`` in their order. A process with an empty share (fewer queries than processes)
    runs the first query and drops it, so that every process contributes the same shapes."""
    queries = np.asarray(queries)
    count = jax.process_count()
    if count == 1:
        return run(queries, mesh, batch_size)
    counts = [len(queries[query_share(len(queries), p, count)]) for p in range(count)]
    share = queries[query_share(len(queries), jax.process_index(), count)]
    result = run(share if len(share) else queries[:1], local_mesh(mesh), local_batch_size(batch_size, mesh))
    return gather_rows(result, max(len(share), 1), counts)
