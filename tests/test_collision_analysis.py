"""`benchmarks/collisions`: the first at-fault collision of a candidate and what the t = 0 scene shows
of it, on hand-built scenes (an ego driving straight at 10 m/s), and the clearance features against
hand-derived values."""

import numpy as np
import pytest

from resad_jax.benchmarks import collisions as C
from resad_jax.pdm import metrics as M

T = 51


def ego_states(speed=10.0):
    st = np.zeros((41, 11), np.float32)
    st[:, 0] = speed * 0.1 * np.arange(41)
    st[:, 3] = speed
    return st


def scene(*agents):
    """agents: (boxes [T, 5], velocity [T, 2], valid [T], first velocity [2], is_agent)."""
    boxes = np.stack([a[0] for a in agents], 1).astype(np.float32)
    vel = np.stack([a[1] for a in agents], 1).astype(np.float32)
    valid = np.stack([a[2] for a in agents], 1)
    first_v = np.stack([a[3] for a in agents]).astype(np.float32)
    is_agent = np.array([a[4] for a in agents])
    return boxes, vel, valid, first_v, is_agent


def static_car(x, y=0.0):
    return np.tile([x, y, 0.0, 4.0, 2.0], (T, 1)), np.zeros((T, 2)), np.ones(T, bool), np.zeros(2), True


def crossing(x, y0, vy, move_from=0):
    """A car heading +y at vy from step `move_from` (standing at y0 before)."""
    t = np.maximum(np.arange(T) - move_from, 0) * 0.1
    boxes = np.stack([np.full(T, x), y0 + vy * t, np.full(T, np.pi / 2), np.full(T, 4.0), np.full(T, 2.0)], -1)
    vel = np.zeros((T, 2))
    vel[move_from:, 1] = vy
    return boxes, vel, np.ones(T, bool), vel[0].copy() if move_from == 0 else np.zeros(2), True


def test_static_obstacle_ahead_is_frozen_visible():
    boxes, vel, valid, first_v, is_agent = scene(static_car(30.0))
    st = ego_states()
    t, a = C.first_collision(st, boxes, valid, first_v, is_agent)
    # the front bumper (rear axle + 4.049 m) reaches the car's rear face at x = 28: rear axle at 23.951 m,
    # i.e. step 24 (x = 24.0) is the first 10 Hz step that overlaps
    assert (t, a) == (24, 0)
    r = C.classify_collision(st[t], t, a, boxes, vel, valid, is_agent)
    assert r == {"agent": "agent", "moving": False, "distance0": 30.0, "class": "frozen"}


def test_crossing_agents_cv_other_and_later():
    st = ego_states()
    # crossing at x = 36 from y = -20 at 6 m/s: the car's box (x 35..37) meets the ego's y band while
    # |y| <= 3.15 m (t = 2.81 ... 3.86 s), and the ego's front bumper (rear axle + 4.049 m) reaches
    # x = 35 at t = 3.095 s: the first overlapping 10 Hz step is 31, which the car's t = 0 box (20 m to
    # the side) does not show and its constant-velocity forecast does
    boxes, vel, valid, first_v, is_agent = scene(crossing(36.0, -20.0, 6.0))
    t, a = C.first_collision(st, boxes, valid, first_v, is_agent)
    assert (t, a) == (31, 0)
    r = C.classify_collision(st[t], t, a, boxes, vel, valid, is_agent)
    assert r["class"] == "cv" and r["moving"] and r["distance0"] == pytest.approx(np.hypot(36, 20), rel=1e-6)
    # the same car standing at t = 0 and starting at step 5 at 7 m/s (y = 0 +- 3.15 at t = 2.9 ... 3.8 s):
    # neither its t = 0 box nor its zero t = 0 velocity shows it
    boxes, vel, valid, first_v, is_agent = scene(crossing(36.0, -20.0, 7.0, move_from=5))
    hit = C.first_collision(st, boxes, valid, first_v, is_agent)
    assert hit is not None
    r = C.classify_collision(st[hit[0]], hit[0], hit[1], boxes, vel, valid, is_agent)
    assert r["class"] == "other" and r["moving"]
    # an agent that is not there at t = 0
    boxes, vel, valid, first_v, is_agent = scene(static_car(30.0))
    valid[:5] = False
    r = C.classify_collision(st[24], 24, 0, boxes, vel, valid, is_agent)
    assert r["class"] == "later"


