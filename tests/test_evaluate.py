"""train_and_evaluate -> export -> evaluate on a written toy dataset (the real data pipeline and
scoring-scene builder), with the stand-in model and a stand-in scorer so it compiles in seconds.
The real model + real PDM scorer path is tests/test_train_e2e.py (slow)."""

import json
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from resad_jax import config as C
from resad_jax import experiment
from resad_jax.pdm import score as pdm_score

sys.path.insert(0, str(Path(__file__).parent))
from train_helpers import FakeModel, tiny_config, fake_references  # noqa: E402

METRICS = ("nc", "dac", "ddc", "ep", "ttc", "c")


def fake_scores(scoring, cands, version):
    """A checkable stand-in: 'progress' of the candidate's last point, the other metrics 1."""
    ep = jnp.clip(cands[..., -1, 0] / 30.0, 0.0, 1.0)
    out = {m: jnp.ones_like(ep) for m in METRICS}
    out["ep"] = ep
    out["pdms"] = ep
    return out


def centred_scores(scoring, cands, version):
    """fake_scores with EP (and PDMS) 0.5 + 0.5 tanh(length - the scene's mean length): within every
    scene the longer candidates score higher, and some candidates pass EP > 0.5 and some fail."""
    x = cands[..., -1, 0]
    ep = 0.5 + 0.5 * jnp.tanh(x - jnp.mean(x, axis=-1, keepdims=True))
    out = {m: jnp.ones_like(ep) for m in METRICS}
    out["ep"] = ep
    out["pdms"] = ep
    return out


@pytest.fixture(scope="module")
def toy_root(tmp_path_factory):
    from resad_jax.data import toy

    root = tmp_path_factory.mktemp("toy")
    toy.write_toy_dataset(root, split="train", full_size_log=None)
    toy.write_toy_dataset(root, split="test", full_size_log=None, overwrite=True)
    return root


def test_train_export_evaluate_with_stand_ins(toy_root, tmp_path, monkeypatch):
    import dataclasses

    from resad_jax import checkpoint, evaluation
    from resad_jax.data.source import NavsimSource

    monkeypatch.setattr(pdm_score, "score_candidates", fake_scores)
    fake_references(monkeypatch)  # no PDM-Closed compile for the cached references either
    config = tiny_config(max_steps=2, checkpoint_every_steps=2, eval_every_steps=2)
    config = dataclasses.replace(config, data=dataclasses.replace(
        config.data, data_root=str(toy_root), batch_size=2, train_split="train", val_split="test", test_split="test"),
        evaluation=dataclasses.replace(config.evaluation, batch_size=3, k_infer=4))
    data = NavsimSource(config)
    n_test = data.num_scenes("test")
    assert data.num_train_samples > 0 and n_test > 0
    res = experiment.train_and_evaluate(
        config, tmp_path / "run", model=FakeModel(config), data=data, progress=False,
        validate_fn=lambda c, v, p, d: evaluation.validate(c, v, p, d, model=FakeModel(c)))
    assert res["validation"]["scenes"] == n_test and 0.0 <= res["validation"]["score"] <= 1.0
    meta = checkpoint.CheckpointManager(tmp_path / "run").read_meta(best=True)
    assert meta["score"] == pytest.approx(res["validation"]["score"])
    export = checkpoint.export_from_workdir(tmp_path / "run", tmp_path / "export", model_factory=FakeModel)
    out = tmp_path / "eval"
    summary = evaluation.evaluate(export, out, k_sweep=[1, 2, 4], render=1, model_factory=FakeModel, data=data,
                                  progress=False, baselines=False)  # baselines: tests/test_leaderboard.py
    assert summary["scenes"] == n_test and summary["complete"] and summary["checkpoint_step"] == 2
    rows = [l.split(",") for l in (out / "scenes.csv").read_text().splitlines() if not l.startswith("#")]
    assert rows[0] == ["token", "nc", "dac", "ddc", "ep", "ttc", "c", "score"] and len(rows) == n_test + 2
    scores = np.array([float(r[-1]) for r in rows[1:-1]])
    assert float(rows[-1][-1]) == pytest.approx(scores.mean(), abs=1e-4)
    assert summary["score"] == pytest.approx(scores.mean(), abs=1e-4)
    sweep = {r["k"]: r for r in summary["k_sweep"]}
    assert sweep[4]["score"] == pytest.approx(summary["score"], abs=1e-6)  # the pick at K_infer = 4
    assert all(sweep[k]["oracle"] >= sweep[k]["score"] - 1e-9 for k in sweep)
    assert sweep[1]["score"] == pytest.approx(sweep[1]["p_m"])  # one candidate: pick == mean
    assert (out / "k_sweep.png").stat().st_size > 1000 and (out / "k_sweep.csv").exists()
    assert len(summary["renders"]) >= 1 and all(Path(p).stat().st_size > 1000 for p in summary["renders"])
    saved = json.loads((out / "summary.json").read_text())
    assert saved["config_hash"] == C.config_hash(config) and saved["version"] == "v1"
    with pytest.raises(FileExistsError, match="--overwrite"):
        evaluation.evaluate(export, out, model_factory=FakeModel, data=data, progress=False)
    with pytest.raises(evaluation.IncompleteSplitError, match="allow-incomplete"):
        evaluation.evaluate(export, tmp_path / "e2", max_scenes=1, model_factory=FakeModel, data=data, progress=False)
    # Inference-time settings (evaluate.py --set): applied before drawing, recorded, others refused.
    kw = dict(model_factory=FakeModel, data=data, progress=False, baselines=False)
    sets = ["evaluation.k_infer=2", "diffusion.spacing=trailing"]
    s2 = evaluation.evaluate(export, tmp_path / "e3", overrides=sets, **kw)
    assert s2["k_infer"] == 2 and s2["overrides"] == sets and s2["config_hash"] != summary["config_hash"]
    assert "overrides" not in summary
    for bad in ("model.d_model=8", "residual.use_prnorm=false", "ranker.num_layers=1"):
        with pytest.raises(ValueError, match="not an inference-time setting"):
            evaluation.evaluate(export, tmp_path / "e4", overrides=[bad], **kw)
    assert not (tmp_path / "e4").exists()  # refused before anything was written


