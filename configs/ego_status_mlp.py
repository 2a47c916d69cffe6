"""NAVSIM's blind baseline: an MLP from the ego status (command, velocity, acceleration) to the 8
future poses; no camera, no LiDAR (resad_jax/model/ego_mlp.py). Trained like any config:

    python train.py --config configs/ego_status_mlp.py --workdir runs/ego_mlp [--data-root data/bench]

Data sizes, splits and evaluation follow the tiny config (the sensors are still loaded by the
pipeline but not used). NAVSIM's recipe: 4 layers of 512, L1 loss, Adam 1e-4; here the
project's trajectory + heading loss, AdamW 1e-3 with a cosine schedule (a CPU-sized run).
"""

import dataclasses

from configs import resad_tiny


def get_config():
    c = resad_tiny.get_config()
    return dataclasses.replace(
        c, name="ego_status_mlp",
        model=dataclasses.replace(c.model, trajectory_head="ego_mlp", d_model=512, residual_modelling=False),
        residual=dataclasses.replace(c.residual, use_prnorm=False, use_perturbation=False),
        ranker=dataclasses.replace(c.ranker, enabled=False),
        loss=dataclasses.replace(c.loss, agent_class_weight=0.0, agent_box_weight=0.0, bev_semantic_weight=0.0),
        training=dataclasses.replace(c.training, num_modes=1, max_steps=1000, ranker_steps=0, learning_rate=1e-3,
                                     weight_decay=0.0, checkpoint_every_steps=250, eval_every_steps=250),
        evaluation=dataclasses.replace(c.evaluation, k_infer=1, k_sweep=(1,), batch_size=16),
    )
