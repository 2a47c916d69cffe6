"""The ranker-vocabulary recipe (`resad_bench_vocab.py`) with an ensemble of 4 rankers
(`ranker.ensemble = 4`): four rankers with their own initialisation and dropout trained side by side on
the same cached rows, picking with the mean of their logits. One ranker's training noise spread the val
pick by 0.015-0.018 on one body, and an ensemble of four lab rankers gained +0.003 / +0.009 over their
mean; trained end to end on three seeds it gained +0.002 [-0.003, +0.006] on test (TRAINING.md,
"Pedestrians among the agents; an ensemble of rankers; the vocabulary on the longer body").
Everything else, the body included, is `resad_bench_vocab.py`'s.
"""

import dataclasses

from configs import resad_bench_vocab


def get_config():
    c = resad_bench_vocab.get_config()
    return dataclasses.replace(c, name="resad_bench_vocab_ens",
                               ranker=dataclasses.replace(c.ranker, ensemble=4))
