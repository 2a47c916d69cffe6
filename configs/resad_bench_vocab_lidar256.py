"""The ranker-vocabulary recipe (`resad_bench_vocab.py`) with Transfuser's own LiDAR resolution: a
256 x 256 BEV histogram (0.25 m pixels) instead of the tiny config's 64 x 64 (1 m).

The LiDAR backbone downsamples by 32, and everything the encoder passes on comes from its last map: at
64 px that map is 2 x 2, so the keyval tokens the agent queries, the ego query and the decoder attend
to are 4 cells of 32 m, and the BEV feature map is those 4 cells upsampled. The tiny body's agent head
then finds only 18 % of the vehicles near the ego within 2 m and almost no pedestrians (TRAINING.md,
"Pedestrians among the agents; an ensemble of rankers; the vocabulary on the longer body"). At 256 px
the last map is 8 x 8 (8 m cells, NAVSIM's Transfuser), 64 keyval tokens. Everything else is
`resad_bench_vocab.py`'s.
"""

import dataclasses

from configs import resad_bench_vocab


def get_config():
    c = resad_bench_vocab.get_config()
    return dataclasses.replace(c, name="resad_bench_vocab_lidar256",
                               data=dataclasses.replace(c.data, lidar_resolution=256))