def test_inference_overrides_allow_list():
    from resad_jax import evaluation

    c = tiny_config()
    c2 = evaluation.inference_overrides(c, ["residual.keep_unperturbed_mode0=true", "ranker.weight_imitation=0.1",
                                            "residual.sigma_v=1.0,0.5", "evaluation.num_steps=4"])
    assert c2.residual.keep_unperturbed_mode0 and c2.ranker.weight_imitation == 0.1
    assert tuple(c2.residual.sigma_v) == (1.0, 0.5) and c2.evaluation.num_steps == 4
    assert c2.model == c.model and c2.residual.use_prnorm == c.residual.use_prnorm
    with pytest.raises(ValueError, match="residual.sigma_vx"):
        evaluation.inference_overrides(c, ["residual.sigma_vx=1"])  # exact keys, not prefixes


def toy_ranker_setup(toy_root, monkeypatch, scores, **ranker):
    """(config, NavsimSource) of a stand-in run with a cached ranker stage on the toy dataset (val = test),
    `scores` as the PDM scorer, PDM-Closed stubbed; `ranker` sets fields of config.ranker."""
    import dataclasses

    from resad_jax.data.source import NavsimSource

    monkeypatch.setattr(pdm_score, "score_candidates", scores)
    fake_references(monkeypatch)
    monkeypatch.setattr(experiment.T.step, "ranker_metric_names", lambda c: ("nc", "dac", "ep", "ttc", "c"))
    config = tiny_config(max_steps=1, ranker_steps=2, ranker_source="cached", ranker_draws=1, checkpoint_every_steps=3)
    config = dataclasses.replace(config, data=dataclasses.replace(
        config.data, data_root=str(toy_root), batch_size=2, train_split="train", val_split="test", test_split="test"),
        evaluation=dataclasses.replace(config.evaluation, batch_size=3, k_infer=4),
        ranker=dataclasses.replace(config.ranker, enabled=True, **ranker))
    return config, NavsimSource(config)


