"""Transfuser (MLP head, one trajectory; `bench_transfuser.py` at the 256-px LiDAR) with the 256-px ResAD
recipe's ranker trained beside its 64-trajectory vocabulary, and the pick among the trajectory and the
64 (`evaluation.vocabulary`): Hydra-MDP's design (a Transfuser backbone scoring a fixed vocabulary with
PDM sub-score heads) on the benchmark's budget. The baseline of the vocabulary pick: what the ranker over
the vocabulary scores without ResAD's diffusion body (TRAINING.md, "The vocabulary at inference").
The ranker, its stage (2000 cached steps, 4 draws per train scene) and its vocabulary are
`resad_bench_vocab_lidar256.py`'s; the body is Transfuser's, as `bench_transfuser.py` trains it.
"""

import dataclasses

from configs import bench_transfuser, resad_bench_vocab_lidar256


def get_config():
    tf = bench_transfuser.get_config()
    m4 = resad_bench_vocab_lidar256.get_config()
    t = m4.training
    return dataclasses.replace(
        tf, name="resad_bench_transfuser_vocab_ranker", data=dataclasses.replace(tf.data, lidar_resolution=256),
        ranker=m4.ranker,
        training=dataclasses.replace(tf.training, ranker_steps=t.ranker_steps, ranker_source=t.ranker_source,
                                     ranker_draws=t.ranker_draws),
        evaluation=dataclasses.replace(tf.evaluation, vocabulary=True))
