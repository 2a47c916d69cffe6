"""Typed configs: loading, dotted overrides, errors that name the key, JSON round trip."""

import dataclasses
import json
from pathlib import Path

import pytest

from resad_jax import config as C

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


@pytest.mark.parametrize("name", sorted(p.name for p in CONFIGS.glob("*.py") if "def get_config" in p.read_text()))
def test_every_config_loads_and_round_trips(name):
    cfg = C.load_config(CONFIGS / name)
    assert isinstance(cfg, C.Config)
    assert C.from_json(C.to_json(cfg)) == cfg
    assert "model:" in C.format_tree(cfg)
    assert len(C.config_hash(cfg)) == 12


def test_tiny_is_a_variant_of_the_paper_config():
    paper = C.load_config(CONFIGS / "resad_navsim.py")
    tiny = C.load_config(CONFIGS / "resad_tiny.py")
    assert paper.model.d_model == 256 and paper.evaluation.k_infer == 200 and paper.training.num_modes == 20
    assert tiny.model.d_model < paper.model.d_model
    assert tiny.diffusion == paper.diffusion  # inherited unchanged


def test_overrides_convert_types():
    cfg = C.load_config(CONFIGS / "resad_tiny.py", [
        "model.d_model=128", "training.learning_rate=3e-4", "residual.lateral_velocity=false",
        "residual.sigma_v=1.0,0.5", "evaluation.k_sweep=1,5,10", "diffusion.spacing=trailing",
        "model.encoder.width_multiplier=0.5", "data.data_root=/tmp/x"])
    assert cfg.model.d_model == 128 and isinstance(cfg.model.d_model, int)
    assert cfg.training.learning_rate == 3e-4
    assert cfg.residual.lateral_velocity is False
    assert cfg.residual.sigma_v == (1.0, 0.5)
    assert cfg.evaluation.k_sweep == (1, 5, 10)
    assert cfg.diffusion.spacing == "trailing"
    assert cfg.model.encoder.width_multiplier == 0.5
    assert cfg.data.data_root == "/tmp/x"
    assert C.from_json(C.to_json(cfg)) == cfg


@pytest.mark.parametrize("override,fragment", [
    ("model.dmodel=3", "model.dmodel"),
    ("nosection.x=1", "nosection"),
    ("model.d_model=abc", "model.d_model"),
    ("residual.lateral_velocity=maybe", "residual.lateral_velocity"),
    ("diffusion.spacing=middle", "diffusion.spacing"),
    ("residual.sigma_v=1,2,3", "residual.sigma_v"),
    ("model.encoder=3", "model.encoder"),
    ("model.d_model", "key=value"),
])
def test_bad_overrides_name_the_key(override, fragment):
    with pytest.raises(C.ConfigError) as e:
        C.load_config(CONFIGS / "resad_tiny.py", [override])
    assert fragment in str(e.value)


def test_unknown_key_lists_allowed():
    with pytest.raises(C.ConfigError) as e:
        C.override(C.Config(), "model.dmodel", "3")
    assert "d_model" in str(e.value) and "num_heads" in str(e.value)
    bad = json.loads(C.to_json(C.Config()))
    bad["training"]["learning_rat"] = 1.0
    with pytest.raises(C.ConfigError, match="training.learning_rat"):
        C.from_dict(bad)
    bad = json.loads(C.to_json(C.Config()))
    bad["model"]["d_model"] = "wide"
    with pytest.raises(C.ConfigError, match="model.d_model"):
        C.from_dict(bad)


def test_configs_are_frozen_and_missing_file_errors(tmp_path):
    cfg = C.Config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.model.d_model = 3  # type: ignore[misc]
    with pytest.raises(C.ConfigError, match="does not exist"):
        C.load_config(tmp_path / "nope.py")
    (tmp_path / "noget.py").write_text("x = 1\n")
    with pytest.raises(C.ConfigError, match="get_config"):
        C.load_config(tmp_path / "noget.py")
    p = tmp_path / "cfg.json"
    p.write_text(C.to_json(cfg))
    assert C.load_config(p) == cfg
