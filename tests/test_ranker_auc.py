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


def spearman_loop(a, b):
    """Spearman's rho in float64 from first principles: Pearson correlation of mid-ranks, the ranks
    counted pairwise (rank_i = 1 + #{j: x_j < x_i} + 0.5 #{j != i: x_j == x_i})."""
    def ranks(x):
        x = np.asarray(x, np.float64)
        return np.array([1 + np.sum(x < v) + 0.5 * (np.sum(x == v) - 1) for v in x])
    ra, rb = ranks(a), ranks(b)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    den = np.sqrt(np.sum(ra ** 2) * np.sum(rb ** 2))
    return float(np.sum(ra * rb) / den) if den > 0 else 0.0


def test_within_scene_ranking_hand_values():
    # scene 0: the selection orders the candidates exactly (rho 1, picks the best 0.9: +0.4 over the
    # mean 0.5, regret 0); scene 1: reversed (rho -1, picks the worst 0.1: -0.4, regret 0.8); scene 2
    # spans 0.01 < min_spread and is left out.
    sel = [[0.0, 1.0, 2.0], [2.0, 1.0, 0.0], [0.0, 1.0, 2.0]]
    sc = [[0.1, 0.5, 0.9], [0.1, 0.5, 0.9], [0.90, 0.91, 0.90]]
    r = tables.within_scene_ranking(sel, sc, min_spread=0.05)
    assert r["scenes"] == 2
    assert r["spearman"] == pytest.approx(0.0, abs=1e-12)
    assert r["pick_minus_mean"] == pytest.approx(0.0, abs=1e-12)
    assert r["regret"] == pytest.approx(0.4, abs=1e-12)
    one = tables.within_scene_ranking(sel[:1], sc[:1])
    assert one["spearman"] == pytest.approx(1.0) and one["pick_minus_mean"] == pytest.approx(0.4)
    # a constant selection carries no ordering: rho 0, and argmax takes the first candidate
    flat = tables.within_scene_ranking([[1.0, 1.0, 1.0]], [[0.2, 0.5, 0.8]])
    assert flat["spearman"] == 0.0 and flat["pick_minus_mean"] == pytest.approx(0.2 - 0.5)
    none = tables.within_scene_ranking([[0.0, 1.0]], [[0.5, 0.52]])
    assert none["scenes"] == 0 and np.isnan(none["spearman"])


def test_within_scene_ranking_matches_float64_loop_with_ties():
    rng = np.random.default_rng(3)
    sel = np.round(rng.normal(size=(40, 8)), 1)  # ties in the selection
    sc = np.round(rng.random((40, 8)), 1)  # and in the scores
    sc[5] = 0.7  # a scene with no spread
    sc[9, 2] = np.nan  # a scene that could not be scored
    r = tables.within_scene_ranking(sel, sc, min_spread=0.05)
    keep = [i for i in range(40) if np.all(np.isfinite(sc[i])) and np.ptp(sc[i]) >= 0.05]
    assert r["scenes"] == len(keep) == 38
    assert r["spearman"] == pytest.approx(np.mean([spearman_loop(sel[i], sc[i]) for i in keep]), abs=1e-12)
    picks = [sc[i][np.argmax(sel[i])] for i in keep]
    assert r["pick_minus_mean"] == pytest.approx(np.mean([p - sc[i].mean() for p, i in zip(picks, keep)]), abs=1e-12)
    assert r["regret"] == pytest.approx(np.mean([sc[i].max() - p for p, i in zip(picks, keep)]), abs=1e-12)


def test_within_scene_ranking_rejects_bad_input():
    with pytest.raises(tables.TableError, match="expected the same"):
        tables.within_scene_ranking(np.zeros((2, 3)), np.zeros((2, 4)))
    with pytest.raises(tables.TableError, match="non-finite selection"):
        tables.within_scene_ranking([[np.nan, 0.0]], [[0.1, 0.9]])


def _v1(sub):
    return sub["nc"] * sub["dac"] * (5 * sub["ep"] + 5 * sub["ttc"] + 2 * sub["c"]) / 12


def test_regret_by_metric_hand_values():
    # scene 0: the pick (candidate 0) fails TTC, the best (1) passes everything -> all of 5/12 on ttc.
    # scene 1: the pick collides (NC 0), the best has EP 0.6 -> nc term 1 * 1 * (3 + 5 + 2) / 12 = 10/12.
    # scene 2: the pick is the best -> nothing.
    sub = {"nc": np.array([[1, 1], [0, 1], [1, 1]], float), "dac": np.ones((3, 2)),
           "ep": np.array([[1, 1], [1, 0.6], [0.5, 0.2]]), "ttc": np.array([[0, 1], [1, 1], [1, 1]], float),
           "c": np.ones((3, 2))}
    sel = np.array([[2.0, 1.0], [5.0, 0.0], [1.0, 0.0]])
    r = tables.regret_by_metric(sel, sub)
    assert r["scenes"] == 3
    assert r["ttc"] == pytest.approx(5 / 12 / 3)
    assert r["nc"] == pytest.approx(10 / 12 / 3)
    assert r["dac"] == 0 and r["ep"] == 0 and r["c"] == 0
    assert r["regret"] == pytest.approx((5 / 12 + 10 / 12) / 3)


def test_regret_by_metric_sums_to_the_regret_of_a_float64_loop():
    rng = np.random.default_rng(3)
    s, k = 40, 6
    sub = {"nc": rng.choice([0.0, 0.5, 1.0], (s, k), p=[0.1, 0.1, 0.8]),
           "dac": rng.choice([0.0, 1.0], (s, k), p=[0.1, 0.9]), "ep": rng.uniform(size=(s, k)),
           "ttc": rng.choice([0.0, 1.0], (s, k), p=[0.2, 0.8]), "c": rng.choice([0.0, 1.0], (s, k), p=[0.1, 0.9])}
    sel = rng.normal(size=(s, k))
    sub["ep"][5] = np.nan  # an unscored scene is left out
    r = tables.regret_by_metric(sel, sub)
    pd = _v1(sub)
    want, n = 0.0, 0
    for i in range(s):
        if not np.all(np.isfinite(pd[i])):
            continue
        want += pd[i].max() - pd[i][np.argmax(sel[i])]
        n += 1
    assert r["scenes"] == n == s - 1
    assert r["regret"] == pytest.approx(want / n, rel=1e-12)
    assert sum(r[m] for m in ("nc", "dac", "ep", "ttc", "c")) == pytest.approx(r["regret"], rel=1e-12)
    assert r["regret"] > 0


def test_regret_by_metric_rejects_bad_input():
    sub = {m: np.ones((2, 3)) for m in ("nc", "dac", "ep", "ttc", "c")}
    with pytest.raises(tables.TableError, match="ttc"):
        tables.regret_by_metric(np.zeros((2, 3)), {m: v for m, v in sub.items() if m != "ttc"})
    with pytest.raises(tables.TableError, match="same"):
        tables.regret_by_metric(np.zeros((2, 4)), sub)
