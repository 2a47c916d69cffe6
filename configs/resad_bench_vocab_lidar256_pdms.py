"""The 256-px recipe (`resad_bench_vocab_lidar256.py`) with the ranker's imitation head trained on the
listwise PDMS target and picking at weight 1: softmax over each cached row's candidates of PDMS_i / 0.03
(`ranker.imitation_target="pdms"`) instead of the paper's softmax(-||tau_i - tau_gt||^2), since the
paper's heads separate easy scenes from hard ones but hardly order the candidates of one scene (within a
val scene the selection's Spearman correlation with the candidates' PDMS was 0.00 on the seed-0 body;
TRAINING.md, "Within a scene the ranker picked at random"). A deviation from the paper's ranker loss;
the metric heads and their BCE are the paper's. Everything else, the body included (bit for bit per
seed), is `resad_bench_vocab_lidar256.py`'s.
"""

import dataclasses

from configs import resad_bench_vocab_lidar256


def get_config():
    c = resad_bench_vocab_lidar256.get_config()
    return dataclasses.replace(
        c, name="resad_bench_vocab_lidar256_pdms",
        ranker=dataclasses.replace(c.ranker, imitation_target="pdms", imitation_temperature=0.03,
                                   weight_imitation=1.0))
