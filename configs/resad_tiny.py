"""CPU-sized ResAD for the synthetic default dataset: tests, the README's main command, debugging.

Small images (64x256 camera, 64x64 LiDAR), ResNet-18 at quarter width, d_model 64.
"""

import dataclasses

from configs import resad_navsim


def get_config():
    c = resad_navsim.get_config()
    c = dataclasses.replace(
        c,
        name="resad_tiny",
        data=dataclasses.replace(
            c.data, data_root="data/synthetic", train_split="train", val_split="val", test_split="test",
            camera_height=64, camera_width=256, lidar_resolution=64, bev_height=32, bev_width=64,
            batch_size=8, num_workers=0, feature_cache=True,
        ),
        model=dataclasses.replace(
            c.model, d_model=64, num_heads=4,
            encoder=dataclasses.replace(
                c.model.encoder, image_backbone="resnet18", lidar_backbone="resnet18", width_multiplier=0.25,
                img_vert_anchors=2, img_horz_anchors=8, lidar_vert_anchors=2, lidar_horz_anchors=2,
                gpt_layers=1, bev_features_channels=16, bev_feature_size=16, tf_num_layers=1, tf_d_ffn=128,
            ),
            decoder=dataclasses.replace(c.model.decoder, d_ffn=128, pos_embed_dim=16),
        ),
        # The ranker sees the agent queries, the BEV feature map and, per waypoint, the BEV features and the
        # nearest predicted agent (ranker.context="perception"; TRAINING.md "What made the planner learn").
        # Selection weights tuned on val (TRAINING.md, "The ranker stage from a cache"): imitation almost
        # off (its head ranks the closest-to-GT candidate at AUC 0.57), safety metrics weighted up.
        ranker=dataclasses.replace(c.ranker, num_layers=1, d_ffn=128, context="perception",
                                   weight_imitation=0.01, weight_nc=3.0, weight_dac=3.0, weight_c=0.5),
        training=dataclasses.replace(
            c.training, num_modes=8, max_steps=600, learning_rate=1e-3, warmup_epochs=0.5,
            log_every_steps=10, checkpoint_every_steps=200, grad_clip_norm=1.0,
            # 600 diffusion steps: val P_m 0.496 after 200, 0.684 after 600 (TRAINING.md). The ranker stage
            # trains from a cache of scored candidates (4 draws of 8 per train scene; ~12 steps/s on the
            # shared 2-core CPU against ~1.3 online), 2000 steps (val pick 0.735 after 1000, 0.796 after
            # 2000 in the ranker lab). Validation at the end of each stage only (the ranker stage's
            # re-ranks cached val candidates); "best" comes from the final stage anyway.
            ranker_steps=2000, ranker_source="cached", ranker_draws=4, eval_every_steps=100000,
        ),
        evaluation=dataclasses.replace(c.evaluation, k_infer=8, k_sweep=(1, 2, 4, 8, 16), batch_size=4),
    )
    return c
