"""The 256-px ResAD recipe (`resad_bench_vocab_lidar256.py`, trained the same way) whose pick also ranks
the ranker's 64-trajectory vocabulary at inference (`evaluation.vocabulary`): the plan is the
best-selected of the body's K_infer candidates and the 64 k-means trajectories of the train split's
expert futures the ranker was trained on beside them. A deviation from the paper (its ranker picks among
the K candidates alone; Hydra-MDP and GTRS pick from a scored vocabulary), chosen on the dev split and
val (TRAINING.md, "The vocabulary at inference"). A workdir of the base recipe evaluates the same way
with `evaluate.py --checkpoint W --set evaluation.vocabulary=true`.
"""

import dataclasses

from configs import resad_bench_vocab_lidar256


def get_config():
    c = resad_bench_vocab_lidar256.get_config()
    return dataclasses.replace(c, name="resad_bench_vocab_lidar256_vpick",
                               evaluation=dataclasses.replace(c.evaluation, vocabulary=True))
