"""Plug-and-play row `transfuser` (see configs/ablations.py) on the CPU benchmark recipe (configs/resad_bench.py).

NAVSIM trains Transfuser with Adam 1e-4 for 100 epochs; the benchmark recipe's budget is 14 epochs (1500
steps of batch 8 on 850 scenes), so this row keeps the recipe's learning rate and warm-up (1e-3, half an
epoch) instead, like every other benchmark row: same steps, same data, same optimizer schedule.
"""

import dataclasses

from configs import ablations, resad_bench


def get_config():
    base = resad_bench.get_config()
    c = ablations.transfuser(base, "transfuser")
    return dataclasses.replace(c, training=dataclasses.replace(
        c.training, learning_rate=base.training.learning_rate, warmup_epochs=base.training.warmup_epochs))
