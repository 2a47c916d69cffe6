"""Every config file loads, and the ablations switch exactly the documented fields."""

from pathlib import Path

import pytest

from resad_jax import config as C

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def _flat(c):
    out = {}

    def walk(d, p):
        for k, v in d.items():
            walk(v, p + k + ".") if isinstance(v, dict) else out.__setitem__(p + k, v)

    walk(C.to_dict(c), "")
    return out


@pytest.mark.parametrize("path", sorted(p.name for p in CONFIGS.glob("*.py") if p.name not in ("__init__.py", "ablations.py")))
def test_config_loads_and_round_trips(path):
    c = C.load_config(CONFIGS / path)
    assert C.from_json(C.to_json(c)) == c


SWITCHES = ("model.residual_modelling", "residual.use_prnorm", "residual.use_perturbation", "ranker.enabled")


def test_ablation_ladder():
    paper = _flat(C.load_config(CONFIGS / "resad_navsim.py"))
    expected = {
        "ablation_m0_base.py": (False, False, False, False),
        "ablation_m1_ranker.py": (False, False, False, True),
        "ablation_m2_trm.py": (True, False, False, True),
        "ablation_m3_prnorm.py": (True, True, False, True),
        "ablation_m4_irp.py": (True, True, True, True),
    }
    for name, values in expected.items():
        f = _flat(C.load_config(CONFIGS / name))
        assert tuple(f[k] for k in SWITCHES) == values, name
        changed = {k for k in f if f[k] != paper[k]} - {"name"}
        assert changed <= set(SWITCHES), (name, changed)
    m4 = _flat(C.load_config(CONFIGS / "ablation_m4_irp.py"))
    assert {k for k in m4 if m4[k] != paper[k]} == {"name"}  # M4 is the full model


def test_plug_and_play_transfuser():
    for name, (trm, prn) in {"transfuser.py": (False, False), "transfuser_trm.py": (True, False),
                             "transfuser_trm_prnorm.py": (True, True)}.items():
        f = _flat(C.load_config(CONFIGS / name))
        assert f["model.trajectory_head"] == "mlp" and not f["ranker.enabled"] and not f["residual.use_perturbation"]
        assert (f["model.residual_modelling"], f["residual.use_prnorm"]) == (trm, prn)
        assert f["training.num_modes"] == 1 and f["evaluation.k_infer"] == 1


