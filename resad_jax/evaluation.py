"""Evaluation: plan every scene of a split, score it with the jnp PDM scorer, write tables and pictures.

`evaluate.py` calls :func:`main`; training's periodic validation calls :func:`validate`.

Per batch one jitted program encodes, samples K candidates (DDIM), ranks them, and scores *all* K
candidates with the PDM scorer (vmapped over the batch). The pick's sub-scores are read at the
ranker's index; P_m (the paper's mean PDMS over the multimodal candidates) is the mean over all K.

The K_infer sweep draws K_max = max(k_sweep) candidates once and, for every k, ranks only the first
k (the ranker scores candidates independently and the imitation log-softmax only shifts by a
constant per subset, so the argmax over the first k equals ranking a k-candidate draw). Candidates
are i.i.d. over modes (IRP and noise), so the first k of K_max are a k-sample draw.

Outputs in `--out O`:
  O/scenes.csv        per-scene sub-metrics and score of the pick (resad_jax.pdm.tables format)
  O/summary.json      score (PDMS or EPDMS), every sub-metric, P_m, scene count, version, config hash
  O/k_sweep.csv/.png  with --k-sweep
  O/render/<token>_bev.png, <token>_front.png   with --render N
Existing files are not overwritten unless --overwrite. A split with scenes that could not be
planned or scored is refused unless --allow-incomplete.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from resad_jax import compile_cache
from resad_jax import config as config_lib

SCORE_NAME = {"v1": "PDMS", "v2": "EPDMS"}
SCORE_KEY = {"v1": "pdms", "v2": "epdms"}


class IncompleteSplitError(RuntimeError):
    """Fewer scenes were scored than the split holds (and --allow-incomplete was not given)."""


# --------------------------------------------------------------------------
# Loading a checkpoint for inference
# --------------------------------------------------------------------------


def _abstract_variables(config, model):
    return jax.eval_shape(lambda k: model.init(config, k), jax.random.PRNGKey(0))


def _prnorm_target(config):
    from resad_jax.residual import PRNormStats

    t = config.model.num_poses
    z = jax.ShapeDtypeStruct((t, 2), jnp.float32)
    return PRNormStats(r_min=z, r_max=z, gamma=float(config.residual.gamma), eps=float(config.residual.eps))


def load_for_inference(path, model_factory=None):
    """(config, variables {"params", "batch_stats"}, prnorm, info) from an export or a training workdir.

    A workdir gives its best checkpoint (highest validation score) or else its latest. Restores are
    strict: a checkpoint that does not match the model built from its config raises
    CheckpointMismatchError listing the missing / unexpected / mismatched keys.
    """
    from resad_jax import checkpoint as ckpt_lib
    from resad_jax import training

    path = Path(path)
    if ckpt_lib.is_export(path):
        config = config_lib.from_json((path / "config.json").read_text())
        model = (model_factory or training.default_model)(config)
        abstract = _abstract_variables(config, model)
        target = {"params": abstract["params"], "batch_stats": abstract.get("batch_stats") or {},
                  "prnorm": _prnorm_target(config)}
        _, tree, info = ckpt_lib.load_export(path, target)
        info = dict(info, source="export", path=str(path))
        return config, {"params": tree["params"], "batch_stats": tree["batch_stats"]}, tree["prnorm"], info
    if (path / "config.json").is_file() and ((path / "checkpoints").is_dir() or (path / "best").is_dir()):
        config = config_lib.from_json((path / "config.json").read_text())
        model = (model_factory or training.default_model)(config)
        target = _abstract_train_state(config, model)
        mgr = ckpt_lib.CheckpointManager(path, max(config.training.keep_checkpoints, 1))
        try:
            best = mgr.best_step() is not None
            state, _, meta = mgr.restore(target, best=best)
        finally:
            mgr.close()
        info = dict(meta, source="workdir-best" if best else "workdir-latest", path=str(path),
                    code_version=ckpt_lib.code_version(), config_hash=config_lib.config_hash(config))
        return config, {"params": state.params, "batch_stats": state.batch_stats}, state.prnorm, info
    raise FileNotFoundError(f"{path}: neither an exported checkpoint (export.json, variables/, config.json) "
                            f"nor a training workdir (config.json + checkpoints/)")


def _abstract_train_state(config, model):
    from resad_jax import training

    plan = training.make_step_plan(config, 1)

    def build(k):
        state, _ = training.create_train_state(config, _zeros_prnorm(config), plan, model, key=k)
        return state

    return jax.eval_shape(build, jax.random.PRNGKey(0))


def _zeros_prnorm(config):
    from resad_jax.residual import PRNormStats

    t = config.model.num_poses
    return PRNormStats(r_min=jnp.zeros((t, 2)), r_max=jnp.ones((t, 2)), gamma=float(config.residual.gamma),
                       eps=float(config.residual.eps))


# --------------------------------------------------------------------------
# Plan + score
# --------------------------------------------------------------------------


def make_plan_and_score(config, model, num_modes: int, num_steps: int, version: str):
    """jit((variables, features, scoring, prnorm, key) -> (plan outputs, candidate scores dict [B, K]))."""
    from resad_jax.training import score_candidates

    def fn(variables, features, scoring, prnorm, key):
        ctx, _ = model.encode(variables, features, train=False, key=None)
        out = model.plan_from_context(variables, ctx, key, num_modes=num_modes, num_steps=num_steps, prnorm=prnorm)
        scores = score_candidates(scoring, out["candidates"], version)
        keep = {k: out[k] for k in ("trajectory", "index", "scores", "candidates", "references") if k in out}
        return keep, scores

    return jax.jit(fn)


def _features(batch):
    return {k: jnp.asarray(batch[k]) for k in ("camera", "lidar_bev", "ego_status")}


def run_split(config, variables, prnorm, data, split: str, *, model, num_modes: int, num_steps: int,
              version: str, batch_size: int, max_scenes: int = 0, seed: int = 0, keep_candidates: int = 0,
              process_index=None, process_count=None, progress: bool = False):
    """Plans and scores every scene of (this process's share of) `split`.

    Returns dict(tokens [S], picked {metric: [S]}, cand_score [S, K] (PDMS/EPDMS of every
    candidate), sel_score [S, K] (ranker selection scores), kept (first `keep_candidates` scenes'
    candidates / references / scores / index / ground truth / scoring scene), failed [tokens]).
    """
    fn = make_plan_and_score(config, model, num_modes, num_steps, version)
    key = jax.random.PRNGKey(seed)
    tokens, picked, cand, sel, kept, failed = [], {}, [], [], [], []
    score_key = SCORE_KEY[version]
    t0 = time.perf_counter()
    for bi, (batch, toks, mask) in enumerate(data.eval_batches(split, batch_size, max_scenes, process_index,
                                                                process_count)):
        out, sc = fn(variables, _features(batch), batch["scoring"], prnorm, jax.random.fold_in(key, bi))
        out, sc = jax.device_get((out, sc))
        idx = np.asarray(out["index"])
        for i, tok in enumerate(toks):
            if not mask[i]:
                continue
            if not np.all(np.isfinite(np.asarray(sc[score_key])[i])):
                failed.append(tok)
            tokens.append(tok)
            for k, v in sc.items():
                picked.setdefault(k, []).append(np.asarray(v)[i].astype(np.float64))
            cand.append(np.asarray(sc[score_key][i], np.float64))
            sel.append(np.asarray(out["scores"][i], np.float64))
            if len(kept) < keep_candidates:
                kept.append({"token": tok, "candidates": out["candidates"][i], "references": out.get("references")[i]
                             if "references" in out else None, "scores": out["scores"][i], "index": int(idx[i]),
                             "ground_truth": np.asarray(batch["trajectory"][i]),
                             "scoring": jax.tree.map(lambda x: np.asarray(x)[i], batch["scoring"])})
        if progress:
            rate = len(tokens) / max(time.perf_counter() - t0, 1e-9)
            sys.stderr.write(f"\r[evaluate] {split}: {len(tokens)} scenes, {rate:.1f} scenes/s  ")
    if progress:
        sys.stderr.write("\n")
    cand_all = {k: np.asarray(v) for k, v in picked.items()}  # [S, K] per metric
    sel = np.asarray(sel)
    return {"tokens": tokens, "picked": pick_metrics(cand_all, sel, sel.shape[1] if sel.size else 1),
            "cand_all": cand_all, "cand_score": np.asarray(cand), "sel_score": sel, "kept": kept, "failed": failed}


def pick_metrics(cand_all: dict, sel_score: np.ndarray, k: int) -> dict:
    """Sub-metrics [S] of the ranker's pick among the first k candidates."""
    if sel_score.size == 0:
        return {m: np.zeros((0,)) for m in cand_all}
    idx = np.argmax(sel_score[:, :k], axis=1)
    return {m: v[np.arange(len(idx)), idx] for m, v in cand_all.items()}


def k_sweep_table(cand_score: np.ndarray, sel_score: np.ndarray, ks) -> list[dict]:
    """Per k: mean score of the ranker's pick among the first k candidates, and P_m over them."""
    rows = []
    kmax = cand_score.shape[1]
    for k in ks:
        if k > kmax:
            raise ValueError(f"k_sweep value {k} exceeds the {kmax} candidates drawn")
        idx = np.argmax(sel_score[:, :k], axis=1)
        pick = cand_score[np.arange(len(idx)), idx]
        rows.append({"k": int(k), "score": float(np.nanmean(pick)), "p_m": float(np.nanmean(cand_score[:, :k])),
                     "oracle": float(np.nanmean(np.nanmax(cand_score[:, :k], axis=1)))})
    return rows


def validate(config, variables, prnorm, data, model=None) -> dict:
    """Mean validation score on data.val_split (training.eval_max_scenes scenes, 0 = all), all processes."""
    from resad_jax import training

    model = model or training.default_model(config)
    e = config.evaluation
    res = run_split(config, variables, prnorm, data, config.data.val_split, model=model, num_modes=e.k_infer,
                    num_steps=e.num_steps, version=e.version, batch_size=e.batch_size,
                    max_scenes=config.training.eval_max_scenes, seed=config.training.seed)
    key = SCORE_KEY[e.version]
    vals = res["picked"].get(key, np.zeros((0,)))
    total = np.array([np.nansum(vals), np.sum(np.isfinite(vals)), np.nansum(res["cand_score"])
                      if res["cand_score"].size else 0.0, np.sum(np.isfinite(res["cand_score"]))], np.float64)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        total = np.asarray(multihost_utils.process_allgather(total)).sum(0)
    n = max(total[1], 1.0)
    return {"score": float(total[0] / n), "p_m": float(total[2] / max(total[3], 1.0)), "scenes": int(total[1])}


# --------------------------------------------------------------------------
# The command
# --------------------------------------------------------------------------


def _guard(path: Path, overwrite: bool):
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass --overwrite to replace it")
    return path


def evaluate(checkpoint, out, *, data_root=None, split=None, k_infer=None, num_steps=None, version=None,
             k_sweep=None, render: int = 0, batch_size=None, max_scenes: int = 0, allow_incomplete: bool = False,
             overwrite: bool = False, seed: int = 0, model_factory=None, data=None, progress: bool = True,
             baselines: bool = True) -> dict:
    """Evaluates a checkpoint (export or workdir) on a split; writes the files listed in the module docstring.

    baselines: also score the non-learned baselines (`resad_jax.baselines`) on the same scenes, with
    the same scorer (computed once per split and cached beside the dataset); in summary["baselines"].
    Returns the summary dict.
    """
    from resad_jax import checkpoint as ckpt_lib
    from resad_jax import training
    from resad_jax.pdm import tables

    t0 = time.perf_counter()
    config, variables, prnorm, info = load_for_inference(checkpoint, model_factory)
    if data_root:
        config = config_lib.override(config, "data.data_root", str(data_root))
    e = config.evaluation
    split = split or config.data.test_split
    version = version or e.version
    k_infer = int(k_infer or e.k_infer)
    num_steps = int(num_steps or e.num_steps)
    batch_size = int(batch_size or e.batch_size)
    if version != config.scoring.version:
        config = config_lib.override(config, "scoring.version", version)
    model = (model_factory or training.default_model)(config)
    compile_cache.enable(config)
    if data is None:
        from resad_jax.data.source import NavsimSource

        data = NavsimSource(config, reference_versions=(version,))  # only this version's PDM-Closed
    sweep = sorted(set(int(k) for k in k_sweep)) if k_sweep else []
    if config.model.trajectory_head in ("mlp", "ego_mlp") and (k_infer != 1 or (sweep and sweep != [1])):
        print("[evaluate] the MLP head yields one candidate: using K_infer = 1", file=sys.stderr)
        k_infer, sweep = 1, [1] if sweep else []
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    csv_path = _guard(out / "scenes.csv", overwrite)
    summary_path = _guard(out / "summary.json", overwrite)
    if sweep:
        _guard(out / "k_sweep.csv", overwrite)
        _guard(out / "k_sweep.png", overwrite)
    n_split = data.num_scenes(split)
    if max_scenes and max_scenes < n_split and not allow_incomplete:
        raise IncompleteSplitError(f"--max-scenes {max_scenes} covers {max_scenes} of the {n_split} scenes of "
                                   f"split {split!r}; pass --allow-incomplete to report a partial score")
    k_draw = max([k_infer] + sweep)
    res = run_split(config, variables, prnorm, data, split, model=model, num_modes=k_draw, num_steps=num_steps,
                    version=version, batch_size=batch_size, max_scenes=max_scenes, seed=seed,
                    keep_candidates=int(render), progress=progress)
    n_done = len(res["tokens"]) - len(res["failed"])
    complete = n_done == n_split
    if not complete and not allow_incomplete:
        raise IncompleteSplitError(
            f"split {split!r}: scored {n_done} of {n_split} scenes ({len(res['failed'])} failed"
            f"{', --max-scenes ' + str(max_scenes) if max_scenes else ''}); refusing to report a score on an "
            f"incomplete split (pass --allow-incomplete to write it anyway, marked incomplete)")
    # The reported pick: the ranker's choice among the first k_infer candidates (same rule as the sweep).
    cand, sel = res["cand_score"], res["sel_score"]
    res["picked"] = pick_metrics(res["cand_all"], sel, k_infer)
    for kept in res["kept"]:
        kept["candidates"], kept["scores"] = kept["candidates"][:k_infer], kept["scores"][:k_infer]
        kept["references"] = None if kept["references"] is None else kept["references"][:k_infer]
        kept["index"] = int(np.argmax(kept["scores"]))
    rows = tables.scene_rows(res["tokens"], dict(res["picked"], score=res["picked"][SCORE_KEY[version]]), version)
    chash = config_lib.config_hash(config)
    avg = tables.write_csv(csv_path, rows, version, config_hash=chash, overwrite=overwrite)
    pm = tables.p_m(res["cand_score"][:, :k_infer] if res["cand_score"].size else np.zeros((0, 1)))
    summary = {
        "split": split, "data_root": str(config.data.data_root), "version": version,
        "score_name": SCORE_NAME[version], "score": avg["score"],
        "metrics": {k: v for k, v in avg.items() if k not in ("token", "score")},
        "p_m": float(pm["mean"]), "scenes": len(res["tokens"]), "failed": len(res["failed"]),
        "split_scenes": n_split, "complete": bool(complete), "k_infer": k_infer, "num_steps": num_steps,
        "config_name": config.name, "config_hash": chash, "checkpoint": str(checkpoint),
        "checkpoint_step": info.get("step"), "code_version": info.get("code_version", ckpt_lib.code_version()),
        "seconds": round(time.perf_counter() - t0, 2),
    }
    if sweep:
        from resad_jax import viz

        table = k_sweep_table(cand, sel, sweep)
        lines = ["k_infer,score,p_m,oracle"] + [f"{r['k']},{r['score']:.6f},{r['p_m']:.6f},{r['oracle']:.6f}"
                                                for r in table]
        (out / "k_sweep.csv").write_text("\n".join(lines) + "\n")
        viz.plot_k_sweep(out / "k_sweep.png", [r["k"] for r in table], [r["score"] for r in table],
                         [r["p_m"] for r in table], SCORE_NAME[version],
                         f"{config.name} on {split} ({len(res['tokens'])} scenes, {num_steps} DDIM steps)")
        summary["k_sweep"] = table
    if render:
        summary["renders"] = _render(out / "render", res["kept"], data, split, version, overwrite)
    if baselines and res["tokens"]:
        summary["baselines"] = split_baselines_for(config, data, split, version, res["tokens"], progress)
    summary_path.write_text(json.dumps(summary, indent=2))
    return summary


def split_baselines_for(config, data, split, version, tokens, progress=False) -> dict:
    """The baselines' mean sub-scores on `tokens` of `split` (resad_jax.baselines, cached per split):
    {name: {metric: mean}}, plus "_cache" (the cache file) and "_scenes"."""
    from resad_jax import baselines as B

    scene_fn = getattr(data, "scoring_scene", None)
    cache_dir = Path(config.data.cache_dir) / "baselines" if config.data.cache_dir else None
    root = Path(config.data.data_root)
    if cache_dir is None and not os_access_writable(root):
        cache_dir = Path.home() / ".cache" / "resad_jax" / "baselines"
    res = B.split_baselines(root, split, config, version, cache_dir=cache_dir, progress=progress,
                            scene_fn=(lambda t: scene_fn(split, t)) if scene_fn else None)
    out = B.subset_summary(res, tokens)
    out["_cache"] = res["cache"]
    out["_scenes"] = len(tokens)
    return out


def os_access_writable(path: Path) -> bool:
    import os

    return os.access(path, os.W_OK)


def _render(folder: Path, kept, data, split, version, overwrite) -> list[str]:
    from resad_jax import viz
    from resad_jax.pdm.scene import ScoringScene  # noqa: F401  (type of k["scoring"])

    written = []
    for k in kept:
        tok = k["token"]
        bev = _guard(folder / f"{tok}_bev.png", overwrite)
        viz.render_bev(bev, k["scoring"], k["candidates"], k["scores"], k["index"], k["references"],
                       k["ground_truth"], title=f"{tok}  pick {k['index']}")
        written.append(str(bev))
        try:
            scene = data.loader(split).load(tok)
            frame = scene.current_frame
            cam = frame.cameras["CAM_F0"]
            image = frame.load_camera("CAM_F0")
            front = _guard(folder / f"{tok}_front.png", overwrite)
            l2e = (frame.info or {}).get("lidar2ego") if isinstance(getattr(frame, "info", None), dict) else None
            viz.render_front_camera(front, image, cam, k["candidates"][k["index"]], lidar2ego=l2e)
            written.append(str(front))
        except (KeyError, FileNotFoundError, OSError) as err:
            print(f"[evaluate] no front-camera render for {tok}: {err}", file=sys.stderr)
    return written


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description="Evaluate a ResAD checkpoint with the jnp PDM scorer.")
    p.add_argument("--checkpoint", required=True, help="an exported checkpoint folder or a training workdir")
    p.add_argument("--data-root", default=None, help="NAVSIM-format dataset root (default: the checkpoint config's)")
    p.add_argument("--split", default=None, help="split name (default: data.test_split)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--k-infer", type=int, default=None, help="candidates per scene (default evaluation.k_infer)")
    p.add_argument("--steps", type=int, default=None, help="DDIM steps (default evaluation.num_steps)")
    p.add_argument("--version", choices=("v1", "v2"), default=None, help="PDMS (v1) or EPDMS (v2)")
    p.add_argument("--k-sweep", default=None, help="comma-separated K_infer values, e.g. 1,2,5,10,20")
    p.add_argument("--render", type=int, default=0, help="write BEV + front-camera pictures for N scenes")
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--max-scenes", type=int, default=0, help="only the first N scenes (needs --allow-incomplete)")
    p.add_argument("--allow-incomplete", action="store_true")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-baselines", action="store_true",
                   help="do not score the baselines (stand still, constant velocity, expert, PDM-Closed) beside it")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    sweep = [int(x) for x in args.k_sweep.split(",") if x.strip()] if args.k_sweep else None
    try:
        summary = evaluate(args.checkpoint, args.out, data_root=args.data_root, split=args.split,
                           k_infer=args.k_infer, num_steps=args.steps, version=args.version, k_sweep=sweep,
                           render=args.render, batch_size=args.batch_size, max_scenes=args.max_scenes,
                           allow_incomplete=args.allow_incomplete, overwrite=args.overwrite, seed=args.seed,
                           baselines=not args.no_baselines)
    except (IncompleteSplitError, FileExistsError, FileNotFoundError) as err:
        print(f"evaluate: {err}", file=sys.stderr)
        return 2
    s = summary
    print(f"{s['score_name']} {s['score']:.4f} on {s['split']} ({s['scenes']} scenes, K_infer {s['k_infer']}, "
          f"{s['num_steps']} steps, P_m {s['p_m']:.4f}){'' if s['complete'] else '  [INCOMPLETE]'}")
    for k, v in s["metrics"].items():
        print(f"  {k:6s} {v:.4f}")
    if "k_sweep" in s:
        print("  K_infer sweep: " + ", ".join(f"{r['k']}: {r['score']:.4f}" for r in s["k_sweep"]))
    if s.get("baselines"):
        from resad_jax import baselines as B

        key = "pdms" if s["version"] == "v1" else "epdms"
        model_row = dict(s["metrics"], name=f"{s['config_name']} (K_infer {s['k_infer']})")
        model_row[key] = s["score"]
        print(f"same {s['scenes']} scenes, same scorer (baselines cached in {s['baselines']['_cache']}):")
        print(B.format_table({"score_key": key, "version": s["version"]}, model_row,
                             summary={n: s["baselines"][n] for n in B.NAMES}))
    print(f"wrote {args.out}/summary.json, scenes.csv" + (", k_sweep.csv/.png" if sweep else ""))
    return 0
