"""What would the pick gain if the ranker knew a sub-score exactly, or checked its candidates against a
world model with the PDM scorer itself? A diagnostic on val (never test) of a trained workdir.

    python -m resad_jax.benchmarks.planner_lab build --config W/config.json --splits val --out lab.pkl
    python -m resad_jax.benchmarks.pick_ceiling --workdir W --data lab.pkl [--weight 1]

It draws the val candidates exactly as validation does (`training.build_validation_cache`), scores
them with the workdir's own ranker (the selection of `ranker.selection_score`), and prints one JSON row
per variant of the selection:

* ``exact_<m>``: the selection with head m's term ``w_m log sigmoid(s_m)`` replaced by
  ``w_m log max(target_m, 1e-3)`` (the candidate's true sub-score): what a perfect head m would buy, and
  ``exact_nc+ttc`` / ``exact_nc+dac+ep`` ... / ``exact_all`` for several at once (cumulative in the
  order of `pdm.tables.regret_by_metric`, multipliers first). A candidate that fails NC or DAC has EP 0
  (NAVSIM multiplies the raw progress by them) and fails TTC (a collision is a zero time to collision),
  so exact EP or TTC also reveal the collisions; ``exact_<m>_where_nc_dac_pass`` makes the head exact
  only on the candidates that pass NC and DAC (the others keep the ranker's selection);
* ``check_<world>``: the selection plus ``weight * (log NC' + log TTC')`` (floors 1e-3), NC' / TTC' the
  PDM scorer's no-collision and time-to-collision of the candidate in the val scene with its agents
  replaced by a world model (`with_agents`): ``detections`` (the body's agent head, p > 0.5, frozen at
  t = 0: what the planner could run at inference), ``logged_t0`` (the logged boxes at t = 0, frozen),
  ``logged_cv`` (those boxes moved at their logged t = 0 velocity: perfect state, constant-velocity
  forecast); the map, the fault rules and everything else are the scene's own. Each row gives its
  agreement with the true NC / TTC and the within-scene AUC against them (scenes whose candidates
  differ), beside the ranker head's.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from resad_jax import training
from resad_jax.benchmarks.planner_lab import MemorySource, load_data, restore_workdir
from resad_jax.model.factory import default_model
from resad_jax.model.ranker import ranker_metrics, selection_score
from resad_jax.pdm import score as pdm_score
from resad_jax.pdm.constants import ALL_TYPES, DT
from resad_jax.pdm.tables import V1_METRICS, auc
from resad_jax.training.state import inference_variables

FLOOR = 1e-3
CHECK_METRICS = ("nc", "ttc")
VEHICLE = ALL_TYPES.index("vehicle")  # the type a frozen world's boxes get


def with_agents(scene, boxes, valid, velocity=None, step_s: float = DT):
    """A stacked ScoringScene [S, ...] whose agents are `boxes` [S, A', 5] (ego frame at t = 0) with
    `valid` [S, A'] at every log step, frozen (`velocity` None: zero velocity, vehicles) or moved at
    `velocity` [S, A', 2] m/s (then the scene's own agent types, which requires A' = the scene's A).
    Padded or cut to the scene's A slots; nothing else of the scene changes."""
    s, t, a = np.shape(scene.agent_valid)
    boxes, valid = np.asarray(boxes, np.float32), np.asarray(valid, bool)
    if boxes.shape[:1] != (s,) or boxes.shape[-1] != 5 or valid.shape != boxes.shape[:2]:
        raise ValueError(f"with_agents: boxes {boxes.shape} / valid {valid.shape} for {s} scenes: expected "
                         "[S, A, 5] / [S, A]")
    if velocity is not None and boxes.shape[1] != a:
        raise ValueError(f"with_agents: moving agents keep the scene's types, so need its {a} slots, got {boxes.shape[1]}")
    pad = a - boxes.shape[1]
    if pad > 0:
        boxes = np.concatenate([boxes, np.zeros((s, pad, 5), np.float32)], 1)
        valid = np.concatenate([valid, np.zeros((s, pad), bool)], 1)
    boxes, valid = boxes[:, :a], valid[:, :a]
    vel = np.zeros((s, a, 2), np.float32) if velocity is None else np.asarray(velocity, np.float32)
    moved = np.repeat(boxes[:, None], t, 1)
    moved[..., :2] += vel[:, None] * (np.arange(t, dtype=np.float32) * step_s)[None, :, None, None]
    kinds = dict(agent_type=np.full((s, a), VEHICLE, np.int32), agent_is_agent=np.ones((s, a), bool)) if velocity is None \
        else dict(agent_type=np.asarray(scene.agent_type), agent_is_agent=np.asarray(scene.agent_is_agent))
    return dataclasses.replace(
        scene, agent_boxes=moved, agent_velocity=np.repeat(vel[:, None], t, 1), agent_valid=np.repeat(valid[:, None], t, 1),
        agent_first_velocity=vel, agent_first_heading=boxes[..., 2].copy(), agent_exists=valid,
        agent_overlaps_ego_at_start=np.zeros((s, a), bool), **kinds)


def exact_selection(logits: dict, targets: dict, config, exact) -> np.ndarray:
    """`ranker.selection_score` with the heads in `exact` scored by their true sub-scores: head m's
    ``w_m log sigmoid(s_m)`` becomes ``w_m log max(target_m, FLOOR)``."""
    sel = np.asarray(selection_score(logits, config), np.float64)
    for m in exact:
        if m not in ranker_metrics(config):
            raise ValueError(f"exact head {m!r}: the ranker has {ranker_metrics(config)}")
        w = getattr(config.ranker, f"weight_{m}")
        log_sig = -np.logaddexp(0.0, -np.asarray(logits[m], np.float64))
        sel = sel - w * log_sig + w * np.log(np.maximum(np.asarray(targets[m], np.float64), FLOOR))
    return sel


def within_scene_auc(values, target) -> tuple[float, int]:
    """Mean AUC of `values` [S, K] for target [S, K] bool over the scenes where it varies, and their count."""
    aucs = [auc(v, t) for v, t in zip(np.asarray(values), np.asarray(target, bool)) if 0 < t.sum() < len(t)]
    return (float(np.mean(aucs)) if aucs else float("nan")), len(aucs)


def ceiling(workdir, data, weight: float = 1.0, batch: int = 40) -> list[dict]:
    """The rows described in the module docstring, for `workdir` on the val split of `data` (a
    `planner_lab build` pickle)."""
    import jax
    import jax.numpy as jnp

    workdir = Path(workdir)
    config, state, meta = restore_workdir(workdir)
    if not config.ranker.enabled:
        raise ValueError(f"{workdir}: ranker.enabled is false; the ceiling varies the ranker's selection")
    if config.ranker.context != "perception":
        raise ValueError(f"{workdir}: ranker.context={config.ranker.context!r}: the detections world needs "
                         "the perception context's agent_states")
    model = default_model(config)
    variables = inference_variables(state)
    t0 = time.perf_counter()
    val = training.build_validation_cache(config, variables, state.prnorm, MemorySource(config, data), model)
    n = len(val["candidates"])
    print(f"[ceiling] {n} val scenes drawn in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    logits = {k: np.asarray(v) for k, v in jax.device_get(model.rank(  # all scenes at once, as validate_from_cache
        variables, jnp.asarray(val["candidates"]), jax.tree.map(jnp.asarray, val["context"]), train=False, key=None)).items()}
    score = np.asarray(val["score"], np.float64)
    targets = {m: np.asarray(v, np.float64) for m, v in val["targets"].items()}
    rows_idx = np.arange(n)

    def row(name, sel, **extra):
        out = {"variant": name, "pick": float(np.mean(score[rows_idx, np.argmax(sel, 1)])), **extra}
        print(json.dumps(out), flush=True)
        return out

    base = exact_selection(logits, targets, config, ())
    rows = [row("ranker", base, p_m=float(score.mean()), oracle=float(score.max(1).mean()), scenes=n,
                checkpoint_step=int(meta.get("step", -1)) if isinstance(meta, dict) else None)]
    metrics = [m for m in V1_METRICS if m in targets and m in logits]
    for m in metrics:
        rows.append(row(f"exact_{m}", exact_selection(logits, targets, config, (m,))))
    rows.append(row("exact_nc+ttc", exact_selection(logits, targets, config, CHECK_METRICS)))
    # EP is 0 and TTC fails wherever NC or DAC fail (NAVSIM multiplies the raw progress by them; a
    # collision is a zero time to collision), so an exact EP or TTC head also knows the collisions: the
    # cumulative rows in the regret split's order (multipliers first) and the heads made exact only on
    # the candidates that pass NC and DAC separate what each adds
    for i in range(2, len(metrics)):
        rows.append(row("exact_" + "+".join(metrics[:i + 1]), exact_selection(logits, targets, config, metrics[:i + 1])))
    rows.append(row("exact_all", exact_selection(logits, targets, config, metrics)))
    passing = (targets["nc"] * targets["dac"]) > 0
    for m in ("ep", "ttc"):
        if m in metrics:
            rows.append(row(f"exact_{m}_where_nc_dac_pass",
                            np.where(passing, exact_selection(logits, targets, config, (m,)), base)))
    head = {m: within_scene_auc(logits[m], targets[m] >= 0.5) for m in CHECK_METRICS}
    sc = data["val"]["scoring"]
    p_det = 1.0 / (1.0 + np.exp(-np.asarray(val["context"]["agent_logits"], np.float64)))
    worlds = {"detections": lambda: with_agents(sc, val["context"]["agent_states"], p_det > 0.5),
              "logged_t0": lambda: with_agents(sc, np.asarray(sc.agent_boxes)[:, 0], np.asarray(sc.agent_valid)[:, 0]),
              "logged_cv": lambda: with_agents(sc, np.asarray(sc.agent_boxes)[:, 0], np.asarray(sc.agent_valid)[:, 0],
                                               np.asarray(sc.agent_velocity)[:, 0])}
    fn = jax.jit(lambda s, c: pdm_score.score_candidates(s, c, config.evaluation.version))
    for name, make in worlds.items():
        scene = make()
        t0 = time.perf_counter()
        parts = [jax.device_get(fn(jax.tree.map(lambda x: jnp.asarray(x[i:i + batch]), scene),
                                   jnp.asarray(val["candidates"][i:i + batch], jnp.float32)))
                 for i in range(0, n, batch)]
        own = {m: np.concatenate([p[m] for p in parts]).astype(np.float64) for m in CHECK_METRICS}
        penalty = sum(np.log(np.maximum(own[m], FLOOR)) for m in CHECK_METRICS)
        extra = {"score_s": round(time.perf_counter() - t0, 1)}
        for m in CHECK_METRICS:
            truth = targets[m] >= 0.5
            extra[f"agree_{m}"] = float(np.mean((own[m] >= 0.5) == truth))
            ws, k = within_scene_auc(own[m] + 1e-6 * base, truth)  # ties broken by the ranker
            extra[f"within_scene_auc_{m}"] = [round(ws, 3), k]
            extra[f"ranker_head_within_scene_auc_{m}"] = [round(head[m][0], 3), head[m][1]]
        rows.append(row(f"check_{name}", base + weight * penalty, weight=weight, **extra))
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--workdir", required=True, help="a trained workdir (config.json, checkpoints)")
    p.add_argument("--data", required=True, help="a planner_lab build pickle with the val split")
    p.add_argument("--weight", type=float, default=1.0, help="weight of the self-check's log NC' + log TTC'")
    p.add_argument("--out", default=None, help="also write the rows to this JSON file (refuses to overwrite)")
    a = p.parse_args(argv)
    if a.out and Path(a.out).exists():
        raise SystemExit(f"{a.out} exists; choose another --out")
    data = load_data(a.data)
    if "val" not in data or "scoring" not in data["val"]:
        raise SystemExit(f"{a.data}: no val split with scoring scenes (planner_lab build --splits val)")
    rows = ceiling(a.workdir, data, a.weight)
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
