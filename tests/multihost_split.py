"""Run by tests/test_multihost.py as each of two localhost processes (gloo CPU collectives):
``python tests/multihost_split.py PORT PROCESS_ID``. Splits query lists of several lengths with
:func:`cf2loc_jax.core.distributed.split_queries` and checks that every process gets the rows one
process computes on all queries, bitwise, for several dtypes and shapes; also takes a local
copy of a replicated global array. Prints one JSON line."""

import json
import sys
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this tree's package, not an installed one
from cf2loc_jax.core import distributed, sharding  # noqa: E402

PROCESSES = 2
BATCH = 4  # global: 2 rows on each process's one device
LENGTHS = (1, 2, 7)  # one process idle (it runs a dummy query), an even split, an uneven one


def per_query(queries: np.ndarray, mesh, batch_size: int) -> dict:
    """Rows that depend on the query id only (as a localizer's must), in several dtypes."""
    q = np.asarray(queries, np.int64)
    rng = [np.random.default_rng(int(i)) for i in q]
    return {"id": q.astype(np.int32), "pose": np.stack([r.normal(size=3) for r in rng]).astype(np.float32),
            "wide": np.stack([r.normal(size=(2, 4)) for r in rng]),  # float64: must come back exactly
            "valid": (q[:, None] % np.arange(1, 4)) == 0, "optional": None,
            "devices": np.full(len(q), mesh.shape[sharding.DATA_AXIS]), "batch": np.full(len(q), batch_size)}


port, pid = int(sys.argv[1]), int(sys.argv[2])
jax.config.update("jax_cpu_collectives_implementation", distributed.CPU_COLLECTIVES)
jax.distributed.initialize(f"localhost:{port}", PROCESSES, pid)
mesh = sharding.make_mesh()
out = {"process": jax.process_index(), "global_devices": len(jax.devices())}
for n in LENGTHS:
    queries = np.arange(100, 100 + n)[::-1]  # not positions: the merge must keep the given order
    got = distributed.split_queries(per_query, queries, mesh, BATCH)
    want = per_query(queries, distributed.local_mesh(mesh), BATCH // PROCESSES)  # the same rows per device
    same = all(a.dtype == b.dtype and np.array_equal(a, b) for a, b in
               zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True))
    out[f"equal_{n}"] = same and got["optional"] is None
global_array = sharding.put_replicated(np.arange(6.0), mesh)
local = distributed.local_copy({"x": global_array})["x"]
out["local_copy"] = bool(local.is_fully_addressable and np.array_equal(np.asarray(local), np.arange(6.0)))
print(json.dumps(out))
