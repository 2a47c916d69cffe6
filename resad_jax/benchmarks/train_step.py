"""Train-step benchmark: step time and samples/s (compile excluded) + the input pipeline's samples/s.

    python -m resad_jax.benchmarks.train_step [--configs tiny,paper] [--steps 5] [--paper-batch 2]
        [--data-root data/synthetic] [--pipeline-batches 10]

For each config: one jitted train step (diffusion stage; with --ranker also the ranker stage) on a
random batch of the config's shapes, timed over --steps calls after one warm-up (compile) call, on
the default device. The input pipeline (grain, data.num_workers workers, features built from the
NAVSIM-format files under --data-root) is timed in the same run over --pipeline-batches batches of
the same batch size, so the two rates can be compared: the pipeline keeps up when its samples/s
exceed the step's. Prints a table.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import jax
import numpy as np


def _batch(config, batch_size, seed=0):
    from resad_jax.model.resad import example_features

    d = config.data
    rng = np.random.default_rng(seed)
    f = example_features(config, batch_size, seed)
    t = np.arange(1, config.model.num_poses + 1, dtype=np.float32) * 0.5
    v = f["ego_status"][:, 4:5]
    traj = np.stack([v * t, np.zeros_like(v * t), np.zeros_like(v * t)], -1).astype(np.float32)
    return dict(f, trajectory=traj,
                agent_states=rng.normal(size=(batch_size, d.num_agents, 5)).astype(np.float32),
                agent_labels=rng.random((batch_size, d.num_agents)) < 0.2,
                bev_semantic=rng.integers(0, d.bev_num_classes, (batch_size, d.bev_height, d.bev_width)).astype(np.int32))


def time_train_step(config, batch_size: int, steps: int):
    from resad_jax import training as T
    from resad_jax.model.resad import default_prnorm

    config = dataclasses.replace(config, data=dataclasses.replace(config.data, batch_size=batch_size),
                                 ranker=dataclasses.replace(config.ranker, enabled=False))
    model = T.default_model(config)
    mesh = T.make_mesh(1, jax.devices()[:1])
    plan = T.make_step_plan(dataclasses.replace(config, training=dataclasses.replace(config.training, max_steps=1000)), 1)
    t0 = time.perf_counter()
    state, tx = T.create_train_state(config, default_prnorm(config), plan, model)
    t_init = time.perf_counter() - t0
    shard = T.state_sharding(state, mesh)
    state = jax.device_put(state, shard)
    step = T.make_train_step(config, tx, mesh, shard, "diffusion", model)
    batch = T.shard_batch(_batch(config, batch_size), mesh)
    t0 = time.perf_counter()
    state, m = step(state, batch)
    jax.block_until_ready(m)
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(steps):
        state, m = step(state, batch)
    jax.block_until_ready(m)
    dt = (time.perf_counter() - t0) / steps
    n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(state.params))
    return {"step_s": dt, "samples_per_s": batch_size / dt, "compile_s": t_compile, "init_s": t_init,
            "params_m": n_params / 1e6}


def time_pipeline(config, batch_size: int, batches: int):
    from resad_jax.data.source import NavsimSource

    config = dataclasses.replace(config, data=dataclasses.replace(config.data, batch_size=batch_size),
                                 ranker=dataclasses.replace(config.ranker, enabled=False))
    src = NavsimSource(config)
    it = src.train_iterator(batch_size, 0, 0, 1)
    next(it)  # worker start-up excluded
    t0 = time.perf_counter()
    for _ in range(batches):
        next(it)
    dt = time.perf_counter() - t0
    return {"samples_per_s": batches * batch_size / dt, "workers": config.data.num_workers}


def main(argv=None):
    from resad_jax import config as C

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--configs", default="tiny,paper")
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--tiny-batch", type=int, default=8)
    p.add_argument("--paper-batch", type=int, default=2, help="per-step batch for the paper config (CPU: small)")
    p.add_argument("--data-root", default="data/synthetic")
    p.add_argument("--pipeline-batches", type=int, default=10)
    p.add_argument("--train-split", default="train", help="split of --data-root the pipeline reads")
    p.add_argument("--num-workers", type=int, default=None, help="pipeline workers (default data.num_workers)")
    args = p.parse_args(argv)
    root = Path(__file__).resolve().parents[2] / "configs"
    files = {"tiny": root / "resad_tiny.py", "paper": root / "resad_navsim.py"}
    dev = jax.devices()[0]
    print(f"device: {dev.platform} ({dev.device_kind}), {jax.device_count()} device(s); compile excluded; "
          f"diffusion stage, K_train from the config")
    print(f"{'config':8s} {'batch':>5s} {'params':>8s} {'step ms':>9s} {'samples/s':>10s} {'compile s':>10s} "
          f"{'pipeline samples/s':>19s}")
    for name in [c.strip() for c in args.configs.split(",") if c.strip()]:
        sets = [f"data.data_root={args.data_root}", f"data.train_split={args.train_split}"]
        if args.num_workers is not None:
            sets.append(f"data.num_workers={args.num_workers}")
        config = C.load_config(files[name], sets)
        bs = args.tiny_batch if name == "tiny" else args.paper_batch
        r = time_train_step(config, bs, args.steps)
        try:
            pl = time_pipeline(config, bs, args.pipeline_batches)
            pipe = f"{pl['samples_per_s']:12.1f} ({pl['workers']}w)"
        except (FileNotFoundError, ValueError) as err:
            pipe = f"n/a ({type(err).__name__})"
        print(f"{name:8s} {bs:5d} {r['params_m']:7.2f}M {r['step_s'] * 1e3:9.1f} {r['samples_per_s']:10.2f} "
              f"{r['compile_s']:10.1f} {pipe:>19s}")


if __name__ == "__main__":
    main()
