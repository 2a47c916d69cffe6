"""Paper ablation m1 (see configs/ablations.py) on the CPU benchmark recipe (configs/resad_bench.py)."""

from configs import ablations, resad_bench


def get_config():
    return ablations.component(resad_bench.get_config(), "m1_ranker")
