"""What the candidates of a trained checkpoint collide with, and whether the scene at t = 0 showed it.

    python -m resad_jax.benchmarks.collisions --checkpoint W --split val [--k 8] [--data-root D] [--out F.json]

Plans every scene of the split (K candidates, as evaluate.py draws them), scores them with the jnp PDM
scorer, and for each candidate that fails NC finds the first step t (10 Hz) at which its simulated ego
box collides with a logged agent box at fault, counted as the scorer counts (`first_collision`;
`pdm.metrics._collision_terms` without the lateral-fault term that needs the map: a collision that only
a lateral fault makes at fault is reported "unfound").
Each collision is classified by the agent (agent / static object, moving = more than 1 m between t = 0
and t) and by what the t = 0 scene shows of it:

  frozen    the agent's box *as it stands at t = 0* overlaps the ego's box at t: a check of the
            candidate against the current-frame boxes (what the ranker's agent features see) finds it;
  cv        not frozen, but the box moved on at its t = 0 velocity for t steps does: a constant-velocity
            forecast finds it;
  later     the agent is not in the scene at t = 0 (it appears later);
  other     neither (the agent turns, brakes, or accelerates into the ego's path).

It also reports how well simple clearance features, computed with the *logged* (perfect) boxes,
separate the candidates that pass NC from those that fail it, beside the ranker's NC logit: the
minimum over t of the ego-agent centre distance minus both circumradii, with the agents at their true
positions at t ("true"), frozen at t = 0 ("frozen") and moved at constant velocity ("cv"); pooled ROC
AUC (`pdm.tables.auc`) and the within-scene AUC (the mean over scenes whose candidates both pass and
fail). The question it answers: is the ranker's NC head short of motion (agents entering the path
later) or of perception (the boxes it sees) (TRAINING.md, "Where the candidates collide").
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from resad_jax import checkpoint as ckpt_lib
from resad_jax import config as config_lib
from resad_jax.data import source as source_lib
from resad_jax.model.factory import default_model
from resad_jax.pdm import metrics as M
from resad_jax.pdm import score as pdm_score
from resad_jax.pdm.constants import EGO_REAR_AXLE_TO_CENTER, HEADING
from resad_jax.pdm.simulate import simulate_trajectories
from resad_jax.pdm.tables import auc

MOVING_M = 1.0  # an agent that moved more than this between t = 0 and the collision counts as moving
CLASSES = ("frozen", "cv", "later", "other")


def _overlap_at_fault(states, boxes, valid, first_velocity, is_agent):
    """Ego states [..., 11] against agent boxes [..., A, 5] (broadcast over the leading axes) ->
    (overlap, at fault) [..., A]; no lateral fault (`pdm.metrics._collision_terms`)."""
    st = jnp.asarray(states, jnp.float32)[..., None, :]
    unit = M.heading_unit(st[..., HEADING])
    boxes = jnp.asarray(boxes, jnp.float32)
    ov, af = M._collision_terms(st, unit, jnp.zeros(st.shape[:-1], bool), boxes, M.heading_unit(boxes[..., 2]),
                                jnp.asarray(valid, bool), jnp.asarray(first_velocity, jnp.float32),
                                jnp.asarray(is_agent, bool))
    return np.asarray(ov), np.asarray(af)


def first_collision(states, boxes, valid, first_velocity, is_agent):
    """The first (step t, agent a) at which the ego states [41, 11] collide at fault with an agent box
    (boxes [T >= 41, A, 5], valid [T, A] at 10 Hz from t = 0), counted as the scorer counts
    (`pdm.metrics.no_at_fault_collision`): every step from t = 0, and an agent whose first overlap is
    not the ego's fault is ignored from then on, so an agent counts iff its first overlap is at fault;
    None if none counts."""
    n = states.shape[0]
    ov, af = _overlap_at_fault(states, boxes[:n], valid[:n], first_velocity, is_agent)
    first = np.where(ov.any(0), np.argmax(ov, axis=0), n)  # [A] each agent's first overlapping step
    counts = (first < n) & af[np.minimum(first, n - 1), np.arange(ov.shape[1])]
    if not counts.any():
        return None
    a = int(np.argmin(np.where(counts, first, n)))
    return int(first[a]), a


def classify_collision(state_t, t: int, a: int, boxes, velocity, valid, is_agent) -> dict:
    """What the t = 0 scene shows of a collision of the ego state `state_t` [11] at step t with agent a:
    {"agent": "agent" | "object", "moving": bool, "class": one of CLASSES (module docstring),
    "distance0": the agent's distance from the ego at t = 0 (m)}."""
    moved = float(np.hypot(*(boxes[t, a, :2] - boxes[0, a, :2])))
    out = {"agent": "agent" if is_agent[a] else "object", "moving": moved > MOVING_M,
           "distance0": float(np.hypot(*boxes[0, a, :2]))}
    if not valid[0, a]:
        return dict(out, **{"class": "later"})
    frozen = boxes[0, a].copy()
    moved_cv = frozen.copy()
    moved_cv[:2] = moved_cv[:2] + velocity[0, a] * (t * 0.1)
    ov, _ = _overlap_at_fault(state_t, np.stack([frozen, moved_cv]), np.ones(2, bool), np.zeros((2, 2)), np.ones(2, bool))
    return dict(out, **{"class": "frozen" if ov[0] else ("cv" if ov[1] else "other")})


def clearance_features(states, boxes, velocity, valid) -> dict:
    """Per candidate, the minimum over the steps of the ego-agent clearance (centre distance minus the
    ego's and the agent's circumradius; 1e3 without agents) for agents at their logged positions
    ("true"), frozen at t = 0 ("frozen") and moved on at their t = 0 velocity ("cv"): states
    [K, 41, 11], boxes / velocity / valid [T, A, ...] -> {name: [K]}."""
    n = states.shape[1]
    h = states[..., HEADING]
    centre = states[..., :2] + EGO_REAR_AXLE_TO_CENTER * np.stack([np.cos(h), np.sin(h)], -1)  # [K, n, 2]
    radius = 0.5 * np.hypot(boxes[..., 3], boxes[..., 4])  # [T, A]
    steps = np.arange(n)[:, None, None] * 0.1
    positions = {"true": (boxes[:n, :, :2], radius[:n], valid[:n]),
                 "frozen": (np.broadcast_to(boxes[0, :, :2], (n,) + boxes.shape[1:2] + (2,)), radius[:1], valid[:1]),
                 "cv": (boxes[0, :, :2][None] + velocity[0][None] * steps, radius[:1], valid[:1])}
    out = {}
    for name, (xy, r, ok) in positions.items():
        d = np.linalg.norm(centre[:, :, None, :] - xy[None], axis=-1) - r[None] - M.EGO_RADIUS
        out[name] = np.where(np.broadcast_to(ok[None], d.shape), d, 1e3).min(axis=(1, 2))
    return out


def _within_scene_auc(scores, passed) -> tuple[float, int]:
    vals = [auc(s, p) for s, p in zip(scores, passed) if 0 < p.sum() < p.size]
    return (float(np.mean(vals)) if vals else float("nan")), len(vals)


def analyse(checkpoint, split: str, k: int = 8, data_root=None, seed: int = 0, batch_size: int = 8,
            progress: bool = True) -> dict:
    """The module docstring's tables for one checkpoint and split, as a dict."""
    config, variables, prnorm, _ = ckpt_lib.load_for_inference(checkpoint)
    if data_root:
        config = config_lib.override(config, "data.data_root", str(data_root))
    model = default_model(config)
    data = source_lib.NavsimSource(config, reference_versions=("v1",))

    @jax.jit
    def plan(variables, features, scoring, key):
        ctx, _ = model.encode(variables, features, train=False, key=None)
        out = model.plan_from_context(variables, ctx, key, num_modes=k, num_steps=config.evaluation.num_steps,
                                      prnorm=prnorm)
        sc = pdm_score.score_candidates(scoring, out["candidates"], "v1")
        states = jax.vmap(lambda c, s: simulate_trajectories(c, s.ego_state))(out["candidates"], scoring)
        return states, sc["nc"], out.get("logits", {}).get("nc")

    classes, nc_all, logit_all, feats = Counter(), [], [], {n: [] for n in ("true", "frozen", "cv")}
    key = jax.random.PRNGKey(seed)
    scenes = 0
    for bi, (batch, toks, mask) in enumerate(data.eval_batches(split, batch_size)):
        feat = {n: jnp.asarray(batch[n]) for n in ("camera", "lidar_bev", "ego_status")}
        states, nc, logit = jax.device_get(plan(variables, feat, batch["scoring"], jax.random.fold_in(key, bi)))
        scn = jax.device_get(batch["scoring"])
        for i in np.flatnonzero(mask):
            scenes += 1
            boxes, vel = np.asarray(scn.agent_boxes[i]), np.asarray(scn.agent_velocity[i])
            valid, is_agent = np.asarray(scn.agent_valid[i]), np.asarray(scn.agent_is_agent[i])
            first_v = np.asarray(scn.agent_first_velocity[i])
            nc_all.append(np.asarray(nc[i]))
            if logit is not None:
                logit_all.append(np.asarray(logit[i]))
            for n, v in clearance_features(np.asarray(states[i]), boxes, vel, valid).items():
                feats[n].append(v)
            for c in np.flatnonzero(np.asarray(nc[i]) < 1.0):
                hit = first_collision(np.asarray(states[i, c]), boxes, valid, first_v, is_agent)
                if hit is None:
                    classes["unfound"] += 1
                    continue
                r = classify_collision(np.asarray(states[i, c, hit[0]]), hit[0], hit[1], boxes, vel, valid, is_agent)
                classes[f"{r['agent']} {'moving' if r['moving'] else 'static'} / {r['class']}"] += 1
        if progress:
            sys.stderr.write(f"\r[collisions] {split}: {scenes} scenes   ")
    if progress:
        sys.stderr.write("\n")
    nc_all = np.asarray(nc_all)
    passed = nc_all > 0.5
    out = {"checkpoint": str(checkpoint), "split": split, "k": k, "scenes": scenes, "candidates": int(nc_all.size),
           "nc_fail_rate": float(1.0 - passed.mean()), "collisions": dict(classes.most_common()),
           "auc_pooled": {}, "auc_within_scene": {}}
    named = {f"clearance {n}": np.asarray(v) for n, v in feats.items()}
    if logit_all:
        named = {"ranker NC logit": np.asarray(logit_all), **named}
    for n, v in named.items():
        out["auc_pooled"][n] = auc(v.ravel(), passed.ravel())
        out["auc_within_scene"][n], out["within_scenes"] = _within_scene_auc(v, passed)
    return out


def format_report(r: dict) -> str:
    total = sum(r["collisions"].values())
    lines = [f"{r['split']}: {r['scenes']} scenes x {r['k']} candidates; {r['nc_fail_rate']:.3f} of them fail NC "
             f"({total} collisions)", "", "| collision (agent, moved > 1 m, what t = 0 shows) | count | share |",
             "|---|---|---|"]
    lines += [f"| {c} | {n} | {n / max(total, 1):.2f} |" for c, n in r["collisions"].items()]
    lines += ["", f"| NC pass / fail separated by | pooled AUC | within-scene AUC ({r.get('within_scenes', 0)} scenes) |",
              "|---|---|---|"]
    lines += [f"| {n} | {r['auc_pooled'][n]:.3f} | {r['auc_within_scene'][n]:.3f} |" for n in r["auc_pooled"]]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, help="a training workdir or an export")
    p.add_argument("--split", default="val")
    p.add_argument("--k", type=int, default=8, help="candidates per scene (K_infer)")
    p.add_argument("--data-root", default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="also write the report as JSON here (never overwritten)")
    a = p.parse_args(argv)
    if a.out and Path(a.out).exists():
        print(f"collisions: {a.out} exists; choose another --out", file=sys.stderr)
        return 2
    r = analyse(a.checkpoint, a.split, a.k, a.data_root, a.seed)
    print(format_report(r))
    if a.out:
        Path(a.out).write_text(json.dumps(r, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
