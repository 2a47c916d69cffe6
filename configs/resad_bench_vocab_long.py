"""The ranker-vocabulary recipe (`resad_bench_vocab.py`) with twice the diffusion steps (3000 of batch
8, 28 epochs of the 850 train scenes; the 2000 cached ranker steps unchanged).

At 3000 steps the body's mean candidate was 0.03 better on val than at 1500 (P_m 0.877 against 0.845,
seed 0), but the ranker then picked below the mean: the cached candidates of the memorised train scenes
almost never fail, so the ranker had nothing to learn from (TRAINING.md, "Twice the diffusion steps").
The vocabulary's k-means trajectories fail on train scenes however well the body fits them, which is
what this recipe tests; on seed 0 the body overfits instead (TRAINING.md, "Pedestrians among the
agents; an ensemble of rankers; the vocabulary on the longer body"). Everything else is
`resad_bench_vocab.py`'s.
"""

import dataclasses

from configs import resad_bench_vocab


def get_config():
    c = resad_bench_vocab.get_config()
    return dataclasses.replace(c, name="resad_bench_vocab_long",
                               training=dataclasses.replace(c.training, max_steps=3000))
