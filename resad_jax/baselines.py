"""Non-learned reference planners, scored by the same jnp PDM scorer as the model.

Every baseline reads only a `ScoringScene` (ego frame at t = 0) and returns `[8, 3]` ego-frame
rear-axle poses at t = 0.5 ... 4.0 s, the model's output format:

  stand_still                  all poses at the origin (heading 0).
  constant_velocity            the inertial reference (`resad_jax.residual.inertial_reference`,
                               paper eq. 3: (vx t, vy t)), heading along the velocity direction
                               (0 below 0.5 m/s). The reference ResAD's residuals are taken from.
  constant_velocity_heading    NAVSIM's `ConstantVelocityAgent`: the current speed |v| along the
                               current heading, heading held (x = |v| t, y = 0, heading 0).
                               On the synthetic data (vy = 0) it equals constant_velocity.
  expert                       the logged human future (`scene.human_trajectory`): the upper bound.
  pdm_closed                   the scorer's own PDM-Closed (`resad_jax.pdm.pdm_closed`), its 10 Hz
                               poses sampled at 0.5 s like any planner's output (so it is tracked
                               by the LQR like a candidate; its EP against itself is ~1, not exactly).

`score_baselines(scenes, version)` scores all five in one jitted program per batch of stacked scenes:
PDM-Closed runs once per scene and serves both as a candidate and as the EP reference. The learned
blind baseline (NAVSIM's ego-status MLP) is a config, `configs/ego_status_mlp.py`, trained by train.py.

`split_baselines(data_root, split, config)` scores a whole split and caches the per-scene rows in
`<data_root>/baselines_cache/<split>_<key>.json` (key: the split's log files' names, sizes and
mtimes, the scoring config and the scorer version), so evaluate.py prints them beside any model's
score at no cost after the first time. The command line is `python -m resad_jax.benchmarks.baselines`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from resad_jax import config as config_lib
from resad_jax.data import scoring as scoring_lib
from resad_jax.data.navsim import loader_from_config, read_log
from resad_jax.pdm.batch import stack_scenes
from resad_jax.pdm.pdm_closed import pdm_closed_poses
from resad_jax.pdm.score import cached_reference_poses, score_trajectories
from resad_jax.residual import inertial_reference

NAMES = ("stand_still", "constant_velocity", "constant_velocity_heading", "expert", "pdm_closed")
LABELS = {"stand_still": "stand still", "constant_velocity": "constant velocity (inertial reference)",
          "constant_velocity_heading": "constant velocity, heading held", "expert": "logged expert (GT)",
          "pdm_closed": "PDM-Closed"}
CACHE_VERSION = 1
MOVING_MPS = 0.5  # below this speed constant_velocity keeps heading 0 (atan2 of ~0 is noise)


def _times(num_poses: int = 8, interval_s: float = 0.5):
    return jnp.arange(1, num_poses + 1, dtype=jnp.float32) * interval_s


def stand_still(scene):
    return jnp.zeros((8, 3), jnp.float32)


def constant_velocity(scene):
    v = jnp.asarray(scene.ego_state[3:5], jnp.float32)
    xy = inertial_reference(v, _times())
    speed = jnp.hypot(v[0], v[1])
    h = jnp.where(speed > MOVING_MPS, jnp.arctan2(v[1], v[0]), 0.0)
    return jnp.concatenate([xy, jnp.broadcast_to(h, (8, 1))], -1).astype(jnp.float32)


def constant_velocity_heading(scene):
    v = jnp.asarray(scene.ego_state[3:5], jnp.float32)
    s = jnp.hypot(v[0], v[1]) * _times()
    return jnp.stack([s, jnp.zeros_like(s), jnp.zeros_like(s)], -1)


def expert(scene):
    return jnp.asarray(scene.human_trajectory, jnp.float32)


def pdm_closed_trajectory(reference_poses_10hz):
    """[41, 3] PDM-Closed poses (t = 0 ... 4 s, 10 Hz) -> [8, 3] at t = 0.5 ... 4.0 s."""
    return jnp.asarray(reference_poses_10hz, jnp.float32)[5::5]


def baseline_trajectories(scene, reference_poses_10hz):
    """[5, 8, 3] in NAMES order."""
    return jnp.stack([stand_still(scene), constant_velocity(scene), constant_velocity_heading(scene),
                      expert(scene), pdm_closed_trajectory(reference_poses_10hz)])


def score_scene(scene, version: str = "v1"):
    """Scores of the NAMES baselines in one scene: dict metric -> [5] (see score.score_trajectories)."""
    ref = cached_reference_poses(scene, version)  # from the scoring cache when the scene carries it
    if ref is None:
        ref = pdm_closed_poses(scene, version)
    trajs = baseline_trajectories(scene, ref)
    return score_trajectories(scene, trajs, version=version, pdm_closed_states=ref)


_score_batch = jax.jit(jax.vmap(score_scene, in_axes=(0, None)), static_argnames=("version",))


def score_baselines(scenes, version: str = "v1") -> dict:
    """Stacked ScoringScenes [B, ...] -> {metric: [B, 5]} (numpy float64), NAMES order on the last axis."""
    out = _score_batch(scenes, version)
    return {k: np.asarray(v, np.float64) for k, v in jax.device_get(out).items()}


# --------------------------------------------------------------------------
# A split: scoring scenes, the cache
# --------------------------------------------------------------------------


def scoring_scenes(data_root, split: str, config, tokens=None, references=True):
    """(tokens, iterator of host ScoringScenes) of a split: the one place that gets them here.

    The scene filter and loader are the evaluation's (`navsim.loader_from_config(config, split,
    train=False)`); the scenes come from the persistent scoring-scene cache
    (`data.scoring.scoring_scenes`: read from disk, built in parallel where missing)."""
    config = config_lib.override(config, "data.data_root", str(data_root))
    toks = list(loader_from_config(config, split, train=False).tokens if tokens is None else tokens)
    scenes = scoring_lib.scoring_scenes(config, split, toks, stack=False, progress=True, references=references)
    return toks, iter(scenes)


def _split_files(data_root: Path, split: str) -> list:
    logs = sorted((data_root / "navsim_logs" / split).glob("*.pkl"))
    files = [(p.name, p.stat().st_size, int(p.stat().st_mtime)) for p in logs]
    for f in sorted((data_root / "scene_filters").glob("*.yaml")):
        files.append((f.name, f.stat().st_size, int(f.stat().st_mtime)))
    return files


def cache_key(data_root, split: str, config, version: str) -> str:
    """Hash of the split's log files (name, size, mtime), the scene filters, the scoring config,
    the split's scene filter settings and the scorer version."""
    data_root = Path(data_root)
    d = config.data
    filt = {k: getattr(d, k) for k in ("train_scene_filter", "val_scene_filter", "test_scene_filter")
            if hasattr(d, k)}
    blob = json.dumps({"files": _split_files(data_root, split), "scoring": dataclasses.asdict(config.scoring),
                       "filters": filt, "version": version, "cache": CACHE_VERSION}, sort_keys=True, default=str)
    return hashlib.sha1(blob.encode()).hexdigest()[:16]


def cache_path(data_root, split: str, config, version: str, cache_dir=None) -> Path:
    folder = Path(cache_dir) if cache_dir else Path(data_root) / "baselines_cache"
    return folder / f"{split}_{version}_{cache_key(data_root, split, config, version)}.json"


def split_baselines(data_root, split: str, config, version: str = "v1", *, cache_dir=None, batch_size: int = 16,
                    use_cache: bool = True, progress: bool = False, scene_fn=None) -> dict:
    """Per-scene scores of every baseline on every scene of a split (cached on disk).

    scene_fn: optional `token -> ScoringScene` (e.g. evaluate's data source, whose scenes are already
    built); default :func:`scoring_scenes`.
    Returns dict(split, version, score_key, tokens [S], scores {name: {metric: [S]}}, summary {name:
    {metric: mean}}, scenes, seconds, cache (path), cached (bool)).
    """
    if version != config.scoring.version:
        config = config_lib.override(config, "scoring.version", version)
    path = cache_path(data_root, split, config, version, cache_dir)
    if use_cache and path.is_file():
        res = json.loads(path.read_text())
        res["cached"] = True
        return res
    t0 = time.perf_counter()
    toks, scenes = scoring_scenes(data_root, split, config, references=(version,))
    if scene_fn is not None:
        scenes = (scene_fn(t) for t in toks)
    per = {n: {} for n in NAMES}
    buf = []
    done = 0

    def flush(buf):
        n = len(buf)
        pad = buf + [buf[-1]] * (batch_size - n)  # one compiled shape
        sc = score_baselines(stack_scenes(pad), version)
        for m, v in sc.items():
            for j, name in enumerate(NAMES):
                per[name].setdefault(m, []).extend(v[:n, j].tolist())

    for s in scenes:
        buf.append(s)
        if len(buf) == batch_size:
            flush(buf)
            done += len(buf)
            buf = []
            if progress:
                sys.stderr.write(f"\r[baselines] {split}: {done}/{len(toks)} scenes {time.perf_counter() - t0:.0f}s")
    if buf:
        flush(buf)
    if progress:
        sys.stderr.write("\n")
    score_key = "pdms" if version == "v1" else "epdms"
    summary = {n: {m: float(np.nanmean(v)) for m, v in per[n].items()} for n in NAMES}
    res = {"split": split, "version": version, "score_key": score_key, "data_root": str(data_root),
           "tokens": toks, "scores": per, "summary": summary, "scenes": len(toks),
           "seconds": round(time.perf_counter() - t0, 2), "cache": str(path)}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(res))
    tmp.replace(path)
    res["cached"] = False
    return res


def subset_summary(res: dict, tokens) -> dict:
    """{name: {metric: mean}} of the baselines over `tokens` (a subset of the split, e.g. the scenes a
    model was scored on); raises KeyError naming a token the cache does not hold."""
    where = {t: i for i, t in enumerate(res["tokens"])}
    missing = [t for t in tokens if t not in where]
    if missing:
        raise KeyError(f"baselines of {res['split']!r} hold no scene {missing[0]!r} ({len(missing)} missing)")
    idx = np.array([where[t] for t in tokens], int)
    return {n: {m: float(np.nanmean(np.asarray(v, np.float64)[idx])) if len(idx) else float("nan")
                for m, v in res["scores"][n].items()} for n in NAMES}


def table_metrics(version: str):
    return ("nc", "dac", "ep", "ttc", "c") if version == "v1" else ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc")


def format_table(res: dict, model_row: dict | None = None, metrics=None, summary=None) -> str:
    """Plain-text table: one row per baseline (the model first when given), the score and every sub-metric."""
    key = res["score_key"]
    summary = summary or res["summary"]
    metrics = metrics or [m for m in table_metrics(res["version"]) if m in summary[NAMES[0]]]
    cols = [key] + list(metrics)
    lines = [f"{'planner':40s} " + " ".join(f"{c.upper():>6s}" for c in cols)]
    rows = ([("model: " + model_row.get("name", ""), model_row)] if model_row else []) + \
        [(LABELS[n], summary[n]) for n in NAMES]
    for label, r in rows:
        lines.append(f"{label[:40]:40s} " + " ".join(f"{r.get(c, float('nan')):6.3f}" for c in cols))
    return "\n".join(lines)


def bootstrap_mean_ci(values, n_boot: int = 2000, seed: int = 0, groups=None, alpha: float = 0.05, strata=None):
    """(mean, lo, hi): percentile bootstrap interval of the mean of `values` [S]. With `groups` [S]
    (e.g. log names) whole groups are resampled (cluster bootstrap: overlapping windows of one log
    are not independent); with `strata` [S] too (e.g. the log's scenario type, constant within a
    group) groups are resampled within each stratum, as a stratified split was drawn. For a paired
    difference pass values = a - b."""
    v = np.asarray(values, np.float64)
    rng = np.random.default_rng(seed)
    if groups is not None and strata is not None:
        g, st = np.asarray(groups), np.asarray(strata)
        uniq, first, inv = np.unique(g, return_index=True, return_inverse=True)
        sums = np.bincount(inv, weights=v, minlength=len(uniq))
        cnts = np.bincount(inv, minlength=len(uniq)).astype(np.float64)
        gst = st[first]
        tot_s = np.zeros(n_boot)
        tot_c = np.zeros(n_boot)
        for s_ in np.unique(gst):
            idx = np.flatnonzero(gst == s_)
            pick = idx[rng.integers(0, len(idx), size=(n_boot, len(idx)))]
            tot_s += sums[pick].sum(1)
            tot_c += cnts[pick].sum(1)
        means = tot_s / tot_c
    elif groups is None:
        idx = rng.integers(0, len(v), size=(n_boot, len(v)))
        means = v[idx].mean(1)
    else:
        g = np.asarray(groups)
        uniq, inv = np.unique(g, return_inverse=True)
        sums = np.bincount(inv, weights=v, minlength=len(uniq))
        cnts = np.bincount(inv, minlength=len(uniq)).astype(np.float64)
        pick = rng.integers(0, len(uniq), size=(n_boot, len(uniq)))
        means = sums[pick].sum(1) / cnts[pick].sum(1)
    lo, hi = np.quantile(means, [alpha / 2, 1 - alpha / 2])
    return float(v.mean()), float(lo), float(hi)


def scene_logs(data_root, tokens) -> list:
    """Log name of each token (from the log pickles' frames; '' when unknown)."""
    where = {}
    for p in sorted(Path(data_root).glob("navsim_logs/*/*.pkl")):
        for f in read_log(p):
            where[f["token"]] = p.stem
    return [where.get(t, "") for t in tokens]


def bootstrap_report(res: dict, data_root) -> str:
    """Mean and 95 % bootstrap intervals (resampling scenes, and whole logs) of every baseline's
    score, and of the paired differences between the baselines."""
    key = res["score_key"]
    logs = scene_logs(data_root, res["tokens"])
    scen = {}
    for mp in Path(data_root).glob("synthetic_meta/*/*.json"):
        scen[mp.stem] = json.loads(mp.read_text()).get("scenario", "")
    strata = [scen.get(lg, "") for lg in logs]
    lines = [f"95 % bootstrap intervals of the mean {key.upper()} ({res['scenes']} scenes, "
             f"{len(set(logs))} logs; 2000 resamples of scenes / of logs / of logs within scenario types):",
             f"{'planner':40s} {'mean':>7s} {'scenes':>17s} {'logs':>17s} {'logs|scenario':>17s}"]
    for n in NAMES:
        v = np.asarray(res["scores"][n][key], np.float64)
        m, lo, hi = bootstrap_mean_ci(v)
        _, lo2, hi2 = bootstrap_mean_ci(v, groups=logs)
        _, lo3, hi3 = bootstrap_mean_ci(v, groups=logs, strata=strata)
        lines.append(f"{LABELS[n][:40]:40s} {m:7.4f} [{lo:.4f}, {hi:.4f}] [{lo2:.4f}, {hi2:.4f}] [{lo3:.4f}, {hi3:.4f}]")
    lines.append("paired differences (row - column): half-widths of the 95 % interval (scenes / logs / logs|scenario):")
    for i, a in enumerate(NAMES):
        for b in NAMES[i + 1:]:
            d = np.asarray(res["scores"][a][key], np.float64) - np.asarray(res["scores"][b][key], np.float64)
            m, lo, hi = bootstrap_mean_ci(d, groups=logs)
            _, slo, shi = bootstrap_mean_ci(d)
            _, tlo, thi = bootstrap_mean_ci(d, groups=logs, strata=strata)
            lines.append(f"  {a} - {b}: {m:+.4f}  +- {(shi - slo) / 2:.4f} / {(hi - lo) / 2:.4f} / {(thi - tlo) / 2:.4f}")
    return "\n".join(lines)


if __name__ == "__main__":
    # The old command, `python -m resad_jax.baselines ...`, for one release. Only when run as a program
    # (never on import), so not an import edge of this module.
    import warnings

    from resad_jax.benchmarks.baselines import main

    warnings.warn("`python -m resad_jax.baselines` is now `python -m resad_jax.benchmarks.baselines`",
                  DeprecationWarning, stacklevel=1)
    sys.exit(main())
