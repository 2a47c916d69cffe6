"""NAVSIM's blind ego-status MLP (configs/ego_status_mlp.py) on the benchmark preset: same data root,
splits and step budget as the benchmark recipe (configs/resad_bench.py)."""

import dataclasses

from configs import ego_status_mlp, resad_bench


def get_config():
    base = resad_bench.get_config()
    c = ego_status_mlp.get_config()
    return dataclasses.replace(
        c, name="bench_ego_status_mlp", data=base.data,
        training=dataclasses.replace(c.training, max_steps=base.training.max_steps, checkpoint_every_steps=500,
                                     eval_every_steps=500))
