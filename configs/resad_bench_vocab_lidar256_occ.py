"""The 256-px LiDAR recipe (`resad_bench_vocab_lidar256.py`) with the raw LiDAR occupancy at the ranker's
waypoints (`ranker.lidar_at_waypoints`): each pose of a candidate also gets the LiDAR histogram's
occupancy (pooled to 1 m cells; the max within 0 / +-1 / +-2 cells) along the segment that leads to it.

The ranker's NC head separates colliding from clean candidates at AUC 0.57-0.69 on val, and the tiny
encoder's agent head finds about a quarter of the vehicles near the ego within 2 m (TRAINING.md, "LiDAR
occupancy at the ranker's waypoints"): the obstacles are in the sensor, not in the detections. A
deviation from the paper, whose ranker reads the encoder's output only. The body is the same program as
`resad_bench_vocab_lidar256.py`'s (the option changes the ranker's inputs only).
"""

import dataclasses

from configs import resad_bench_vocab_lidar256


def get_config():
    c = resad_bench_vocab_lidar256.get_config()
    return dataclasses.replace(c, name="resad_bench_vocab_lidar256_occ",
                               ranker=dataclasses.replace(c.ranker, lidar_at_waypoints=True))
