"""The pick-ceiling diagnostic's helpers (resad_jax.benchmarks.pick_ceiling)."""

import dataclasses

import numpy as np
import pytest

from configs import resad_tiny
from resad_jax.benchmarks import pick_ceiling


@dataclasses.dataclass(frozen=True)
class _Scene:
    agent_boxes: np.ndarray
    agent_valid: np.ndarray
    agent_velocity: np.ndarray
    agent_type: np.ndarray
    agent_is_agent: np.ndarray
    agent_first_velocity: np.ndarray
    agent_first_heading: np.ndarray
    agent_exists: np.ndarray
    agent_overlaps_ego_at_start: np.ndarray
    lane_red: np.ndarray


def _scene(s=2, t=51, a=4):
    rng = np.random.default_rng(0)
    return _Scene(
        agent_boxes=rng.normal(size=(s, t, a, 5)).astype(np.float32), agent_valid=rng.random((s, t, a)) > 0.5,
        agent_velocity=rng.normal(size=(s, t, a, 2)).astype(np.float32), agent_type=np.full((s, a), 3, np.int32),
        agent_is_agent=np.zeros((s, a), bool), agent_first_velocity=np.ones((s, a, 2), np.float32),
        agent_first_heading=np.ones((s, a), np.float32), agent_exists=np.ones((s, a), bool),
        agent_overlaps_ego_at_start=np.ones((s, a), bool), lane_red=np.ones((s, 3, t), bool))


def test_with_agents_frozen_and_constant_velocity():
    """Frozen: the boxes at every step, zero velocity, vehicles, padded with invalid slots; moving: box
    + v * 0.1 s * step with the scene's own types; the rest of the scene is kept; bad shapes refused."""
    scene = _scene()
    boxes = np.arange(2 * 3 * 5, dtype=np.float32).reshape(2, 3, 5)
    valid = np.array([[True, False, True], [True, True, False]])
    out = pick_ceiling.with_agents(scene, boxes, valid)
    assert out.agent_boxes.shape == (2, 51, 4, 5)
    np.testing.assert_array_equal(out.agent_boxes[:, 17, :3], boxes)
    np.testing.assert_array_equal(out.agent_valid[:, 30], np.concatenate([valid, np.zeros((2, 1), bool)], 1))
    assert not out.agent_velocity.any() and out.agent_is_agent.all() and (out.agent_type == 0).all()
    assert not out.agent_overlaps_ego_at_start.any() and out.lane_red is scene.lane_red
    np.testing.assert_array_equal(out.agent_first_heading[:, :3], boxes[..., 2])
    b4 = np.asarray(scene.agent_boxes[:, 0])
    v4 = np.asarray(scene.agent_velocity[:, 0])
    cv = pick_ceiling.with_agents(scene, b4, np.ones((2, 4), bool), v4)
    np.testing.assert_allclose(cv.agent_boxes[1, 20, 2, :2], b4[1, 2, :2] + 2.0 * v4[1, 2], rtol=1e-5)
    np.testing.assert_array_equal(cv.agent_boxes[..., 2:], np.repeat(b4[:, None, :, 2:], 51, 1))
    np.testing.assert_array_equal(cv.agent_velocity[:, 9], v4)
    assert (cv.agent_type == 3).all() and not cv.agent_is_agent.any()
    with pytest.raises(ValueError, match="scene's types"):
        pick_ceiling.with_agents(scene, boxes, valid, np.zeros((2, 3, 2)))
    with pytest.raises(ValueError, match="expected"):
        pick_ceiling.with_agents(scene, boxes[..., :4], valid)


def test_exact_selection_replaces_one_heads_term():
    """exact_selection(m) = the selection with w_m log sigmoid(s_m) swapped for w_m log max(target, 1e-3):
    with every other head flat, the pick follows the true sub-score; () is selection_score itself."""
    from resad_jax.model.ranker import selection_score

    config = resad_tiny.get_config()
    metrics = ("nc", "dac", "ep", "ttc", "c")
    rng = np.random.default_rng(2)
    logits = {m: rng.normal(size=(3, 5)).astype(np.float32) for m in metrics + ("imi",)}
    targets = {m: rng.random((3, 5)) for m in metrics}
    np.testing.assert_allclose(pick_ceiling.exact_selection(logits, targets, config, ()),
                               np.asarray(selection_score(logits, config)), rtol=1e-6)
    w = config.ranker.weight_ttc
    got = pick_ceiling.exact_selection(logits, targets, config, ("ttc",))
    log_sig = np.log(1 / (1 + np.exp(-logits["ttc"].astype(np.float64))))
    want = np.asarray(selection_score(logits, config), np.float64) - w * log_sig + w * np.log(np.maximum(targets["ttc"], 1e-3))
    np.testing.assert_allclose(got, want, rtol=1e-5)
    flat = {m: np.zeros((3, 5), np.float32) for m in metrics + ("imi",)}
    sel = pick_ceiling.exact_selection(flat, targets, config, ("ep",))
    np.testing.assert_array_equal(np.argmax(sel, 1), np.argmax(targets["ep"], 1))
    with pytest.raises(ValueError, match="exact head"):
        pick_ceiling.exact_selection(logits, targets, config, ("epdms",))


def test_within_scene_auc_skips_constant_scenes():
    values = np.array([[0.1, 0.9, 0.5], [0.3, 0.2, 0.1], [0.0, 1.0, 2.0]])
    target = np.array([[False, True, True], [True, True, True], [True, False, False]])
    got, n = pick_ceiling.within_scene_auc(values, target)
    assert n == 2 and got == pytest.approx((1.0 + 0.0) / 2)