def test_benchmark_rows_differ_from_the_recipe_only_in_their_switches():
    """The leaderboard's rows on data/bench (configs/bench_*.py) are the benchmark recipe with the
    ablation switches flipped; the Transfuser rows also keep the recipe's step budget and learning rate."""
    recipe = _flat(C.load_config(CONFIGS / "resad_bench.py"))
    ladder = {"bench_m0_base.py": (False, False, False, False), "bench_m1_ranker.py": (False, False, False, True),
              "bench_m2_trm.py": (True, False, False, True), "bench_m3_prnorm.py": (True, True, False, True)}
    for name, values in ladder.items():
        f = _flat(C.load_config(CONFIGS / name))
        assert tuple(f[k] for k in SWITCHES) == values, name
        assert {k for k in f if f[k] != recipe[k]} - {"name"} <= set(SWITCHES), name
    for name, (trm, prn) in {"bench_transfuser.py": (False, False), "bench_transfuser_trm.py": (True, False),
                             "bench_transfuser_trm_prnorm.py": (True, True)}.items():
        f = _flat(C.load_config(CONFIGS / name))
        assert f["model.trajectory_head"] == "mlp" and f["training.num_modes"] == 1, name
        assert (f["model.residual_modelling"], f["residual.use_prnorm"]) == (trm, prn), name
        for k in ("data.data_root", "training.max_steps", "training.learning_rate", "training.warmup_epochs",
                  "data.batch_size", "model.d_model"):
            assert f[k] == recipe[k], (name, k)
    pdms = _flat(C.load_config(CONFIGS / "resad_bench_pdms.py"))  # the listwise-ranker recipe
    assert {k for k in pdms if pdms[k] != recipe[k]} == {"name", "ranker.imitation_target", "ranker.weight_imitation"}
    assert pdms["ranker.imitation_target"] == "pdms" and recipe["ranker.imitation_target"] == "expert"
    vocab = _flat(C.load_config(CONFIGS / "resad_bench_vocab.py"))  # the ranker-vocabulary recipe
    assert {k for k in vocab if vocab[k] != recipe[k]} == {"name", "ranker.vocabulary_size"}
    assert vocab["ranker.vocabulary_size"] == 64 and recipe["ranker.vocabulary_size"] == 0
    ped = _flat(C.load_config(CONFIGS / "resad_bench_vocab_ped.py"))  # + pedestrians among the agents
    assert {k for k in ped if ped[k] != vocab[k]} == {"name", "data.agent_classes"}
    assert tuple(ped["data.agent_classes"]) == ("vehicle", "pedestrian")
    assert tuple(vocab["data.agent_classes"]) == ("vehicle",)
    ens = _flat(C.load_config(CONFIGS / "resad_bench_vocab_ens.py"))  # + an ensemble of 4 rankers
    assert {k for k in ens if ens[k] != vocab[k]} == {"name", "ranker.ensemble"}
    assert ens["ranker.ensemble"] == 4 and vocab["ranker.ensemble"] == 1
    long = _flat(C.load_config(CONFIGS / "resad_bench_vocab_long.py"))  # twice the diffusion steps
    assert {k for k in long if long[k] != vocab[k]} == {"name", "training.max_steps"}
    assert long["training.max_steps"] == 2 * vocab["training.max_steps"] == 3000
    assert long["training.ranker_steps"] == vocab["training.ranker_steps"] == 2000
    lid = _flat(C.load_config(CONFIGS / "resad_bench_vocab_lidar256.py"))  # Transfuser's LiDAR resolution
    assert {k for k in lid if lid[k] != vocab[k]} == {"name", "data.lidar_resolution"}
    assert lid["data.lidar_resolution"] == 256 and vocab["data.lidar_resolution"] == 64
    occ = _flat(C.load_config(CONFIGS / "resad_bench_vocab_lidar256_occ.py"))  # + LiDAR at the ranker's waypoints
    assert {k for k in occ if occ[k] != lid[k]} == {"name", "ranker.lidar_at_waypoints"}
    assert occ["ranker.lidar_at_waypoints"] and not lid["ranker.lidar_at_waypoints"]
    pdms = _flat(C.load_config(CONFIGS / "resad_bench_vocab_lidar256_pdms.py"))  # + the listwise PDMS target
    assert {k for k in pdms if pdms[k] != lid[k]} == {"name", "ranker.imitation_target", "ranker.imitation_temperature",
                                                      "ranker.weight_imitation"}
    assert (pdms["ranker.imitation_target"], pdms["ranker.imitation_temperature"], pdms["ranker.weight_imitation"]) == \
        ("pdms", 0.03, 1.0)
    vpick = _flat(C.load_config(CONFIGS / "resad_bench_vocab_lidar256_vpick.py"))  # + the vocabulary at inference
    assert {k for k in vpick if vpick[k] != lid[k]} == {"name", "evaluation.vocabulary"}
    assert vpick["evaluation.vocabulary"] and not lid["evaluation.vocabulary"]
    tfv = _flat(C.load_config(CONFIGS / "bench_transfuser_vocab_ranker.py"))  # Transfuser + the vocabulary ranker
    tf = _flat(C.load_config(CONFIGS / "bench_transfuser.py"))
    assert {k for k in tfv if tfv[k] != tf[k]} == {"name", "data.lidar_resolution", "ranker.enabled", "ranker.vocabulary_size",
                                                   "training.ranker_steps", "evaluation.vocabulary"}
    assert all(tfv[k] == lid[k] for k in tfv if k.startswith("ranker.") or k in (
        "data.lidar_resolution", "training.ranker_steps", "training.ranker_source", "training.ranker_draws"))
    m0 = _flat(C.load_config(CONFIGS / "bench_m0_base.py"))
    m0_lid = _flat(C.load_config(CONFIGS / "bench_m0_lidar256.py"))  # M0 at the 256-px recipe's resolution
    assert {k for k in m0_lid if m0_lid[k] != m0[k]} == {"name", "data.lidar_resolution"}
    assert m0_lid["data.lidar_resolution"] == lid["data.lidar_resolution"] == 256
    mlp = _flat(C.load_config(CONFIGS / "bench_ego_status_mlp.py"))
    assert mlp["model.trajectory_head"] == "ego_mlp" and mlp["data.data_root"] == recipe["data.data_root"]
    assert mlp["training.max_steps"] == recipe["training.max_steps"] and mlp["data.val_split"] == "val"
