"""Losses and the jnp assignment solver vs float64 numpy / scipy references."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from resad_jax.training import losses
from resad_jax.assignment import linear_sum_assignment

scipy_optimize = pytest.importorskip("scipy.optimize")


@pytest.mark.parametrize("shape", [(30, 30), (4, 9), (1, 1), (7, 7)])
def test_assignment_matches_scipy_total_cost(shape):
    rng = np.random.default_rng(sum(shape))
    n, m = shape
    costs = rng.normal(size=(40, n, m)).astype(np.float32)
    costs[:10] = np.round(costs[:10])  # many ties: several optima
    costs[10:15] = np.abs(costs[10:15]) * 1e3  # large dynamic range
    cols = np.asarray(jax.jit(jax.vmap(linear_sum_assignment))(costs))
    for c, col in zip(costs, cols):
        assert len(set(col.tolist())) == n, "not injective"
        r, cc = scipy_optimize.linear_sum_assignment(c.astype(np.float64))
        ref = c.astype(np.float64)[r, cc].sum()
        got = c.astype(np.float64)[np.arange(n), col].sum()
        assert got == pytest.approx(ref, rel=1e-5, abs=1e-4)


def test_assignment_eager_equals_jit_and_rejects_tall():
    c = np.random.default_rng(1).normal(size=(6, 6)).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(linear_sum_assignment(c)), np.asarray(jax.jit(linear_sum_assignment)(c)))
    with pytest.raises(ValueError, match="rows <= columns"):
        linear_sum_assignment(np.zeros((3, 2), np.float32))


def _bce(x, y):
    return np.maximum(x, 0) - x * y + np.log1p(np.exp(-np.abs(x)))


def _agent_loss_reference(ps, pl, gs, gv, wc=10.0, wb=1.0):
    """float64 numpy + scipy version of NAVSIM's transfuser agent loss."""
    ps, pl, gs = (np.asarray(a, np.float64) for a in (ps, pl, gs))
    gv = np.asarray(gv, np.float64)
    box_total, cls_all = 0.0, []
    for b in range(ps.shape[0]):
        ce = _bce(pl[b][:, None], gv[b][None, :])
        l1 = gv[b][None, :] * np.abs(ps[b][:, None, :2] - gs[b][None, :, :2]).sum(-1)
        r, c = scipy_optimize.linear_sum_assignment(wc * ce + wb * l1)
        box_total += (np.abs(ps[b][r] - gs[b][c]).sum(-1) * gv[b][c]).sum()
        cls_all.append(_bce(pl[b][r], gv[b][c]))
    n = max(gv.sum(), 1.0)
    return box_total / n, np.mean(np.concatenate(cls_all))


def test_agent_loss_matches_scipy_reference():
    rng = np.random.default_rng(0)
    b, n = 4, 30
    ps = rng.normal(size=(b, n, 5)).astype(np.float32) * 5
    pl = rng.normal(size=(b, n)).astype(np.float32)
    gs = rng.normal(size=(b, n, 5)).astype(np.float32) * 5
    gv = rng.random((b, n)) < 0.3
    gv[0] = False  # a sample without agents
    out = jax.jit(losses.agent_loss)(ps, pl, gs, gv)
    box, cls = _agent_loss_reference(ps, pl, gs, gv)
    assert float(out["agent_box"]) == pytest.approx(box, rel=1e-4)
    assert float(out["agent_class"]) == pytest.approx(cls, rel=1e-4)
    # No GT at all: box loss 0, divided by 1 (not 0).
    out0 = losses.agent_loss(ps, pl, gs, np.zeros_like(gv))
    assert float(out0["agent_box"]) == 0.0


def test_diffusion_loss_all_and_winner_hand_values():
    pred = np.zeros((1, 2, 8, 2), np.float32)
    tgt = np.zeros((1, 2, 8, 2), np.float32)
    tgt[0, 0] = 1.0  # mode 0 off by 1 everywhere, mode 1 exact
    head_pred = np.zeros((1, 2, 8), np.float32)
    head_pred[0, 1] = 2 * np.pi - 0.5  # wraps to -0.5: error 0.5
    head_gt = np.zeros((1, 8), np.float32)
    out = losses.diffusion_loss(pred, tgt, head_pred, head_gt)
    assert float(out["trajectory"]) == pytest.approx(0.5)  # mean over modes of (1, 0)
    assert float(out["heading"]) == pytest.approx(0.25, rel=1e-5)
    out_sum = losses.diffusion_loss(pred, tgt, head_pred, head_gt, mode_reduction="sum")
    assert float(out_sum["trajectory"]) == pytest.approx(1.0)
    xy = np.zeros((1, 2, 8, 2), np.float32)
    xy[0, 1] = 3.0  # mode 1 is far from the GT (0): winner is mode 0
    win = losses.diffusion_loss(pred, tgt, head_pred, head_gt, pred_xy=xy, target_xy=np.zeros((1, 8, 2), np.float32),
                                assignment="winner")
    assert float(win["trajectory"]) == pytest.approx(1.0)
    assert float(win["heading"]) == pytest.approx(0.0)