def test_evaluate_pick_val_chooses_the_better_pick_on_val(toy_root, tmp_path, monkeypatch):
    """`evaluate(pick="val")` (evaluate.py --pick val) scores the ranker's and the decoder's pick on the val
    split and evaluates with the better; here val is the test split, so its score is the larger of the two."""
    from resad_jax import evaluation

    config, data = toy_ranker_setup(toy_root, monkeypatch, centred_scores)
    experiment.train_and_evaluate(config, tmp_path / "run", model=FakeModel(config), data=data, progress=False)

    class Opposed(FakeModel):
        """The trained stand-in, with a decoder score that picks the longest candidate (the best under
        the stand-in scorer) and a ranker that picks the shortest (the worst)."""

        def sample(self, *args, **kwargs):
            out = super().sample(*args, **kwargs)
            return dict(out, mode_logits=out["candidates"][..., -1, 0])

        def rank(self, variables, candidates, context, *, train, key, members=False):
            x = candidates[..., -1, 0]
            out = dict(super().rank(variables, candidates, context, train=train, key=key),
                       imi=-x, ep=x - jnp.mean(x, axis=-1, keepdims=True))
            return {n: v[None] for n, v in out.items()} if members else out

    kw = dict(model_factory=Opposed, data=data, progress=False, baselines=False)
    by = {p: evaluation.evaluate(tmp_path / "run", tmp_path / p, pick=p, **kw) for p in ("ranker", "decoder")}
    assert by["ranker"]["pick"] == "ranker" and by["decoder"]["pick"] == "decoder"
    assert by["decoder"]["score"] > by["ranker"]["score"] + 0.01  # the two picks differ here
    # The ranker's per-metric AUC: under `centred_scores` a candidate's EP is a rising function of its
    # length minus the scene's mean length, the stand-in ranker's EP logit, so the logit separates
    # EP > 0.5 from the rest perfectly; every other sub-score is 1 (one class: no AUC).
    for s in by.values():
        auc = s["ranker_auc"]
        assert auc["ep"] == 1.0 and set(auc) == {"nc", "dac", "ep", "ttc", "c"}
        assert all(np.isnan(auc[m]) for m in ("nc", "dac", "ttc", "c"))
    # Within a scene the decoder's score (the length) orders the candidates as their PDMS does and the
    # ranker's selection (shortest first) the other way round: what the pooled AUC above cannot tell.
    wd, wr = by["decoder"]["within_scene"], by["ranker"]["within_scene"]
    assert wd["scenes"] == wr["scenes"] > 0
    assert wd["spearman"] > 0.9 and wr["spearman"] < 0.0
    assert wd["pick_minus_mean"] > 0.0 > wr["pick_minus_mean"] and wd["regret"] < wr["regret"]
    # per head: the stand-in's EP logit is the length minus the scene's mean, ordered as the PDMS
    assert wr["heads"]["ep"] > 0.9 and set(wr["heads"]) == {"nc", "dac", "ep", "ttc", "c"}
    # the regret split by sub-metric: only EP varies under the stand-in scorer, so all of it is EP's
    rd, rr = wd["regret_by_metric"], wr["regret_by_metric"]
    assert rr["ep"] == pytest.approx(rr["regret"], abs=1e-9) and rr["ep"] > rd["ep"] >= 0.0
    assert all(abs(r[m]) < 1e-9 for r in (rd, rr) for m in ("nc", "dac", "ttc", "c"))
    chosen = evaluation.evaluate(tmp_path / "run", tmp_path / "val", pick="val", **kw)
    val = chosen["pick_on_val"]
    assert val["score_ranker"] == pytest.approx(by["ranker"]["score"], abs=1e-5)
    assert val["score_decoder"] == pytest.approx(by["decoder"]["score"], abs=1e-5)
    assert chosen["pick"] == "decoder" and chosen["score"] == pytest.approx(by["decoder"]["score"], abs=1e-6)
    with pytest.raises(ValueError, match="pick='oracle'"):
        evaluation.evaluate(tmp_path / "run", tmp_path / "bad", pick="oracle", **kw)
