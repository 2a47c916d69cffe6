"""Checkpoints: keep-last-n + best, strict restore with readable key lists, export / load."""

import dataclasses
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from resad_jax import checkpoint as ck
from resad_jax import config as C

sys.path.insert(0, str(Path(__file__).parent))
from train_helpers import FakeData, FakeModel, tiny_config  # noqa: E402


def _state():
    params = {"enc": {"w": jnp.arange(6.0).reshape(3, 2)}, "head": jnp.ones(4)}
    tx = optax.adamw(1e-3)
    return {"params": params, "opt_state": tx.init(params), "step": jnp.int32(3), "rng": jax.random.PRNGKey(1)}


def test_keep_last_n_and_best(tmp_path):
    m = ck.CheckpointManager(tmp_path, keep=2)
    s = _state()
    for step, score in [(10, 0.5), (20, 0.9), (30, 0.7), (40, 0.1)]:
        m.save(step, jax.tree.map(lambda x: x + step if x.dtype == jnp.float32 else x, s), {"pos": step},
               {"stage": "diffusion"}, score=score)
    assert sorted(m._latest.all_steps()) == [30, 40]
    assert m.best_step() == 20
    restored, data, meta = m.restore(s, best=True)
    assert data == {"pos": 20} and meta["score"] == 0.9 and meta["step"] == 20
    np.testing.assert_array_equal(restored["params"]["head"], np.ones(4) + 20)
    assert isinstance(restored["opt_state"], tuple) and type(restored["opt_state"]) is type(s["opt_state"])
    m.close()


def test_strict_restore_lists_missing_unexpected_and_mismatched(tmp_path):
    m = ck.CheckpointManager(tmp_path, keep=1)
    s = _state()
    m.save(1, s)
    bad = dict(s, params={"enc": {"w": jnp.zeros((3, 3))}, "extra": jnp.zeros(2)})
    with pytest.raises(ck.CheckpointMismatchError) as e:
        m.restore(bad)
    err = e.value
    assert err.missing == ["params/extra"] and err.unexpected == ["params/head"]
    assert err.mismatched == ["params/enc/w: (3, 2) float32 vs (3, 3) float32"]
    assert "missing in the checkpoint (1)" in str(err) and "params/head" in str(err)
    m.close()


def test_export_refuses_overwrite_and_loads_strictly(tmp_path):
    config = tiny_config()
    model = FakeModel(config)
    v = model.init(config, jax.random.PRNGKey(0))
    from resad_jax.residual import PRNormStats

    prn = PRNormStats(r_min=-jnp.ones((8, 2)), r_max=2 * jnp.ones((8, 2)), gamma=1.0, eps=1e-6)
    out = ck.export(tmp_path / "e", config, v["params"], v["batch_stats"], prn, step=7, score=0.5)
    with pytest.raises(FileExistsError, match="--overwrite"):
        ck.export(tmp_path / "e", config, v["params"], v["batch_stats"], prn, step=8)
    ck.export(tmp_path / "e", config, v["params"], v["batch_stats"], prn, step=9, overwrite=True)
    info = json.loads((out / "export.json").read_text())
    assert info["step"] == 9 and info["config_hash"] == C.config_hash(config) and "resad_jax" in info["code_version"]
    cfg2, var2, prn2, info2 = ck.load_for_inference(out, model_factory=FakeModel)
    assert cfg2 == config and info2["source"] == "export"
    for a, b in zip(jax.tree.leaves(v), jax.tree.leaves(var2)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(prn2.r_max), 2 * np.ones((8, 2)))
    # An export whose params do not match the model built from its config is refused, with names.
    bigger = dataclasses.replace(config, model=dataclasses.replace(config.model, d_model=32))
    (out / "config.json").write_text(C.to_json(bigger))
    with pytest.raises(ck.CheckpointMismatchError, match="params/enc/w: \\(12, 16\\) float32 vs \\(12, 32\\)"):
        ck.load_for_inference(out, model_factory=FakeModel)


def test_export_from_training_workdir(tmp_path):
    from resad_jax import experiment

    config = tiny_config(max_steps=2, checkpoint_every_steps=2)
    experiment.train_and_evaluate(config, tmp_path / "w", model=FakeModel(config), data=FakeData(config, 1),
                                  progress=False)
    path = ck.export_from_workdir(tmp_path / "w", tmp_path / "e", model_factory=FakeModel)
    with pytest.raises(FileExistsError):
        ck.export_from_workdir(tmp_path / "w", tmp_path / "e", model_factory=FakeModel)
    _, var_e, _, info = ck.load_for_inference(path, model_factory=FakeModel)
    _, var_w, _, _ = ck.load_for_inference(tmp_path / "w", model_factory=FakeModel)
    assert info["step"] == 2
    for a, b in zip(jax.tree.leaves(var_e), jax.tree.leaves(var_w)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
