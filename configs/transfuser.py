"""Plug-and-play table: transfuser (see configs/ablations.py) on the NAVSIM paper config."""

from configs import ablations, resad_navsim


def get_config():
    return ablations.transfuser(resad_navsim.get_config(), "transfuser")
