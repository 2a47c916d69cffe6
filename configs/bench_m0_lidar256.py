"""Ablation M0 (the DiffusionDrive-like base: diffusion on the raw trajectory, the decoder's score head
picks, no ranker, no TRM / PRNorm / IRP; `configs/bench_m0_base.py`) at Transfuser's LiDAR resolution,
256 x 256 (0.25 m pixels), the resolution of `configs/resad_bench_vocab_lidar256.py`: the M0 row that
ResAD at 256 px is compared with, so that the ablation does not credit the finer LiDAR map to the
method. Everything else is `bench_m0_base.py`'s.
"""

import dataclasses

from configs import bench_m0_base


def get_config():
    c = bench_m0_base.get_config()
    return dataclasses.replace(c, name="bench_m0_lidar256",
                               data=dataclasses.replace(c.data, lidar_resolution=256))
