"""`score_trajectories`: the NAVSIM PDM score of K candidate trajectories in one scene (jnp).

Pipeline (NAVSIM v1.1 `evaluate/pdm_score.py`): candidate poses -> 41 interpolated poses ->
LQR + kinematic bicycle simulation from the true initial state; the PDM-Closed reference is
simulated the same way and scored next to each candidate (it only normalises EP). Pure jnp,
jit-able, vmappable over scenes (stack `ScoringScene`s built with the same config).
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp

from resad_jax.pdm import metrics as M
from resad_jax.pdm.simulate import simulate_poses, simulate_trajectories

V1_KEYS = ("nc", "dac", "ep", "ttc", "c", "pdms")


def reference_poses(scene, version: str = "v1"):
    """PDM-Closed's 41 ego-frame poses `[41, 3]` (10 Hz, pose 0 = its own first state) for `scene`,
    from `resad_jax.pdm.pdm_closed.pdm_closed_poses(scene, version)` (ranked with the metrics of
    `version`)."""
    from resad_jax.pdm import pdm_closed

    return pdm_closed.pdm_closed_poses(scene, version)


def reference_states(scene, version: str = "v1"):
    """Simulated PDM-Closed reference states `[41, 11]` for `scene`: :func:`reference_poses`
    tracked with the same LQR + bicycle model as the candidates (NAVSIM simulates it as proposal 0)."""
    return simulate_poses(reference_poses(scene, version), scene.ego_state)


def _as_reference_states(scene, pdm_closed_states, version):
    if pdm_closed_states is None:
        return reference_states(scene, version)
    ref = jnp.asarray(pdm_closed_states, jnp.float32)
    if ref.shape[-1] == 3:  # poses at 10 Hz -> simulate (NAVSIM simulates proposal 0 too)
        return simulate_poses(ref, scene.ego_state)
    if ref.shape[-1] == 11:
        return ref
    raise ValueError(f"pdm_closed_states: expected [41, 3] poses or [41, 11] states, got shape {ref.shape}")


def evaluate_states_v1(scene, states):
    """All v1 per-proposal quantities for simulated states `[K, 41, 11]` (no EP normalisation).

    Returns dict of `[K]`: nc, dac, ddc, ttc, c, progress (raw, m).
    """
    coords = M.ego_coords(states)
    areas = M.ego_areas(scene, coords, rear_axle=states[..., :2])
    in_inter = areas["rear_in_intersection"]
    nc = M.no_at_fault_collision(scene, states, coords, areas)
    dac = M.drivable_area_compliance(areas)
    ddc = M.driving_direction_compliance(coords, areas)
    ttc = M.time_to_collision(scene, states, areas, in_inter)
    c = M.comfort_v1(states)
    progress = M.raw_progress(scene, coords)
    return dict(nc=nc, dac=dac, ddc=ddc, ttc=ttc, c=c, progress=progress)


def score_states_v1(scene, states, ref_states):
    """v1 scores of simulated candidate states `[K, 41, 11]` against simulated PDM-Closed states `[41, 11]`."""
    # One evaluation of [reference, candidates...] (NAVSIM scores PDM-Closed as proposal 0): a
    # separate K = 1 evaluation would pay every metric's fixed loop cost twice.
    both = evaluate_states_v1(scene, jnp.concatenate([jnp.asarray(ref_states, states.dtype)[None], states], 0))
    ref = {k: v[:1] for k, v in both.items()}
    cand = {k: v[1:] for k, v in both.items()}
    multiplier = cand["nc"] * cand["dac"]
    ref_mult = ref["nc"] * ref["dac"]
    ep = M.ego_progress_v1(cand["progress"], multiplier, ref["progress"], ref_mult)
    pdms = M.pdms_v1(cand["nc"], cand["dac"], ep, cand["ttc"], cand["c"])
    out = dict(nc=cand["nc"], dac=cand["dac"], ep=ep, ttc=cand["ttc"], c=cand["c"], pdms=pdms)
    out["ddc"] = cand["ddc"]
    out["progress"] = cand["progress"]
    return out


def score_trajectories(scene, trajectories, version: str = "v1", previous_trajectories=None,
                       pdm_closed_states=None, previous_mask=None):
    """PDM sub-scores of candidate trajectories in one scene.

    Args:
      scene: `ScoringScene` (ego frame at t = 0), built for `version` (agent presence differs).
      trajectories: `[K, 8, 3]` ego-frame rear-axle poses (x, y, heading) at t = 0.5 ... 4.0 s.
      version: "v1" (PDMS) or "v2" (EPDMS, computed by `resad_jax.pdm.metrics_v2.score_v2`).
      previous_trajectories: v2 only (EC): `[K, 8, 3]` in the frame of `scene.previous_ego`;
        `previous_mask` `[K]` bool says which candidates have one.
      pdm_closed_states: PDM-Closed reference, `[41, 3]` ego-frame poses at 10 Hz (e.g. the
        fixture's `pdm_closed.poses_10hz`; simulated here) or, v1 only, `[41, 11]` already
        simulated states; None: computed by :func:`reference_states` (PDM-Closed in jnp).
    Returns:
      v1: dict of `[K]` float32: nc, dac, ep, ttc, c, pdms (+ ddc, weight 0, and raw progress in m).
      v2: nc, dac, ddc, tlc, ep, ttc, lk, hc, ec, epdms.
    """
    trajectories = jnp.asarray(trajectories, jnp.float32)
    if trajectories.ndim != 3 or trajectories.shape[-2:] != (8, 3):
        raise ValueError(f"trajectories: expected [K, 8, 3], got shape {trajectories.shape}")
    if version == "v2":
        from resad_jax.pdm import metrics_v2

        ref = None
        if pdm_closed_states is not None:
            ref = jnp.asarray(pdm_closed_states, jnp.float32)
            if ref.shape[-1] != 3:
                raise ValueError(f"pdm_closed_states: v2 expects [41, 3] poses, got shape {ref.shape}")
        return metrics_v2.score_v2(scene, trajectories, previous_trajectories=previous_trajectories,
                                   previous_mask=previous_mask, reference_poses=ref)
    if version != "v1":
        raise ValueError(f"version: expected 'v1' or 'v2', got {version!r}")
    ref = _as_reference_states(scene, pdm_closed_states, version)
    states = simulate_trajectories(trajectories, scene.ego_state)
    return score_states_v1(scene, states, ref)


score_trajectories_jit = jax.jit(score_trajectories, static_argnames=("version",))
