"""`tables.auc` / `tables.ranker_auc` (the ranker's per-metric AUC that evaluate.py and the leaderboard
report) against a brute-force pairwise count in float64, and hand-derived values."""

import numpy as np
import pytest

from resad_jax.pdm import tables


def pairwise_auc(scores, labels):
    """P(positive > negative) + 0.5 P(tie), over every (positive, negative) pair."""
    s, y = np.asarray(scores, np.float64), np.asarray(labels, bool)
    pos, neg = s[y][:, None], s[~y][None, :]
    return float(np.mean((pos > neg) + 0.5 * (pos == neg)))


def test_auc_hand_values():
    assert tables.auc([0.1, 0.2, 0.8, 0.9], [0, 0, 1, 1]) == 1.0
    assert tables.auc([0.9, 0.8, 0.2, 0.1], [0, 0, 1, 1]) == 0.0
    assert tables.auc([0.5, 0.5, 0.5], [1, 0, 0]) == 0.5  # all ties: chance
    # one positive at 0.3 against negatives 0.1, 0.3, 0.7: above one, tied with one, below one -> 0.5
    assert tables.auc([0.3, 0.1, 0.3, 0.7], [1, 0, 0, 0]) == 0.5
    # positives 0.4, 0.6 against negatives 0.2, 0.5: 3 of 4 pairs ordered -> 0.75
    assert tables.auc([0.4, 0.6, 0.2, 0.5], [1, 1, 0, 0]) == 0.75
    assert np.isnan(tables.auc([0.1, 0.2], [1, 1])) and np.isnan(tables.auc([0.1, 0.2], [0, 0]))


def test_auc_matches_pairwise_count_with_ties():
    rng = np.random.default_rng(0)
    for n in (7, 50, 400):
        s = np.round(rng.normal(size=n), 1)  # rounding makes many ties
        y = rng.random(n) < 0.3
        if 0 < y.sum() < n:
            assert tables.auc(s, y) == pytest.approx(pairwise_auc(s, y), abs=1e-12)


def test_auc_rejects_bad_input():
    with pytest.raises(tables.TableError, match="3 scores against 2 labels"):
        tables.auc([0.1, 0.2, 0.3], [1, 0])
    with pytest.raises(tables.TableError, match="non-finite"):
        tables.auc([0.1, np.nan], [1, 0])


def test_ranker_auc_per_metric_first_k_and_thresholds():
    rng = np.random.default_rng(1)
    S, K = 20, 6
    nc = rng.choice([0.0, 0.5, 1.0], size=(S, K))
    ep = rng.random((S, K))
    logits = {"nc": rng.normal(size=(S, K)) + 2 * (nc == 1.0), "ep": ep * 3 + rng.normal(size=(S, K)),
              "imi": rng.normal(size=(S, K))}
    metrics = {"nc": nc, "ep": ep, "pdms": rng.random((S, K))}
    out = tables.ranker_auc(logits, metrics, k=4)
    assert set(out) == {"nc", "ep"}  # imitation has no sub-score; pdms has no head
    # NC 0.5 (an at-fault static collision, PDMS halved) counts as failing
    assert out["nc"] == pytest.approx(pairwise_auc(logits["nc"][:, :4].ravel(), (nc[:, :4] == 1.0).ravel()))
    assert out["ep"] == pytest.approx(pairwise_auc(logits["ep"][:, :4].ravel(), (ep[:, :4] > 0.5).ravel()))
    assert out["nc"] > 0.7 and out["ep"] > 0.7  # informative heads by construction
    # a scene that could not be scored is left out, not counted as failing
    metrics["nc"] = nc.copy()
    metrics["nc"][0] = np.nan
    assert tables.ranker_auc(logits, metrics)["nc"] == pytest.approx(
        pairwise_auc(logits["nc"][1:].ravel(), (nc[1:] == 1.0).ravel()))
    with pytest.raises(tables.TableError, match=r"logits\['ep'\]"):
        tables.ranker_auc({"ep": logits["ep"][:, :3]}, metrics)
