"""`evaluation.vocabulary`: the ranker also scores its trajectory vocabulary at inference and the pick
chooses among the body's first k candidates and the V vocabulary trajectories (Hydra-MDP / GTRS score a
fixed vocabulary; a deviation from the paper). The vocabulary file of a workdir and of an export
(`checkpoint.load_vocabulary`), the columns the pick chooses from (`evaluation.pick_columns`), the K
sweep with the vocabulary always there, the ranking with the vocabulary outside the candidates'
attention keys (`evaluation.with_vocabulary`), and the whole train -> export -> evaluate path with the
stand-in model on the toy dataset."""

import dataclasses
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from resad_jax import checkpoint, evaluation, experiment
from resad_jax.model import ranker as ranker_lib
from resad_jax.training import ranker_cache, state as state_lib

sys.path.insert(0, str(Path(__file__).parent))
from train_helpers import FakeModel, tiny_config  # noqa: E402
from test_evaluate import fake_scores, toy_ranker_setup, toy_root  # noqa: E402,F401  (EP = PDMS = last x / 30)


def test_pick_columns_are_the_first_k_then_the_vocabulary():
    np.testing.assert_array_equal(evaluation.pick_columns(2, 5, 3), [0, 1, 5, 6, 7])
    np.testing.assert_array_equal(evaluation.pick_columns(5, 5, 0), [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(evaluation.pick_columns(1, 4, 2), [0, 4, 5])
    for k in (0, 6):
        with pytest.raises(ValueError, match="1 <= k <= 5"):
            evaluation.pick_columns(k, 5, 2)


def test_k_sweep_with_the_vocabulary_always_in_the_choice():
    """Two scenes, 3 body candidates then 2 vocabulary entries; hand-derived picks, P_m, oracles."""
    cand = np.array([[0.5, 0.9, 0.7, 0.6, 0.2],
                     [0.1, 0.3, 0.8, 0.4, 0.95]])
    sel = np.array([[1.0, 3.0, 0.0, 2.0, -1.0],    # body 1 best, then vocabulary 0
                    [5.0, 0.0, 1.0, 2.0, 4.0]])    # body 0 best, then vocabulary 1
    rows = {r["k"]: r for r in evaluation.k_sweep_table(cand, sel, [1, 2, 3], num_vocabulary=2)}
    # k 1: scene 0 chooses among body 0 (sel 1) + vocab (2, -1) -> vocab 0 (0.6); scene 1: body 0 (5) -> 0.1
    assert rows[1]["score"] == pytest.approx((0.6 + 0.1) / 2)
    assert rows[1]["p_m"] == pytest.approx((0.5 + 0.1) / 2)  # P_m: the body's candidates only
    assert rows[1]["oracle"] == pytest.approx((0.6 + 0.95) / 2) and rows[1]["oracle_body"] == pytest.approx(0.3)
    assert rows[1]["vocabulary_share"] == pytest.approx(0.5)
    # k 2: scene 0 -> body 1 (0.9); scene 1 -> body 0 (0.1)
    assert rows[2]["score"] == pytest.approx(0.5) and rows[2]["vocabulary_share"] == 0.0
    assert rows[3]["p_m"] == pytest.approx(cand[:, :3].mean()) and rows[3]["oracle"] == pytest.approx((0.9 + 0.95) / 2)
    plain = {r["k"]: r for r in evaluation.k_sweep_table(cand[:, :3], sel[:, :3], [1, 2, 3])}
    assert set(plain[3]) == {"k", "score", "p_m", "oracle"}  # without a vocabulary the table is as before
    assert plain[1]["score"] == pytest.approx(0.3) and plain[3]["oracle"] == pytest.approx(0.85)
    with pytest.raises(ValueError, match="exceeds the 3 candidates"):
        evaluation.k_sweep_table(cand, sel, [4], num_vocabulary=2)


class _MaskedRanker:
    """A stand-in whose logit of a candidate is its length plus the mean length of the candidates that
    are attention keys (`CANDIDATE_KEY_MASK`, all when absent): what the mask does to a real ranker."""

    def rank(self, variables, candidates, context, *, train, key):
        x = candidates[..., -1, 0]
        mask = context.get(ranker_lib.CANDIDATE_KEY_MASK)
        mask = jnp.ones_like(x, bool) if mask is None else mask
        keys = jnp.sum(jnp.where(mask, x, 0.0), -1, keepdims=True) / jnp.sum(mask, -1, keepdims=True)
        return {"imi": x + keys, "nc": x}

    def selection(self, logits):
        return logits["imi"]


@pytest.mark.parametrize("attention", [False, True])
def test_with_vocabulary_ranks_it_after_the_candidates_outside_the_keys(attention):
    config = tiny_config()
    config = dataclasses.replace(config, ranker=dataclasses.replace(config.ranker, enabled=True, vocabulary_size=2,
                                                                    candidate_attention=attention))
    t = np.arange(1, 9, dtype=np.float32)[:, None]
    body = jnp.asarray(np.stack([np.concatenate([t * s, 0 * t, 0 * t], -1) for s in (1.0, 3.0, 2.0)])[None], jnp.float32)
    vocab = np.stack([np.concatenate([t * s, 0 * t, 0 * t], -1) for s in (4.0, 0.5)]).astype(np.float32)
    model = _MaskedRanker()
    ctx = {"ego_status": jnp.zeros((1, 8))}
    plain = model.rank(None, body, ctx, train=False, key=None)
    out = evaluation.with_vocabulary(config, model, None, ctx, {"candidates": body, "references": body[..., :2]}, vocab)
    assert out["candidates"].shape == (1, 5, 8, 3) and out["scores"].shape == (1, 5)
    np.testing.assert_array_equal(np.asarray(out["candidates"][0, 3:]), vocab)
    if attention:  # the body's logits are those without the vocabulary: it is no key
        np.testing.assert_allclose(np.asarray(out["logits"]["imi"][:, :3]), np.asarray(plain["imi"]), rtol=1e-6)
        np.testing.assert_allclose(np.asarray(out["logits"]["imi"][0, 3:]), [32 + 16, 4 + 16], rtol=1e-6)
    else:  # the stand-in's mean over all five candidates
        mean = (8 + 24 + 16 + 32 + 4) / 5
        np.testing.assert_allclose(np.asarray(out["logits"]["imi"][0]), np.array([8, 24, 16, 32, 4]) + mean, rtol=1e-6)
    assert int(out["index"][0]) == 3  # the 4 m/s vocabulary entry is the longest
    np.testing.assert_array_equal(np.asarray(out["trajectory"][0]), vocab[0])
    assert out["references"].shape == (1, 3, 8, 2)  # the body's own


def test_check_vocabulary_names_what_is_wrong(tmp_path):
    config = tiny_config()
    config = dataclasses.replace(config, ranker=dataclasses.replace(config.ranker, enabled=True, vocabulary_size=3))
    ok = np.zeros((3, 8, 3), np.float64)
    assert checkpoint.check_vocabulary(ok, config, "x").dtype == np.float32
    with pytest.raises(ValueError, match=r"here: ranker vocabulary of shape \(2, 8, 3\), expected \(3, 8, 3\)"):
        checkpoint.check_vocabulary(ok[:2], config, "here")
    with pytest.raises(ValueError, match="non-finite"):
        checkpoint.check_vocabulary(np.full((3, 8, 3), np.nan), config, "here")
    assert checkpoint.load_vocabulary(tmp_path, tiny_config()) is None  # vocabulary_size 0: none asked for
    with pytest.raises(FileNotFoundError, match="no vocabulary.npy"):
        checkpoint.load_vocabulary(tmp_path, config)


class LengthRanker(FakeModel):
    """The trained stand-in whose ranker's selection is the candidate's length: under `fake_scores` (EP =
    PDMS = the last x / 30, the other metrics 1) the pick is the best candidate it is offered."""

    def rank(self, variables, candidates, context, *, train, key, members=False):
        out = dict(super().rank(variables, candidates, context, train=train, key=key), imi=candidates[..., -1, 0])
        return {n: v[None] for n, v in out.items()} if members else out


def test_train_export_evaluate_with_the_vocabulary(toy_root, tmp_path, monkeypatch):
    config, data = toy_ranker_setup(toy_root, monkeypatch, fake_scores, vocabulary_size=3)
    w = tmp_path / "run"
    experiment.train_and_evaluate(config, w, model=FakeModel(config), data=data, progress=False)
    # the ranker stage wrote the vocabulary beside its cache: the columns after the K_train candidates
    vocab = np.load(w / state_lib.VOCABULARY_FILE)
    with np.load(w / state_lib.RANKER_CACHE_FILE) as z:
        np.testing.assert_array_equal(vocab, z["candidates"][0, config.training.num_modes:])
    np.testing.assert_allclose(vocab, ranker_cache.ranker_vocabulary(config, data), rtol=1e-6)
    # a workdir from before the file existed: read from the cache, the file written again
    (w / state_lib.VOCABULARY_FILE).unlink()
    np.testing.assert_array_equal(checkpoint.load_vocabulary(w, config), vocab)
    assert (w / state_lib.VOCABULARY_FILE).is_file()
    export = checkpoint.export_from_workdir(w, tmp_path / "export", model_factory=FakeModel)
    np.testing.assert_array_equal(checkpoint.load_vocabulary(export, config), vocab)

    kw = dict(model_factory=LengthRanker, data=data, progress=False, baselines=False, k_sweep=[1, 2, 4])
    plain = evaluation.evaluate(export, tmp_path / "plain", **kw)
    res = evaluation.evaluate(export, tmp_path / "vocab", overrides=["evaluation.vocabulary=true"], **kw)
    voc = res["vocabulary"]
    assert "vocabulary" not in plain and voc["size"] == 3
    # the same draw: the body-only pick is the plain evaluation's; the pick is the best of body + vocabulary
    assert voc["score_body_only"] == pytest.approx(plain["score"], abs=1e-9)
    assert res["p_m"] == pytest.approx(plain["p_m"], abs=1e-9)
    assert res["score"] == pytest.approx(voc["oracle"], abs=1e-6) and voc["oracle_body"] == pytest.approx(plain["score"], abs=1e-6)
    best_vocab = float(np.clip(vocab[:, -1, 0] / 30.0, 0, 1).max())  # the same V in every scene
    assert voc["score_vocabulary_only"] == pytest.approx(best_vocab, abs=1e-5)
    assert res["score"] >= max(plain["score"], best_vocab) - 1e-6
    assert voc["vocabulary_mean"] == pytest.approx(float(np.mean(np.clip(vocab[:, -1, 0] / 30.0, 0, 1))), abs=1e-5)
    sweep = {r["k"]: r for r in res["k_sweep"]}
    assert sweep[4]["score"] == pytest.approx(res["score"], abs=1e-9) and sweep[1]["p_m"] == pytest.approx(
        {r["k"]: r for r in plain["k_sweep"]}[1]["p_m"], abs=1e-9)
    rows = [l.split(",") for l in (tmp_path / "vocab" / "scenes.csv").read_text().splitlines() if not l.startswith("#")]
    assert float(rows[-1][-1]) == pytest.approx(res["score"], abs=1e-4)
    # the decoder's pick cannot rank a vocabulary; a checkpoint without one has none to rank
    with pytest.raises(ValueError, match="ranker.pick='ranker'"):
        evaluation.evaluate(export, tmp_path / "bad", pick="decoder", overrides=["evaluation.vocabulary=true"], **kw)
    none = dataclasses.replace(config, ranker=dataclasses.replace(config.ranker, vocabulary_size=0),
                               evaluation=dataclasses.replace(config.evaluation, vocabulary=True))
    with pytest.raises(ValueError, match="vocabulary_size=0"):
        evaluation.check_vocabulary_pick(none, None)
