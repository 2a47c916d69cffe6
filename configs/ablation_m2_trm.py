"""Paper ablation m2 (see configs/ablations.py) on the NAVSIM paper config."""

from configs import ablations, resad_navsim


def get_config():
    return ablations.component(resad_navsim.get_config(), "m2_trm")
