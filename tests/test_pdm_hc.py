"""v2 history comfort (HC) against NAVSIM v2.2's rule.

NAVSIM (navsim/planning/simulation/planner/pdm_planner/scoring/pdm_scorer.py,
`PDMScorer._calculate_history_comfort`): the metric cache's `past_human_trajectory` (the ego states of
frames -3 .. 0, 2 Hz, `metric_cache_processor.compute_metric_cache`) is sampled at
`np.arange(start_us, end_us, 100_000)[:-1]` (t = -1.5 ... -0.2 s: 14 states, interpolated EgoStates
with zero angular velocity / acceleration), put in front of the 41 simulated states, and the whole
sequence goes to `pdm_comfort_metrics.ego_is_comfortable` with time stamps 0, 0.1, ... (as if evenly
spaced: the 0.2 s step from -0.2 to 0.0 counts as 0.1 s). There: lon / lat acceleration at the box
centre (`state_array_to_center_state_array`), Savitzky-Golay window 8 (poly 2); jerk = derivative
(window 15) of the window-8 acceleration (magnitude jerk on the rear-axle |a|, lon jerk on the centre
a_x); yaw rate / yaw acceleration: derivative 1 / 2 (poly 2 / 3) of the phase-unwrapped heading with
window 5 (`_approximate_derivatives`' default; the passed window is not forwarded); every signal
rounded to 8 decimals; strict bounds.

* `official_history_comfort` below is a float64 numpy statement of that code; our jnp HC equals it on
  perturbed candidates (speed scale, growing lateral offset, heading change) of the navsim_mini scenes.
* Hand-derived: a steady turn of yaw rate w (heading w t in the history and the simulation, nothing
  else moving) is within every bound, but the dropped -0.1 s sample makes the heading jump by 2 w dt in
  one step (w dt more than elsewhere); the window-5 second-derivative filter [2, -1, -2, -1, 2] / (7 dt^2)
  turns that extra w dt into a yaw-acceleration peak of 2 w / (7 dt) = 20 w / 7 rad/s^2 and the
  first-derivative filter [-2, -1, 0, 1, 2] / (10 dt) into a yaw-rate peak of 1.3 w (dt = 0.1): HC is 0
  for w = 0.7 (2.0 > 1.93) and 1 for w = 0.6 (1.71); with the -0.1 s sample kept (15 history states)
  both pass.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.signal import savgol_filter

from resad_jax.pdm import metrics_v2 as M2
from resad_jax.pdm import simulate as SIM
from resad_jax.pdm.build import scene_from_json
from resad_jax.pdm.constants import EGO_REAR_AXLE_TO_CENTER

AX, AY, HEADING, ANG_VEL, ANG_ACC = 5, 6, 2, 9, 10


def official_history_comfort(history, states):
    """NAVSIM v2.2 HC of `states [K, T, 11]` after `history [H, 11]` (float64; see the module docstring)."""
    K = states.shape[0]
    x = np.concatenate([np.broadcast_to(history, (K,) + history.shape), states], axis=1).astype(np.float64)
    T = x.shape[1]
    ax, ay, w, wd, h = x[..., AX], x[..., AY], x[..., ANG_VEL], x[..., ANG_ACC], x[..., HEADING]
    d = EGO_REAR_AXLE_TO_CENTER
    cax, cay = ax + d * w**2 + d * wd, ay  # get_acceleration_shifted, displacement (d, 0)

    def sg(v, window, poly, deriv=0):
        return savgol_filter(v, polyorder=poly, window_length=min(window, T), deriv=deriv, delta=0.1, axis=-1)

    acc = lambda v: np.round(sg(v, 8, 2), 8)
    adj = np.zeros_like(h)
    adj[..., 1:] = np.cumsum(np.round(np.diff(h, axis=-1) / (2 * np.pi)), axis=-1)
    hu = h - 2 * np.pi * adj
    within = lambda m, lo, hi: np.all((m > lo) & (m < hi), axis=-1)
    ok = (within(acc(cax), -4.05, 2.40) & within(acc(cay), -4.89, 4.89)
          & within(np.round(sg(acc(np.hypot(ax, ay)), 15, 2, 1), 8), -8.37, 8.37)
          & within(np.round(sg(acc(cax), 15, 2, 1), 8), -4.13, 4.13)
          & within(np.round(sg(hu, 5, 3, 2), 8), -1.93, 1.93) & within(np.round(sg(hu, 5, 2, 1), 8), -0.95, 0.95))
    return ok.astype(np.float64)


def _perturbed(rng, human, K):
    t = np.arange(1, 9) * 0.5
    out = []
    for k in range(K):
        p = human.astype(np.float64).copy()
        if k % 3 == 0:  # speed scale
            p[:, :2] *= rng.uniform(0.3, 1.8)
        elif k % 3 == 1:  # growing lateral offset
            off = rng.uniform(-1.5, 1.5) * (t / 4.0) ** rng.uniform(1, 2.5)
            p[:, 0] -= np.sin(p[:, 2]) * off
            p[:, 1] += np.cos(p[:, 2]) * off
        else:  # heading change
            dh = rng.uniform(-0.6, 0.6) * t / 4.0
            x, y = p[:, 0].copy(), p[:, 1].copy()
            p[:, 0], p[:, 1], p[:, 2] = np.cos(dh) * x - np.sin(dh) * y, np.sin(dh) * x + np.cos(dh) * y, p[:, 2] + dh
        out.append(p)
    return np.stack(out).astype(np.float32)


def test_hc_equals_official_rule_on_perturbed_candidates(fixtures_dir):
    from resad_jax.data import features as F
    from resad_jax.data.navsim import SceneFilter, SceneLoader

    loader = SceneLoader(fixtures_dir / "navsim_mini" / "dataset", "test", SceneFilter(frame_interval=1))
    rng = np.random.default_rng(0)
    hc = jax.jit(M2.history_comfort)
    sim = jax.jit(SIM.simulate_trajectories)
    zeros = ones = 0
    for tok in loader.tokens[::5]:
        d = F.scene_to_json_dict(loader.load(tok))
        scene = scene_from_json(d, version="v2")
        states = sim(jnp.asarray(_perturbed(rng, np.asarray(d["human_trajectory"]), 60)), scene.ego_state)
        ours = np.asarray(hc(scene, states))
        want = official_history_comfort(np.asarray(scene.ego_history_10hz)[:14], np.asarray(states))
        np.testing.assert_array_equal(ours, want, err_msg=tok)
        zeros, ones = zeros + int((want == 0).sum()), ones + int((want == 1).sum())
    assert zeros > 0 and ones > 0  # both outcomes are exercised


def _steady_turn(w, history_steps):
    """History (t = -1.5 s onwards, `history_steps` states at 0.1 s) and 41 simulated states of a
    steady turn: heading w t, everything else 0 (so only the yaw signals can fail)."""
    hist = np.zeros((history_steps, 11))
    hist[:, HEADING] = w * (-1.5 + 0.1 * np.arange(history_steps))
    sim = np.zeros((1, 41, 11))
    sim[0, :, HEADING] = w * 0.1 * np.arange(41)
    return hist, sim


@pytest.mark.parametrize("w, want", [(0.6, 1.0), (0.7, 0.0)])
def test_hc_history_gap_hand_derived(fixtures_dir, w, want):
    scene = scene_from_json(fixtures_dir / "pdm_reference" / "scenarios" / "pub_000_straight.json", version="v2")
    hist, sim = _steady_turn(w, 14)
    h10 = np.zeros((16, 11))
    h10[:14] = hist
    scene = dataclasses.replace(scene, ego_history_10hz=jnp.asarray(h10, jnp.float32))
    states = jnp.asarray(sim, jnp.float32)
    assert float(M2.history_comfort(scene, states)[0]) == want
    assert official_history_comfort(hist, sim)[0] == want
    # the yaw-acceleration peak is the hand-derived 20 w / 7 (the jump of 2 w dt at the -0.2 s -> 0 s step)
    padded = jnp.concatenate([jnp.asarray(hist, jnp.float32)[None], states], axis=1)
    sig = M2.history_comfort_signals(padded)
    np.testing.assert_allclose(float(jnp.max(jnp.abs(sig["yaw_accel"]))), 20 * w / 7, rtol=1e-4)
    np.testing.assert_allclose(float(jnp.max(jnp.abs(sig["yaw_rate"]))), 1.3 * w, rtol=1e-4)
    # with the -0.1 s sample kept (no gap) the same turn is comfortable: the dropped sample is the rule
    hist15, sim15 = _steady_turn(w, 15)
    assert official_history_comfort(hist15, sim15)[0] == 1.0
