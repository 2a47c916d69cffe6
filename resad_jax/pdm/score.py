"""`score_trajectories`: the NAVSIM PDM score of K candidate trajectories in one scene (jnp); the
v1 (PDMS) and v2 (EPDMS, :func:`score_v2`) aggregates over the sub-metrics of `metrics` /
`metrics_v2`, with PDM-Closed (`pdm_closed`) as the EP reference.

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
from resad_jax.pdm import pdm_closed
from resad_jax.pdm.metrics_v2 import (
    FILTERED,
    V2_KEYS,
    WEIGHTS,
    ego_progress_v2,
    history_comfort,
    simulate_previous,
    two_frame_extended_comfort,
    v2_submetrics,
)
from resad_jax.pdm.simulate import simulate_poses, simulate_trajectories

V1_KEYS = ("nc", "dac", "ep", "ttc", "c", "pdms")


def reference_poses(scene, version: str = "v1"):
    """PDM-Closed's 41 ego-frame poses `[41, 3]` (10 Hz, pose 0 = its own first state) for `scene`,
    from `resad_jax.pdm.pdm_closed.pdm_closed_poses(scene, version)` (ranked with the metrics of
    `version`)."""
    return pdm_closed.pdm_closed_poses(scene, version)


def reference_states(scene, version: str = "v1"):
    """Simulated PDM-Closed reference states `[41, 11]` for `scene`: :func:`reference_poses`
    tracked with the same LQR + bicycle model as the candidates (NAVSIM simulates it as proposal 0)."""
    return simulate_poses(reference_poses(scene, version), scene.ego_state)


def cached_reference_poses(scene, version: str):
    """The scene's cached PDM-Closed poses `[41, 3]` for `version` (`ScoringScene.pdm_closed`), or None."""
    refs = getattr(scene, "pdm_closed", None)
    return None if refs is None else refs.get(version)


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
      version: "v1" (PDMS) or "v2" (EPDMS, computed by :func:`score_v2`).
      previous_trajectories: v2 only (EC): `[K, 8, 3]` in the frame of `scene.previous_ego`;
        `previous_mask` `[K]` bool says which candidates have one.
      pdm_closed_states: PDM-Closed reference, `[41, 3]` ego-frame poses at 10 Hz (e.g. the
        fixture's `pdm_closed.poses_10hz`; simulated here) or, v1 only, `[41, 11]` already
        simulated states; None: the scene's cached poses (`scene.pdm_closed[version]`, see
        `resad_jax.data.scoring`) when it carries them, else computed by :func:`reference_states`
        (PDM-Closed in jnp, the largest part of a scoring program's compile).
    Returns:
      v1: dict of `[K]` float32: nc, dac, ep, ttc, c, pdms (+ ddc, weight 0, and raw progress in m).
      v2: nc, dac, ddc, tlc, ep, ttc, lk, hc, ec, epdms.
    """
    trajectories = jnp.asarray(trajectories, jnp.float32)
    if trajectories.ndim != 3 or trajectories.shape[-2:] != (8, 3):
        raise ValueError(f"trajectories: expected [K, 8, 3], got shape {trajectories.shape}")
    if pdm_closed_states is None:
        pdm_closed_states = cached_reference_poses(scene, version)
    if version == "v2":
        ref = None
        if pdm_closed_states is not None:
            ref = jnp.asarray(pdm_closed_states, jnp.float32)
            if ref.shape[-1] != 3:
                raise ValueError(f"pdm_closed_states: v2 expects [41, 3] poses, got shape {ref.shape}")
        return score_v2(scene, trajectories, previous_trajectories=previous_trajectories,
                        previous_mask=previous_mask, reference_poses=ref)
    if version != "v1":
        raise ValueError(f"version: expected 'v1' or 'v2', got {version!r}")
    ref = _as_reference_states(scene, pdm_closed_states, version)
    states = simulate_trajectories(trajectories, scene.ego_state)
    return score_states_v1(scene, states, ref)


# --------------------------------------------------------------------------
# v2 (EPDMS) aggregate
# --------------------------------------------------------------------------


def epdms(d):
    """EPDMS `[K]` from a dict of sub-metrics; EC NaN -> EC and its weight dropped (/ 14)."""
    mult = d["nc"] * d["dac"] * d["ddc"] * d["tlc"]
    base = WEIGHTS["ep"] * d["ep"] + WEIGHTS["ttc"] * d["ttc"] + WEIGHTS["lk"] * d["lk"] + WEIGHTS["hc"] * d["hc"]
    has_ec = ~jnp.isnan(d["ec"])
    with_ec = (base + WEIGHTS["ec"] * jnp.where(has_ec, d["ec"], 0.0)) / 16.0
    return mult * jnp.where(has_ec, with_ec, base / 14.0)


def human_penalty_filter(scene, metrics, human=None):
    """Sets every sub-metric in FILTERED on which the human trajectory scores 0 to 1 (only when
    `scene.has_human`). `human`: dict of the human's scalar sub-metrics (computed if None)."""
    if human is None:
        hs = simulate_trajectories(scene.human_trajectory[None], scene.ego_state)
        human = {k: v[0] for k, v in v2_submetrics(scene, hs).items()}
    out = dict(metrics)
    for k in FILTERED:
        out[k] = jnp.where(scene.has_human & (human[k] == 0.0), 1.0, metrics[k])
    return out, human


def score_v2(scene, trajectories, previous_trajectories=None, previous_mask=None, reference_poses=None,
             human_filter=True):
    """EPDMS sub-metrics of K candidates (NAVSIM v2.2, one-stage, non-reactive agents).

    Args:
      scene: `ScoringScene` built with version "v2".
      trajectories: `[K, 8, 3]` ego-frame rear-axle poses at 0.5 ... 4.0 s.
      previous_trajectories: optional `[K, 8, 3]` the same model's plans one frame earlier, in the
        frame of `scene.previous_ego`; without them EC is NaN.
      previous_mask: optional `[K]` bool, which candidates have a previous frame (EC NaN elsewhere).
      reference_poses: optional `[41, 3]` PDM-Closed poses (ego frame, 10 Hz); default: computed
        with :func:`resad_jax.pdm.pdm_closed.pdm_closed_poses` (v2 ranking).
      human_filter: apply the human penalty filter on scenes with a human trajectory (NAVSIM's
        default `human_penalty_filter: True`).
    Returns:
      dict of `[K]` float32: nc, dac, ddc, tlc, ep, ttc, lk, hc, ec (NaN without a previous frame),
      epdms. Pure jnp: jit-able and vmappable over (padded) scenes.
    """
    trajectories = jnp.asarray(trajectories, jnp.float32)
    K = trajectories.shape[0]
    if reference_poses is None:
        reference_poses = pdm_closed.pdm_closed_poses(scene, "v2")
    cand_states = simulate_trajectories(trajectories, scene.ego_state)  # [K, 41, 11]
    ref_states = simulate_poses(jnp.asarray(reference_poses, jnp.float32)[None], scene.ego_state)
    states = jnp.concatenate([ref_states, cand_states], axis=0)
    sub = v2_submetrics(scene, states)
    mult = sub["nc"] * sub["dac"] * sub["ddc"] * sub["tlc"]
    ep = ego_progress_v2(sub["progress"][1:], mult[1:], sub["progress"][0], mult[0])
    d = {k: sub[k][1:] for k in ("nc", "dac", "ddc", "tlc", "ttc", "lk")}
    d["ep"] = ep
    d["hc"] = history_comfort(scene, cand_states)
    if previous_trajectories is None:
        d["ec"] = jnp.full((K,), jnp.nan, jnp.float32)
    else:
        prev_states = simulate_previous(scene, jnp.asarray(previous_trajectories, jnp.float32))
        ec = two_frame_extended_comfort(cand_states, prev_states)
        if previous_mask is not None:
            ec = jnp.where(jnp.asarray(previous_mask), ec, jnp.nan)
        d["ec"] = ec
    if human_filter:
        d, _ = human_penalty_filter(scene, d)
    d["epdms"] = epdms(d)
    return {k: d[k] for k in V2_KEYS}


score_trajectories_jit = jax.jit(score_trajectories, static_argnames=("version",))


def score_candidates(scoring, candidates, version: str):
    """:func:`score_trajectories` over a batch of scenes: candidates `[B, K, 8, 3]` against a batched
    `ScoringScene` (`batch.stack_scenes`) -> dict of `[B, K]`. What the ranker targets, validation and
    evaluation call (training, evaluation and tests reach it as `resad_jax.pdm.score.score_candidates`,
    so a stand-in patched here replaces it everywhere)."""
    return jax.vmap(lambda s, c: score_trajectories(s, c, version=version))(scoring, candidates)
