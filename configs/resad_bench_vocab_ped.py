"""The ranker-vocabulary recipe (`resad_bench_vocab.py`) with pedestrians among the agent targets
(`data.agent_classes = ("vehicle", "pedestrian")`): the encoder's agent head learns to detect the
pedestrians too, so the ranker's agent queries and its nearest-agent distance per waypoint see the
crossing pedestrian that the vehicle-only Transfuser targets leave out (M4 lost to M0 only at
crossings; the agent head barely detects them: TRAINING.md, "Pedestrians among the agents; an
ensemble of rankers; the vocabulary on the longer body"). Everything else is
`resad_bench_vocab.py`'s.
"""

import dataclasses

from configs import resad_bench_vocab


def get_config():
    c = resad_bench_vocab.get_config()
    return dataclasses.replace(c, name="resad_bench_vocab_ped",
                               data=dataclasses.replace(c.data, agent_classes=("vehicle", "pedestrian")))
