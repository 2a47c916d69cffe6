"""Plug-and-play row `transfuser_trm_prnorm` (configs/ablations.py) on the CPU benchmark recipe (configs/resad_bench.py),
with the recipe's learning rate and warm-up (`ablations.transfuser_on_recipe`)."""

from configs import ablations, resad_bench


def get_config():
    return ablations.transfuser_on_recipe(resad_bench.get_config(), "transfuser_trm_prnorm")