def test_no_collision_and_a_rear_end_is_not_at_fault():
    st = ego_states()
    boxes, vel, valid, first_v, is_agent = scene(static_car(30.0, y=5.0))  # beside the path
    assert C.first_collision(st, boxes, valid, first_v, is_agent) is None
    # a faster car running into the ego from behind (its front meets the ego's rear at t = 2.44 s, its
    # centre stays behind the ego's rear axle): not the ego's fault
    b = np.tile([-8.0, 0.0, 0.0, 4.0, 2.0], (T, 1))
    b[:, 0] += 12.0 * 0.1 * np.arange(T)
    v = np.tile([12.0, 0.0], (T, 1))
    boxes, vel, valid, first_v, is_agent = scene((b, v, np.ones(T, bool), np.array([12.0, 0.0]), True))
    ov, at_fault = C._overlap_at_fault(st, boxes[:41], valid[:41], first_v, is_agent)
    assert ov[25:].all() and not ov[:24].any() and not at_fault[ov].any()
    assert C.first_collision(st, boxes, valid, first_v, is_agent) is None
    # a car overlapping the ego from t = 0 (not the ego's fault: it is behind) and later passing through
    # it (its front overlap at steps 26+ would be at fault): the scorer ignores an agent after its first,
    # not-at-fault overlap, so nothing counts
    b = np.tile([-3.0, 0.0, 0.0, 4.0, 2.0], (T, 1))
    b[:, 0] += 12.0 * 0.1 * np.arange(T)
    boxes, vel, valid, first_v, is_agent = scene((b, v, np.ones(T, bool), np.array([12.0, 0.0]), True))
    ov, at_fault = C._overlap_at_fault(st, boxes[:41], valid[:41], first_v, is_agent)
    assert ov[0, 0] and not at_fault[0, 0] and (ov & at_fault)[26:, 0].all()
    assert C.first_collision(st, boxes, valid, first_v, is_agent) is None


def test_clearance_features_hand_values():
    st = np.stack([ego_states(), ego_states(speed=2.0)])  # [2, 41, 11]
    # a car standing 30 m ahead (static: true = frozen = cv) and a crossing one
    boxes, vel, valid, _, _ = scene(static_car(60.0), crossing(30.0, -20.0, 5.0))
    f = C.clearance_features(st, boxes, vel, valid)
    r_car = 0.5 * np.hypot(4.0, 2.0)
    # fast ego: its centre passes x = 30 (the crossing car's line) and reaches 41.461 m; the static car at
    # 60 m stays 60 - 41.461 - r - R away, the crossing car comes to its nearest at the crossing
    centre = st[..., 0] + 1.461
    static = np.min(60.0 - centre, axis=1) - r_car - M.EGO_RADIUS
    for k in range(2):
        t = np.arange(41) * 0.1
        cross_true = np.min(np.hypot(centre[k] - 30.0, -20.0 + 5.0 * t)) - r_car - M.EGO_RADIUS
        cross_frozen = np.min(np.hypot(centre[k] - 30.0, -20.0)) - r_car - M.EGO_RADIUS
        assert f["true"][k] == pytest.approx(min(static[k], cross_true), abs=1e-4)
        assert f["cv"][k] == pytest.approx(min(static[k], cross_true), abs=1e-4)  # constant velocity is exact here
        assert f["frozen"][k] == pytest.approx(min(static[k], cross_frozen), abs=1e-4)
    assert f["true"][0] < f["frozen"][0]  # the fast ego meets the crossing car; frozen at t = 0 it is 20 m off
    valid[:] = False
    assert np.all(C.clearance_features(st, boxes, vel, valid)["true"] == 1e3)


def test_format_report_lists_every_class():
    r = {"split": "val", "scenes": 2, "k": 4, "nc_fail_rate": 0.25, "within_scenes": 1,
         "collisions": {"agent static / frozen": 1, "agent moving / cv": 1},
         "auc_pooled": {"clearance true": 0.9}, "auc_within_scene": {"clearance true": 0.8}}
    text = C.format_report(r)
    assert "| agent static / frozen | 1 | 0.50 |" in text and "| clearance true | 0.900 | 0.800 |" in text
