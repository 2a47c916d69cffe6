"""Statistics and expert PDM scores of a written synthetic dataset (`resad_jax.data.synthetic`).

Apart from the generator because they need jax (the constant-velocity reference of
`resad_jax.residual`, the jnp PDM scorer), while the generator stays numpy-only so that it can fork
its workers (`generator.generate`). `python -m resad_jax.data.synthetic --stats` prints them.
"""

from __future__ import annotations

import collections
import json
import math
from pathlib import Path

import numpy as np

from resad_jax.config import Config
from resad_jax.data.scoring import build_scoring_scene
from resad_jax.data.navsim import SceneFilter, SceneLoader, read_log
from resad_jax.data.scene import quaternion_yaw
from resad_jax.data.synthetic.world import TURN_LEFT, TURN_RIGHT
from resad_jax.geometry import absolute_to_relative_poses
from resad_jax.pdm.score import score_trajectories_jit
from resad_jax.residual import default_times, inertial_reference


BEHAVIOURS = ("red_light", "yield_pedestrian", "pass_obstacle", "cut_in", "lead_brake", "follow_cyclist",
              "turn_left", "turn_right", "lane_change", "yield_left_turn", "follow_vehicle", "curve",
              "start_from_stop", "stopped", "cruise")


def scene_behaviour(meta_frames: list, i: int) -> str:
    """Behaviour label of the scene whose current frame is `i`, from the tags of frames i..i+8 (the
    current frame and the 4 s future), by priority (BEHAVIOURS order)."""
    win = meta_frames[i: i + 9]
    tags = set()
    for f in win:
        tags.update(f["tags"])
    speeds = [f["speed"] for f in win]
    lab = set()
    if "red_light" in tags:
        lab.add("red_light")
    if "pedestrian" in tags:
        lab.add("yield_pedestrian")
    if any(f["lc_reason"] == "pass" for f in win) or "static" in tags:
        lab.add("pass_obstacle")
    if "cut_in" in tags:
        lab.add("cut_in")
    if "lead_brake" in tags:
        lab.add("lead_brake")
    if "cyclist" in tags:
        lab.add("follow_cyclist")
    if any(f["turn"] == TURN_LEFT for f in win):
        lab.add("turn_left")
    if any(f["turn"] == TURN_RIGHT for f in win):
        lab.add("turn_right")
    if any(f["lane_change"] for f in win):
        lab.add("lane_change")
    if "yield_left" in tags:
        lab.add("yield_left_turn")
    if "vehicle" in tags:
        lab.add("follow_vehicle")
    if any(abs(f["curvature"]) > 0.01 for f in win) or "curve" in tags:
        lab.add("curve")
    if speeds[0] < 0.5 and max(speeds) > 2.0:
        lab.add("start_from_stop")
    if max(speeds) < 0.5:
        lab.add("stopped")
    for b in BEHAVIOURS:
        if b in lab:
            return b
    return "cruise"


def format_stats(st: dict) -> str:
    lines = []
    for split, s in st.items():
        lines.append(f"== {split}: {s['logs']} logs, {s['scenes']} scenes")
        lines.append(f"  log scenarios: {s['log_scenarios']}")
        lines.append("  scene behaviours: " + ", ".join(f"{k} {v}" for k, v in s["behaviours"].items()))
        lines.append(f"  driving command: {s['driving_command']}")
        lines.append(f"  speed (m/s) histogram: {s['speed_hist']}  mean {s['speed_mean']:.2f}")
        lines.append(f"  4 s final residual vs constant velocity: mean {s['final_residual_mean']:.2f} m, "
                     f"median {s['final_residual_median']:.2f} m, "
                     f"> 1 m: {100 * s['final_residual_gt_1m']:.1f} %, > 3 m: {100 * s['final_residual_gt_3m']:.1f} %")
        if s.get("pdm"):
            q = s["pdm"]
            if q.get("scenes"):
                lines.append(f"  expert PDMS on {q['scenes']} scenes (EP reference: {q['ep_reference']}): mean "
                             f"{q['pdms_mean']:.3f}, >= 0.9: {100 * q['share_pdms_ge_0_9']:.1f} %, sub-score "
                             f"failures {q['failures']}" + (f", skipped {q['skipped']}: {q['errors']}"
                                                            if q["errors"] else ""))
                lines.append(f"    {'behaviour':18s} {'scenes':>6s} {'>=0.9':>6s} {'NC':>4s} {'DAC':>4s} {'TTC':>4s} "
                             f"{'C':>4s} {'lowEP':>5s}")
                for b, f in q["by_behaviour"].items():
                    lines.append(f"    {b:18s} {f['scenes']:6d} {f['ok']:6d} {f['nc']:4d} {f['dac']:4d} {f['ttc']:4d} "
                                 f"{f['c']:4d} {f['low_ep']:5d}")
            else:
                lines.append(f"  expert PDMS: no scene could be scored {q.get('errors')}")
    return "\n".join(lines)