def test_diffusion_loss_gradient_does_not_flow_into_targets():
    g = jax.grad(lambda t: losses.diffusion_loss(jnp.zeros((1, 1, 8, 2)), t, None, None)["trajectory"])(
        jnp.ones((1, 1, 8, 2)))
    assert float(jnp.abs(g).sum()) == 0.0


def test_bev_semantic_loss_matches_numpy():
    rng = np.random.default_rng(2)
    logits = rng.normal(size=(2, 4, 6, 7)).astype(np.float32)
    labels = rng.integers(0, 7, size=(2, 4, 6))
    l64 = logits.astype(np.float64)
    logp = l64 - np.log(np.exp(l64).sum(-1, keepdims=True))
    ref = -np.take_along_axis(logp, labels[..., None], -1).mean()
    assert float(losses.bev_semantic_loss(logits, labels)) == pytest.approx(ref, rel=1e-5)


def test_ranker_loss_matches_numpy():
    rng = np.random.default_rng(3)
    b, k = 3, 5
    cand = rng.normal(size=(b, k, 8, 2)).astype(np.float32)
    gt = rng.normal(size=(b, 8, 2)).astype(np.float32)
    y = np.asarray(losses.imitation_targets(cand, gt), np.float64)
    d2 = ((cand.astype(np.float64) - gt[:, None]) ** 2).sum((-1, -2))
    yr = np.exp(-d2 - (-d2).max(-1, keepdims=True))
    yr /= yr.sum(-1, keepdims=True)
    np.testing.assert_allclose(y, yr, rtol=1e-4, atol=1e-6)
    logits = {"imi": rng.normal(size=(b, k)).astype(np.float32),
              "nc": rng.normal(size=(b, k)).astype(np.float32), "ep": rng.normal(size=(b, k)).astype(np.float32)}
    targets = {"nc": (rng.random((b, k)) < 0.5).astype(np.float32), "ep": rng.random((b, k)).astype(np.float32)}
    out = losses.ranker_loss(logits, yr.astype(np.float32), targets, {"nc": 2.0, "ep": 1.0})
    li = logits["imi"].astype(np.float64)
    logp = li - np.log(np.exp(li).sum(-1, keepdims=True))
    ref_imi = -(yr * logp).sum(-1).mean()
    ref_bce = (2.0 * _bce(logits["nc"].astype(np.float64), targets["nc"]).mean(-1)
               + _bce(logits["ep"].astype(np.float64), targets["ep"]).mean(-1)).mean()
    assert float(out["ranker_imitation"]) == pytest.approx(ref_imi, rel=1e-5)
    assert float(out["ranker_metric"]) == pytest.approx(ref_bce, rel=1e-5)
    with pytest.raises(KeyError, match="no head for metric 'dac'"):
        losses.ranker_loss(logits, yr, {"dac": targets["nc"]})
    # candidate_weights: EP's BCE over the first 3 candidates of each row only (the vocabulary after
    # them left out), NC's over all; a row whose EP weights are all 0 adds no EP term
    w = np.ones((b, k), np.float32)
    w[:, 3:] = 0.0
    w[2] = 0.0
    out = losses.ranker_loss(logits, yr.astype(np.float32), targets, {"nc": 2.0, "ep": 1.0},
                             candidate_weights={"ep": w})
    bce_ep = _bce(logits["ep"].astype(np.float64), targets["ep"])
    ref_ep = np.array([bce_ep[0, :3].mean(), bce_ep[1, :3].mean(), 0.0])
    ref = (2.0 * _bce(logits["nc"].astype(np.float64), targets["nc"]).mean(-1) + ref_ep).mean()
    assert float(out["ranker_metric"]) == pytest.approx(ref, rel=1e-5)
