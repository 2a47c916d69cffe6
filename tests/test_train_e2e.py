"""End to end on a tiny generated dataset with the real model and the jnp PDM scorer:
train.py's function for a few steps -> export -> evaluate (CSV, summary, K sweep plot, renders).

The ranker stage and validation are covered with the stand-in model (test_training.py) to keep
this test to two compilations (the train step and the plan + score program).
"""

import json
import sys
from pathlib import Path

import pytest

from resad_jax import config as C

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def synthetic_root(tmp_path_factory):
    from resad_jax.data import synthetic

    root = tmp_path_factory.mktemp("synthetic") / "ds"
    synthetic.generate(root, train_logs=2, test_logs=1, seed=0, image_size=(160, 90), num_frames=15, workers=1,
                       progress=False)
    return root


@pytest.mark.slow  # ~3 min on 2 free cores (XLA compile of the real train step and of the PDM scorer);
# the same path runs fast with the stand-in model in test_evaluate.py.
def test_train_export_evaluate(synthetic_root, tmp_path):
    import evaluate  # the repository's evaluate.py (the command line)
    from resad_jax import checkpoint, experiment

    config = C.load_config(REPO / "configs" / "resad_tiny.py", [
        f"data.data_root={synthetic_root}", "training.max_steps=3", "training.ranker_steps=0",
        "ranker.enabled=false", "training.eval_every_steps=0", "training.checkpoint_every_steps=3",
        "training.log_every_steps=1", "data.batch_size=2", "evaluation.batch_size=2", "training.num_modes=4"])
    result = experiment.train_and_evaluate(config, tmp_path / "run", progress=False)
    assert result["step"] == 3 and all(v == v for v in result["train"].values())
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lines] == [1, 2, 3]
    assert json.loads((tmp_path / "run" / "prnorm.json").read_text())["info"]["num_samples"] > 0
    export = checkpoint.export_from_workdir(tmp_path / "run", tmp_path / "export")
    out = tmp_path / "eval"
    rc = evaluate.main(["--checkpoint", str(export), "--out", str(out), "--k-infer", "2", "--k-sweep", "1,2",
                        "--render", "1", "--batch-size", "2"])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    from resad_jax.data.source import NavsimSource

    n = NavsimSource(config).num_scenes("test")
    assert summary["scenes"] == n and summary["complete"] and summary["version"] == "v1"
    assert summary["config_hash"] == C.config_hash(config) and 0.0 <= summary["score"] <= 1.0
    csv = [l for l in (out / "scenes.csv").read_text().splitlines() if not l.startswith("#")]
    assert len(csv) == 1 + n + 1  # header, scenes, average
    assert (out / "k_sweep.png").stat().st_size > 1000
    assert [r["k"] for r in summary["k_sweep"]] == [1, 2]
    assert any(p.endswith("_bev.png") for p in summary["renders"])
    # Existing outputs are not overwritten without --overwrite; an incomplete split is refused.
    assert evaluate.main(["--checkpoint", str(export), "--out", str(out), "--k-infer", "2"]) == 2
    assert evaluate.main(["--checkpoint", str(export), "--out", str(tmp_path / "e2"), "--k-infer", "2",
                          "--max-scenes", "1"]) == 2
