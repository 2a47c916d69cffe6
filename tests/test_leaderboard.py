"""The leaderboard command on a toy dataset with the stand-in model and scorer: an unfinished run is
resumed, a finished one is skipped (neither trained nor evaluated again), the tables are written."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))


@pytest.fixture()
def setup(tmp_path, monkeypatch):
    import dataclasses

    from resad_jax import baselines as B
    from resad_jax import config as C
    from resad_jax.pdm import score as pdm_score
    from resad_jax.data import toy
    from test_evaluate import fake_scores
    from train_helpers import tiny_config, fake_references

    root = tmp_path / "toy"
    for i, split in enumerate(("train", "val", "test")):
        toy.write_toy_dataset(root, split=split, full_size_log=None, overwrite=i > 0)
    monkeypatch.setattr(pdm_score, "score_candidates", fake_scores)
    fake_references(monkeypatch)  # no PDM-Closed compile for the cached references either

    def fake_batch(scenes, version):  # baselines: the ego speed as every score (checkable, no compile)
        v = np.asarray(scenes.ego_state)[:, 3] / 100.0
        keys = ("nc", "dac", "ep", "ttc", "c", "pdms") if version == "v1" else ("nc", "dac", "ep", "epdms")
        return {m: np.repeat(v[:, None], len(B.NAMES), 1) for m in keys}

    monkeypatch.setattr(B, "_score_batch", fake_batch)
    config = tiny_config(max_steps=3, checkpoint_every_steps=1, eval_every_steps=3)
    config = dataclasses.replace(config, name="toy_fake", data=dataclasses.replace(config.data, batch_size=2),
                                 evaluation=dataclasses.replace(config.evaluation, batch_size=2, k_infer=2))
    cfg_path = tmp_path / "toy_fake.json"
    cfg_path.write_text(C.to_json(config))
    return root, cfg_path, tmp_path / "lb"


def test_leaderboard_resumes_then_skips(setup, monkeypatch, capsys):
    from resad_jax import evaluation, experiment
    from resad_jax.benchmarks import leaderboard as L
    from train_helpers import FakeModel

    root, cfg, out = setup
    kw = dict(k_sweep=(1, 2), versions=("v1",), worst=3, model_factory=FakeModel, render=True)
    # 1. interrupted at step 1
    res = L.run_leaderboard(root, [str(cfg)], [0], out, stop_at_step=1, **kw)
    info = json.loads((out / "runs" / "toy_fake_s0" / "train.json").read_text())
    assert info["done"] is False and info["step"] == 1 and res["rows"] == []
    # 2. resumed to the end, evaluated
    calls = []
    real = experiment.train_and_evaluate
    monkeypatch.setattr(experiment, "train_and_evaluate", lambda *a, **k: calls.append(1) or real(*a, **k))
    res = L.run_leaderboard(root, [str(cfg)], [0], out, **kw)
    info = json.loads((out / "runs" / "toy_fake_s0" / "train.json").read_text())
    assert calls == [1] and info["done"] and info["step"] == 3 and info["sessions"] == 2
    cap = capsys.readouterr()
    assert "resuming" in cap.out and "checkpoints/1" in cap.err  # resumed from step 1, not restarted
    s = json.loads((out / "runs" / "toy_fake_s0" / "eval_v1" / "summary.json").read_text())
    assert s["split"] == "test" and [r["k"] for r in s["k_sweep"]] == [1, 2] and "baselines" in s
    row = res["rows"][0]
    assert row["config"] == "toy_fake" and row["pdms"][0] == pytest.approx(s["score"])
    assert row["gain"][0] == pytest.approx(s["score"] - s["p_m"])  # the pick's gain over P_m
    val = json.loads((out / "runs" / "toy_fake_s0" / "eval_val_v1" / "summary.json").read_text())
    assert val["split"] == "val" and val["scenes"] > 0 and "k_sweep" not in val and "baselines" not in val
    assert row["val"][0] == pytest.approx(val["score"])
    assert np.isnan(row["auc_nc"][0])  # the stand-in has no ranker here: no AUC, shown "-"
    md = (out / "leaderboard.md").read_text()
    assert "toy_fake" in md and "PDM-Closed" in md and "stand still" in md and "worst.md" in md
    assert "| pick - P_m |" in md and "| val PDMS |" in md and "| val AUC NC |" in md
    lines = md.splitlines()
    table = lines[2:lines.index("", 2)]  # the leaderboard table: header, rule, runs, baselines
    assert len(table) >= 4 and {len(line.split("|")) for line in table} == {len(table[0].split("|"))}
    csv = (out / "leaderboard.csv").read_text().splitlines()
    assert csv[0].startswith("config,seeds,n,pdms,pdms_ci95") and any(l.startswith("baseline:expert") for l in csv)
    assert "val,val_ci95,val_rho,val_rho_ci95,auc_nc,auc_nc_ci95" in csv[0]
    assert {len(line.split(",")) for line in csv} == {len(csv[0].split(","))}
    worst = (out / "runs" / "toy_fake_s0" / "eval_v1" / "worst.csv").read_text().splitlines()
    assert worst[0].startswith("token,") and len(worst) == 1 + min(3, s["scenes"])
    wmd = (out / "runs" / "toy_fake_s0" / "eval_v1" / "worst.md").read_text()
    assert "](worst/" in wmd and "_bev.png" in wmd  # the pictures are linked
    assert all(p.stat().st_size > 1000 for p in (out / "runs" / "toy_fake_s0" / "eval_v1" / "worst").glob("*_bev.png"))
    # 3. finished: neither trained nor evaluated again
    monkeypatch.setattr(experiment, "train_and_evaluate", lambda *a, **k: pytest.fail("retrained a finished run"))
    monkeypatch.setattr(evaluation, "evaluate", lambda *a, **k: pytest.fail("re-evaluated a finished run"))
    res2 = L.run_leaderboard(root, [str(cfg)], [0], out, **kw)
    assert "skipping training" in capsys.readouterr().out
    assert res2["rows"][0]["pdms"][0] == row["pdms"][0]
    # 4. --report-only: the finished run is tabulated, a seed never trained is listed, nothing runs
    res3 = L.run_leaderboard(root, [str(cfg)], [0, 1], out, report_only=True, **kw)
    assert res3["missing"] == [{"config": "toy_fake", "seed": 1, "why": "not trained to the end"}]
    assert [r["config"] for r in res3["rows"]] == ["toy_fake"] and res3["rows"][0]["pdms"][0] == row["pdms"][0]
    assert not (out / "runs" / "toy_fake_s1").exists()
    assert "left out (--report-only)" in capsys.readouterr().out


def test_mean_ci():
    from resad_jax.benchmarks.leaderboard import mean_ci

    m, h = mean_ci([0.5, 0.6, 0.7])
    assert m == pytest.approx(0.6) and h == pytest.approx(4.303 * 0.1 / np.sqrt(3))
    assert np.isnan(mean_ci([0.4])[1]) and mean_ci([0.4])[0] == 0.4
