"""Paired comparison of evaluated runs (resad_jax.benchmarks.compare) on hand-made score tables."""

import json
import pickle

import numpy as np
import pytest

from resad_jax.benchmarks import compare
from resad_jax.benchmarks import leaderboard as L
from resad_jax.pdm import tables

LOGS = {"log_a": ["t0", "t1", "t2"], "log_b": ["t3", "t4"], "log_c": ["t5", "t6", "t7"]}
SCEN = {"log_a": "cruise", "log_b": "cruise", "log_c": "red_light"}


@pytest.fixture()
def root(tmp_path):
    d = tmp_path / "data"
    (d / "navsim_logs" / "test").mkdir(parents=True)
    (d / "synthetic_meta" / "test").mkdir(parents=True)
    for log, toks in LOGS.items():
        with open(d / "navsim_logs" / "test" / f"{log}.pkl", "wb") as f:
            pickle.dump([{"token": t} for t in toks], f)
        (d / "synthetic_meta" / "test" / f"{log}.json").write_text(json.dumps({"scenario": SCEN[log]}))
    return d


def _eval(path, scores: dict):
    path.mkdir(parents=True)
    rows = [{"token": t, "nc": 1.0, "dac": 1.0, "ddc": 1.0, "ep": s, "ttc": 1.0, "c": 1.0, "score": s} for t, s in scores.items()]
    tables.write_csv(path / "scenes.csv", rows, "v1")  # a NaN score is a failed scene
    return path


TOKENS = [t for toks in LOGS.values() for t in toks]


def test_constant_shift_is_exact_and_averages_seeds(tmp_path, root):
    rng = np.random.default_rng(0)
    base = {t: float(v) for t, v in zip(TOKENS, rng.uniform(0.3, 0.9, len(TOKENS)))}
    a0 = _eval(tmp_path / "a0", {t: v + 0.05 for t, v in base.items()})
    a1 = _eval(tmp_path / "a1", {t: v + 0.03 for t, v in base.items()})  # mean over seeds: +0.04
    b = _eval(tmp_path / "b", base)
    (r,) = compare.paired_table({"A": [a0, a1], "B": [b]}, root, n_boot=200)
    assert r["a"] == "A" and r["b"] == "B" and r["seeds"] == (2, 1)
    assert r["diff"] == pytest.approx(0.04, abs=1e-6)
    for key in ("scenes", "logs", "logs_scenario"):  # no spread in a constant difference
        assert r[key][0] == pytest.approx(0.04, abs=1e-6) and r[key][1] == pytest.approx(0.04, abs=1e-6)


def test_log_interval_matches_a_hand_computed_cluster_bootstrap(tmp_path, root):
    # a - b = +0.3 on every scene of log_a, 0 elsewhere: resampling logs, the mean difference is
    # 0.3 * (scenes of log_a drawn) / (scenes drawn); its interval must be wider than the scenes' one
    diff = {t: (0.3 if t in LOGS["log_a"] else 0.0) for t in TOKENS}
    a = _eval(tmp_path / "a", {t: 0.5 + d for t, d in diff.items()})
    b = _eval(tmp_path / "b", {t: 0.5 for t in TOKENS})
    (r,) = compare.paired_table({"A": [a], "B": [b]}, root, n_boot=4000)
    assert r["diff"] == pytest.approx(0.3 * 3 / 8, abs=1e-9)
    # extreme log draws: no log_a (0.0) or only log_a (0.3) are both likely with 3 logs
    assert r["logs"][0] == pytest.approx(0.0, abs=1e-9) and r["logs"][1] == pytest.approx(0.3, abs=1e-9)
    assert r["scenes"][1] - r["scenes"][0] < r["logs"][1] - r["logs"][0]
    # within scenario types the red_light stratum (log_c, diff 0) is always drawn once: the largest
    # mean is log_a twice + log_c = 0.3 * 6 / 9, the smallest log_b twice + log_c = 0
    lo, hi = r["logs_scenario"]
    assert lo == pytest.approx(0.0, abs=1e-9) and hi == pytest.approx(0.2, abs=1e-9)


def test_other_scenes_or_failed_scenes_are_errors(tmp_path, root):
    a = _eval(tmp_path / "a", {t: 0.5 for t in TOKENS})
    b = _eval(tmp_path / "b", {t: 0.5 for t in TOKENS[:-1]})
    with pytest.raises(compare.CompareError, match="other scenes"):
        compare.paired_table({"A": [a], "B": [b]}, root)
    c = _eval(tmp_path / "c", {t: (float("nan") if t == "t4" else 0.5) for t in TOKENS})
    with pytest.raises(compare.CompareError, match="failed scene"):
        compare.paired_table({"A": [a], "C": [c]}, root)
    with pytest.raises(compare.CompareError, match="no such file"):
        compare.paired_table({"A": [a], "D": [tmp_path / "nowhere"]}, root)
    with pytest.raises(compare.CompareError, match="in no log"):
        compare.paired_table({"A": [a], "A2": [a]}, tmp_path)  # not the dataset of the runs


def test_cli_and_leaderboard_section(tmp_path, root, capsys):
    a = _eval(tmp_path / "runs" / "x_s0" / "eval_v1", {t: 0.6 for t in TOKENS})
    b = _eval(tmp_path / "runs" / "y_s0" / "eval_v1", {t: 0.5 for t in TOKENS})
    out = tmp_path / "cmp.md"
    assert compare.main(["--data-root", str(root), "--runs", f"X={a}", "--runs", f"Y={b}", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "| X | Y | 1 / 1 | +0.1000 |" in text and out.read_text().strip() == text.strip()
    with pytest.raises(SystemExit):  # never overwrites
        compare.main(["--data-root", str(root), "--runs", f"X={a}", "--runs", f"Y={b}", "--out", str(out)])
    runs = [{"config": "x", "dir": str(a.parent)}, {"config": "y", "dir": str(b.parent)}]
    md = L.paired_differences(runs, root)
    assert "| x | y | 1 / 1 | +0.1000 |" in md and "8 scenes, 3 logs" in md
    assert L.paired_differences(runs[:1], root) == ""
