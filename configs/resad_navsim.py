"""ResAD on NAVSIM with the paper's settings (ResNet-34, 256x1024 camera, K_train 20, K_infer 200).

Validation (checkpoint selection) reads `trainval`, never `test` (navtest is the reported split).
The paper gives no validation protocol; NAVSIM ships no val filter. Point `data.val_scene_filter` at
a scene filter of trainval logs held out of `data.train_scene_filter` (navtrain), e.g. a few percent
of its logs; without one validation scores trainval scenes that training also sees (an optimistic
but test-free checkpoint pick).
"""


from resad_jax.config import Config, DataConfig, EvaluationConfig, TrainingConfig


def get_config() -> Config:
    return Config(
        name="resad_navsim",
        data=DataConfig(data_root="data/navsim", train_split="trainval", val_split="trainval",
                        test_split="test", batch_size=512, num_workers=8),
        training=TrainingConfig(num_modes=20, num_epochs=100, learning_rate=6e-4,
                                weight_decay=1e-4, warmup_epochs=3.0,
                                # Second stage: the ranker on the frozen model's own samples. The paper
                                # gives no length; ~20 epochs (GTRS's ranker recipe) at 167 steps/epoch.
                                ranker_steps=3340),
        evaluation=EvaluationConfig(k_infer=200, num_steps=2, version="v1"),
    )


if __name__ == "__main__":
    from resad_jax.config import format_tree

    print(format_tree(get_config()))
