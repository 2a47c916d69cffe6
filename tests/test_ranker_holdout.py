"""training.ranker_holdout: train logs kept out of the diffusion stage, on which the cached ranker
stage draws its candidates (so the ranker learns from candidates of scenes the body was not fit to)."""

import dataclasses
import json
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from resad_jax import experiment
from resad_jax import training as T
from resad_jax.config import RankerConfig
from resad_jax.data import toy
from resad_jax.data.source import NavsimSource, holdout_logs
from resad_jax.pdm import score as pdm_score

sys.path.insert(0, str(Path(__file__).parent))
from train_helpers import FakeData, FakeModel, fake_references, tiny_config  # noqa: E402


class _Loader:
    def __init__(self, logs):
        self.tokens = [f"{lg}-{i}" for lg, n in logs for i in range(n)]

    def log_of(self, token):
        return token.rsplit("-", 1)[0]


def test_holdout_logs_partitions_by_log_fixed_by_the_names():
    loader = _Loader([(f"log{i:02d}", 3 + i % 2) for i in range(10)])
    train, held = holdout_logs(loader, 0.2)
    held_logs = {loader.log_of(t) for t in held}
    assert len(held_logs) == 2 and not held_logs & {loader.log_of(t) for t in train}
    assert sorted(train + held) == sorted(loader.tokens)
    assert train == [t for t in loader.tokens if t in set(train)]  # the loader's order is kept
    # the choice depends on the names only: the same logs in another order, or more logs, keep it
    shuffled = _Loader([(f"log{i:02d}", 3 + i % 2) for i in reversed(range(10))])
    assert set(holdout_logs(shuffled, 0.2)[1]) == set(held)
    assert holdout_logs(loader, 0.0) == (loader.tokens, [])
    assert len({loader.log_of(t) for t in holdout_logs(loader, 0.01)[1]}) == 1  # at least one log
    two = _Loader([("a", 2), ("b", 2)])
    assert len({two.log_of(t) for t in holdout_logs(two, 0.9)[0]}) == 1  # never all of them
    for bad in (1.0, -0.1):
        with pytest.raises(ValueError, match=r"ranker_holdout must be in \[0, 1\)"):
            holdout_logs(loader, bad)
    with pytest.raises(ValueError, match="1 log"):
        holdout_logs(_Loader([("only", 5)]), 0.5)


def _toy_config(root, holdout):
    config = tiny_config(max_steps=2, ranker_steps=2, ranker_source="cached", ranker_draws=3, ranker_holdout=holdout,
                         checkpoint_every_steps=100, log_every_steps=1)
    return dataclasses.replace(config, data=dataclasses.replace(config.data, data_root=str(root), batch_size=2),
                               ranker=RankerConfig(enabled=True),
                               evaluation=dataclasses.replace(config.evaluation, batch_size=2))


def test_cached_ranker_stage_draws_its_candidates_on_the_held_out_logs_only(tmp_path, monkeypatch):
    root = tmp_path / "toy"
    toy.write_toy_dataset(root, split="train", full_size_log=None)  # two logs with scenes: 3 and 1
    monkeypatch.setattr(pdm_score, "score_candidates",
                        lambda scoring, cands, version: {m: jnp.clip(cands[..., -1, 0] / 40.0, 0, 1)
                                                         for m in ("nc", "dac", "ep", "ttc", "c")})
    monkeypatch.setattr(T.step, "ranker_metric_names", lambda c: ("nc", "dac", "ep", "ttc", "c"))
    fake_references(monkeypatch)
    rows = {}
    for holdout in (0.0, 0.5):
        config = _toy_config(root, holdout)
        src = NavsimSource(config, progress=False)
        everything = list(src.train_loader.tokens)
        if holdout:
            body = {src.train_loader.log_of(t) for t in src.train_tokens}
            ranker = {src.train_loader.log_of(t) for t in src.ranker_tokens}
            assert len(body) == len(ranker) == 1 and not body & ranker
            assert sorted(src.train_tokens + src.ranker_tokens) == sorted(everything)
            assert src.num_train_samples == len(src.train_tokens) < len(everything)
            # the diffusion stage's batches and the PRNorm fit read the body's logs only
            it = src.train_iterator(2, 0, 0, 1)
            assert list(it.pipe.tokens) == src.train_tokens
            for _ in range(4):
                batch = next(it)
                assert {it.pipe.tokens[i] for i in np.asarray(batch["index"])} <= set(src.train_tokens)
            it.close()
            assert sum(len(b["trajectory"]) for b in src.fit_batches()) == len(src.train_tokens)
            seen = [t for _b, toks, _m in src.ranker_batches(2) for t in toks if t is not None]
            assert seen == src.ranker_tokens
        w = tmp_path / f"run{holdout}"
        experiment.train_and_evaluate(config, w, model=FakeModel(config), data=src, progress=False)
        with np.load(w / T.RANKER_CACHE_FILE) as z:
            rows[holdout] = len(z["candidates"])
        expected = src.ranker_tokens if holdout else everything
        fit = json.loads((w / "prnorm.json").read_text())
        assert fit["info"]["num_samples"] == len(src.train_tokens)  # PRNorm is fit on the body's scenes
        assert fit["key"].get("ranker_holdout") == (holdout or None)
        assert rows[holdout] == 3 * len(expected), holdout  # ranker_draws x the scenes it draws on


def test_ranker_holdout_is_refused_where_it_would_train_nothing():
    base = tiny_config(max_steps=2, ranker_steps=2, ranker_source="cached", ranker_holdout=0.2)
    T.check_stages(dataclasses.replace(base, ranker=RankerConfig(enabled=True)))  # the supported setting
    for cfg in (base,  # no ranker
                dataclasses.replace(base, ranker=RankerConfig(enabled=True),
                                    training=dataclasses.replace(base.training, ranker_source="online"))):
        with pytest.raises(ValueError, match="ranker_holdout=0.2 holds train logs out"):
            T.check_stages(cfg)
    with pytest.raises(ValueError, match="needs a data source that holds train logs out"):
        T.ranker_scene_batches(base, FakeData(base, num_batches=1), 2)
