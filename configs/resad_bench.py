"""The CPU benchmark recipe: ResAD (M4) at the tiny config's size on the benchmark preset
(`python -m resad_jax.data.synthetic --preset benchmark --out data/bench`: 850 train / 170 val / 1020
test scenes).

Same model and ranker as `resad_tiny.py`; the stage lengths keep the tiny recipe's epochs on a 2.5x
larger train split (1500 diffusion steps of batch 8 = 14 epochs of 850 scenes; 2000 cached ranker
steps). The leaderboard rows of this recipe and its ablations (`bench_m0_base.py`, ...) are in the
README's "Benchmark" section.
"""

import dataclasses

from configs import resad_tiny


def get_config():
    c = resad_tiny.get_config()
    return dataclasses.replace(
        c, name="resad_bench",
        data=dataclasses.replace(c.data, data_root="data/bench"),
        training=dataclasses.replace(c.training, max_steps=1500, checkpoint_every_steps=500),
        evaluation=dataclasses.replace(c.evaluation, k_sweep=(1, 2, 4, 8, 16, 32, 64)),
    )
