"""Run by tests/test_train.py in a subprocess with 8 fake CPU devices (XLA_FLAGS must be set
before JAX starts): one training step on a 1-device mesh and on an 8-device mesh."""

import json
import sys

import jax
import numpy as np

sys.path.insert(0, sys.argv[2])
from conftest import tiny_config  # noqa: E402

from cf2loc_jax.core import runtime, sharding
from cf2loc_jax.models import experiment
from cf2loc_jax.training import train  # noqa: E402
from cf2loc_jax.data.pipeline import stage1_loader  # noqa: E402

runtime.enable_compilation_cache(sys.argv[3])
assert len(jax.devices()) == 8, jax.devices()
# Adam's first step moves every weight by about lr * sign(g): with eps = 1e-8, gradients of
# ~1e-9 (summed in another order on 8 devices) would flip whole steps. A larger eps keeps the
# update proportional to the gradient, so the comparison tests the sharded computation.
c = tiny_config(sys.argv[1], **{"data.batch_size": 8, "model.dropout": 0.1, "optim.eps": 1e-3})
model = experiment.build_model(c)
state, tx = train.create_state(model, c, jax.random.PRNGKey(0), 10)
ds = experiment.open_split(c, "train", progress=False)
with stage1_loader(ds, experiment.data_config(c), training=True) as loader:
    batch = next(loader)
state = jax.device_get(state)  # host copy: each step donates the device state it is given
out = {}
for n in (1, 8):
    mesh = sharding.make_mesh(n)
    step = train.jit_train_step(model, tx, c, train.lr_schedule(c.optim, 10, c.train.epochs), mesh, state)
    new, logs = step(sharding.put_replicated(state, mesh), sharding.put_batch(batch, mesh))
    out[n] = jax.device_get((new.params, new.batch_stats, logs))
    if n == 8:
        leaf = jax.tree.leaves(new.params)[0]
        assert len(leaf.sharding.device_set) == 8  # replicated over the whole mesh
diff = jax.tree.map(lambda a, b: float(np.max(np.abs(a - b))) if np.size(a) else 0.0, out[1], out[8])
print(json.dumps({"max_abs_diff": max(jax.tree.leaves(diff)), "loss": float(out[1][2]["loss"]),
                  "grad_norm": [float(out[n][2]["grad_norm"]) for n in (1, 8)]}))
