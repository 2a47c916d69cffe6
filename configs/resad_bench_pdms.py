"""The CPU benchmark recipe (`resad_bench.py`) with the ranker's imitation head trained on the listwise
PDMS target: softmax_K(PDMS_i / 0.1) of the K cached candidates of a scene instead of the paper's
softmax_K(-||tau_i - tau_gt||^2), and picked by it at weight 1 (next to the metric heads), since it
is what ranks one scene's candidates against each other (TRAINING.md, "A listwise PDMS target").
Everything else, the body included, is `resad_bench.py`'s.
"""

import dataclasses

from configs import resad_bench


def get_config():
    c = resad_bench.get_config()
    return dataclasses.replace(
        c, name="resad_bench_pdms",
        ranker=dataclasses.replace(c.ranker, imitation_target="pdms", imitation_temperature=0.1,
                                   weight_imitation=1.0),
    )