def dataset_stats(out, splits=("train", "test")) -> dict:
    """Statistics of a written dataset (reads the log pickles and synthetic_meta)."""
    out = Path(out)
    res = {}
    times = default_times()
    for split in splits:
        logs = sorted((out / "navsim_logs" / split).glob("*.pkl"))
        if not logs:
            continue
        beh = collections.Counter()
        cmd = collections.Counter()
        speeds, finals = [], []
        scen = collections.Counter()
        n = 0
        for lp in logs:
            frames = read_log(lp)
            meta = json.loads((out / "synthetic_meta" / split / f"{lp.stem}.json").read_text())
            scen[meta["scenario"]] += 1
            poses = np.array([[f["ego2global_translation"][0], f["ego2global_translation"][1],
                               quaternion_yaw(f["ego2global_rotation"])] for f in frames])
            for i in range(3, len(frames) - 10):
                n += 1
                beh[scene_behaviour(meta["frames"], i)] += 1
                cmd[("left", "forward", "right", "unknown")[int(np.argmax(frames[i]["driving_command"]))]] += 1
                vx, vy = frames[i]["ego_dynamic_state"][:2]
                speeds.append(math.hypot(vx, vy))
                traj = absolute_to_relative_poses(poses[i], poses[i + 1: i + 9])
                ref = inertial_reference(np.array([vx, vy]), times)
                finals.append(float(np.linalg.norm(traj[-1, :2] - ref[-1])))
        speeds = np.array(speeds)
        finals = np.array(finals)
        edges = [0, 0.5, 3, 6, 9, 12, 100]
        hist = np.histogram(speeds, bins=edges)[0]
        res[split] = dict(
            logs=len(logs), scenes=n, log_scenarios=dict(scen), behaviours=dict(beh.most_common()),
            driving_command=dict(cmd),
            speed_hist={f"{edges[j]}-{edges[j + 1]}": int(hist[j]) for j in range(len(hist))},
            speed_mean=float(speeds.mean()) if n else 0.0,
            final_residual_mean=float(finals.mean()) if n else 0.0,
            final_residual_median=float(np.median(finals)) if n else 0.0,
            final_residual_gt_1m=float((finals > 1.0).mean()) if n else 0.0,
            final_residual_gt_3m=float((finals > 3.0).mean()) if n else 0.0)
    return res


PDMS_OK = 0.9
EP_FAIL = 0.76  # with NC = DAC = TTC = C = 1, PDMS >= 0.9 <=> EP >= 0.76 ((7 + 5 EP) / 12)


def expert_pdm_scores(out, split: str, max_scenes: int = 40, rows_out: bool = False) -> dict:
    """PDM v1 scores of the logged expert trajectories on up to `max_scenes` evenly spaced scenes.

    Scenes are read like any NAVSIM split (`SceneLoader` -> `features.build_scoring_scene`) and the
    logged (human) future is scored with the project's scorer (`resad_jax.pdm.score`, PDM-Closed in
    jnp as the EP reference). Returns dict(scenes, pdms_mean, share_pdms_ge_0_9, failures {nc, dac,
    ttc, c: scenes with that sub-score < 1, low_ep: scenes failing 0.9 only through EP < 0.76},
    by_behaviour {behaviour: dict(scenes, ok, nc, dac, ttc, c, low_ep)} (behaviour from
    `synthetic_meta`, `scene_behaviour`), errors (scenes the scorer's padded sizes cannot hold) and,
    with `rows_out`, the per-scene rows (token, log, frame, behaviour, sub-scores, progress)."""
    out = Path(out)
    cfg = Config()
    ld = SceneLoader(out, split, SceneFilter(frame_interval=1))
    toks = ld.tokens
    if not toks:
        return {}
    where = {}
    for mp_ in sorted((out / "synthetic_meta" / split).glob("*.json")):
        m = json.loads(mp_.read_text())
        for i, f in enumerate(m["frames"]):
            where[f["token"]] = (m, i)
    pick = sorted(set(np.linspace(0, len(toks) - 1, min(max_scenes, len(toks))).round().astype(int).tolist()))
    rows, errors = [], []
    for i in pick:
        sc = ld.load(toks[i])
        try:
            ss = build_scoring_scene(sc, cfg)
        except Exception as e:  # noqa: BLE001 - report, do not stop the stats
            errors.append(f"{toks[i]}: {e}")
            continue
        traj = np.asarray(sc.get_future_trajectory(8), np.float32)
        d = score_trajectories_jit(ss, traj[None], version="v1")
        r = {k: float(np.asarray(d[k])[0]) for k in ("nc", "dac", "ttc", "c", "ep", "pdms", "progress")}
        m, fi = where.get(toks[i], (None, None))
        r.update(token=toks[i], log=m["log_name"] if m else None, frame=fi, scenario=m["scenario"] if m else None,
                 behaviour=scene_behaviour(m["frames"], fi) if m else "unknown")
        rows.append(r)
    if not rows:
        return dict(scenes=0, errors=errors[:5])
    p = np.array([r["pdms"] for r in rows])

    def breakdown(rs):
        return dict(scenes=len(rs), ok=sum(r["pdms"] >= PDMS_OK for r in rs),
                    **{k: sum(r[k] < 1.0 for r in rs) for k in ("nc", "dac", "ttc", "c")},
                    low_ep=sum(r["pdms"] < PDMS_OK and min(r["nc"], r["dac"], r["ttc"], r["c"]) == 1.0 for r in rs))

    by_b = collections.defaultdict(list)
    for r in rows:
        by_b[r["behaviour"]].append(r)
    res = dict(scenes=len(rows), ep_reference="pdm_closed", pdms_mean=float(p.mean()),
               share_pdms_ge_0_9=float((p >= PDMS_OK).mean()),
               failures={k: v for k, v in breakdown(rows).items() if k not in ("scenes", "ok")},
               by_behaviour={b: breakdown(by_b[b]) for b in sorted(by_b, key=lambda b: -len(by_b[b]))},
               skipped=len(errors), errors=errors[:5])
    if rows_out:
        res["rows"] = rows
    return res
