"""Helper for test_training.py::test_two_processes_equal_single: one process of a 2-process CPU run.

Usage: python tests/multiprocess_check.py <process_id> <num_processes> <port>
Prints one JSON line with the step metrics (process 0 only).
"""

import json
import sys

import jax

pid, nproc, port = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
if nproc > 1:
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=f"localhost:{port}", num_processes=nproc, process_id=pid)
sys.path.insert(0, "tests")
from train_helpers import FakeData, FakeModel, tiny_config  # noqa: E402

from resad_jax import training as T  # noqa: E402
from resad_jax.training import state as S  # noqa: E402

config = tiny_config()
mesh = T.make_mesh(1)
model = FakeModel(config)
data = FakeData(config, num_batches=2)
for b in data.batches:
    b["agent_labels"][:] = False  # near-tie matchings (see test_sharded_equals_single_device_loss)
local_bs = T.local_batch_size(config, mesh)
it = data.train_iterator(local_bs, 0, jax.process_index(), jax.process_count())
prnorm, _ = T.fit_prnorm_stats(data.fit_batches(), config)
state, tx = S.create_train_state(config, prnorm, S.make_step_plan(config, 1), model)
shard = T.state_sharding(state, mesh)
state = jax.device_put(state, shard)
step = T.make_train_step(config, tx, mesh, shard, "diffusion", model)
out = []
for i in range(2):
    state, m = step(state, T.shard_batch(next(it), mesh))
    out.append(T.check_finite(i, m))
if jax.process_index() == 0:
    print(json.dumps({"processes": jax.process_count(), "devices": jax.device_count(), "local_bs": local_bs,
                      "metrics": out}))
