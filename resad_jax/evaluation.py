"""Evaluation: plan every scene of a split, score it with the jnp PDM scorer, write tables and pictures.

`evaluate.py` (the command line) calls :func:`evaluate`; the training loop's periodic validation
(`resad_jax.experiment`) calls :func:`validate`. Checkpoints are read by
`resad_jax.checkpoint.load_for_inference`; the model comes from `resad_jax.model.factory.default_model`
and the candidates are scored by `resad_jax.pdm.score.score_candidates`. The validation summary
(both picks) is `resad_jax.model.ranker.summarize_picks`; this module imports neither `training` nor
`experiment` and parses no arguments; old names that moved are still importable from
here for one release, with a DeprecationWarning (`__getattr__` at the end).

Per batch one jitted program encodes, samples K candidates (DDIM), ranks them, and scores *all* K
candidates with the PDM scorer (vmapped over the batch). The pick's sub-scores are read at the
ranker's index; P_m (the paper's mean PDMS over the multimodal candidates) is the mean over all K.

The K_infer sweep draws K_max = max(k_sweep) candidates once and, for every k, ranks only the first
k (the ranker scores candidates independently and the imitation log-softmax only shifts by a
constant per subset, so the argmax over the first k equals ranking a k-candidate draw). Candidates
are i.i.d. over modes (IRP and noise), so the first k of K_max are a k-sample draw.

With `evaluation.vocabulary` (off by default; a deviation from the paper) the ranker also scores its
trajectory vocabulary (`ranker.vocabulary_size` k-means trajectories of the train split's expert
futures, `resad_jax.checkpoint.load_vocabulary`) in every scene, after the K candidates: the V
vocabulary trajectories are never keys of the candidates' self-attention (`ranker.candidate_attention`),
so the body's candidates are scored exactly as without them, and the plan is the best-selected of the
first k candidates and all V (`pick_columns`). P_m stays the body candidates' mean; the summary's
"vocabulary" entry has the same draw's pick among the body's candidates alone and among the V alone,
the vocabulary's share of the picks and both oracles; the K sweep varies k with the V always there.

Outputs in `--out O`:
  O/scenes.csv        per-scene sub-metrics and score of the pick (resad_jax.pdm.tables format)
  O/summary.json      score (PDMS or EPDMS), every sub-metric, P_m, scene count, version, config hash;
                      with a ranker, its per-metric AUC (`ranker_auc`, `resad_jax.pdm.tables.ranker_auc`);
                      `within_scene`: the selection's ordering of each scene's candidates
                      (`resad_jax.pdm.tables.within_scene_ranking`: Spearman, pick - mean, regret;
                      `heads`: each ranker head's logit's Spearman with the PDMS)
  O/k_sweep.csv/.png  with --k-sweep
  O/render/<token>_bev.png, <token>_front.png   with --render N
Existing files are not overwritten unless --overwrite. A split with scenes that could not be
planned or scored is refused unless --allow-incomplete.
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from resad_jax import baselines as B
from resad_jax import checkpoint as ckpt_lib
from resad_jax import compile_cache
from resad_jax import config as config_lib
from resad_jax import deprecation
from resad_jax.model.factory import default_model
from resad_jax.model import ranker as ranker_lib
from resad_jax import viz
from resad_jax.data import source as source_lib
from resad_jax.pdm import score as pdm_score
from resad_jax.pdm import tables

SCORE_NAME = {"v1": "PDMS", "v2": "EPDMS"}
SCORE_KEY = {"v1": "pdms", "v2": "epdms"}


# Config keys an evaluation may change on a trained checkpoint (evaluate.py --set): what builds the
# references, drives the sampler and weighs the selection; nothing that shapes a parameter or that the
# training fitted (PRNorm's bounds, the architecture, the losses). An entry ending in "." allows a section,
# one ending in "_" every key it begins (ranker.weight_nc, ...); the others are exact keys.
INFERENCE_KEYS = ("evaluation.", "residual.sigma_v", "residual.keep_unperturbed_mode0", "residual.sigma_full_speed",
                  "residual.sigma_min_scale", "residual.use_perturbation", "diffusion.spacing", "diffusion.clip_sample",
                  "ranker.pick", "ranker.weight_")


def inference_overrides(config, overrides):
    """`config` with the `key=value` strings applied; a key outside INFERENCE_KEYS is refused (it would
    change what the checkpoint's parameters mean, or a shape)."""
    for item in overrides or ():
        key = item.split("=", 1)[0].strip()
        if not any(key.startswith(k) if k.endswith((".", "_")) else key == k for k in INFERENCE_KEYS):
            raise ValueError(f"--set {item!r}: {key!r} is not an inference-time setting; evaluate may change "
                             f"only {', '.join(k + '*' if k.endswith(('.', '_')) else k for k in INFERENCE_KEYS)} "
                             "(retrain for the others)")
    return config_lib.apply_overrides(config, overrides)


class IncompleteSplitError(RuntimeError):
    """Fewer scenes were scored than the split holds (and --allow-incomplete was not given)."""


# --------------------------------------------------------------------------
# Plan + score
# --------------------------------------------------------------------------


def with_vocabulary(config, model, variables, context, out: dict, vocabulary) -> dict:
    """Plan outputs `out` (K body candidates) with the ranker vocabulary [V, T, 3] ranked after them:
    candidates / logits / scores [B, K + V], index and trajectory the best-selected of all K + V (the
    ranker's selection, `ranker.selection_score`). The vocabulary is no key of the candidates'
    self-attention, so the first K columns equal the ranking without it; references and mode_logits
    keep the body's K."""
    b, k = out["candidates"].shape[:2]
    vocab = jnp.broadcast_to(jnp.asarray(vocabulary, jnp.float32), (b,) + tuple(np.shape(vocabulary)))
    cands = jnp.concatenate([out["candidates"], vocab], axis=1)
    n = cands.shape[1]
    ctx = dict(context, **{ranker_lib.CANDIDATE_KEY_MASK: jnp.broadcast_to(jnp.arange(n) < k, (b, n))}) \
        if config.ranker.candidate_attention else context
    logits = model.rank(variables, cands, ctx, train=False, key=None)
    scores = model.selection(logits)
    index = jnp.argmax(scores, axis=-1)
    trajectory = jnp.take_along_axis(cands, index[:, None, None, None], axis=1)[:, 0]
    return dict(out, candidates=cands, logits=logits, scores=scores, index=index, trajectory=trajectory)


def check_vocabulary_pick(config, vocabulary):
    """Raises ValueError when `evaluation.vocabulary` cannot be honoured: it needs the ranker's pick and
    a vocabulary (`resad_jax.checkpoint.load_vocabulary`)."""
    if not config.evaluation.vocabulary:
        return
    if not config.ranker.enabled or ranker_lib.configured_pick(config) != "ranker":
        raise ValueError("evaluation.vocabulary ranks the ranker vocabulary beside the candidates: it needs "
                         f"ranker.enabled and ranker.pick='ranker' (ranker.enabled={config.ranker.enabled}, "
                         f"pick={ranker_lib.configured_pick(config)!r})")
    if vocabulary is None:
        raise ValueError("evaluation.vocabulary needs a ranker vocabulary: this checkpoint was trained with "
                         "ranker.vocabulary_size=0")


def pick_columns(k: int, k_draw: int, num_vocabulary: int) -> np.ndarray:
    """Column indices of the candidates the pick chooses from at K_infer = k, when k_draw body candidates
    and then `num_vocabulary` vocabulary trajectories were ranked: the first k, then all V."""
    if not 1 <= k <= k_draw:
        raise ValueError(f"k={k}: expected 1 <= k <= {k_draw} (the candidates drawn)")
    return np.concatenate([np.arange(k), np.arange(k_draw, k_draw + num_vocabulary)]).astype(np.int64)


def make_plan_and_score(config, model, num_modes: int, num_steps: int, version: str, vocabulary=None):
    """jit((variables, features, scoring, prnorm, key) -> (plan outputs, candidate scores dict [B, K]));
    with `vocabulary` [V, T, 3] the outputs and scores are [B, K + V] (`with_vocabulary`)."""
    def fn(variables, features, scoring, prnorm, key):
        ctx, _ = model.encode(variables, features, train=False, key=None)
        out = model.plan_from_context(variables, ctx, key, num_modes=num_modes, num_steps=num_steps, prnorm=prnorm)
        if vocabulary is not None:
            out = with_vocabulary(config, model, variables, ctx, out, vocabulary)
        scores = pdm_score.score_candidates(scoring, out["candidates"], version)
        keep = {k: out[k] for k in ("trajectory", "index", "scores", "candidates", "references") if k in out}
        # The selection that did not pick, beside out["scores"] (the one that did), so that
        # `ranker_lib.summarize_picks` can compare both on val.
        picked_by = ranker_lib.configured_pick(config)
        if picked_by != "decoder" and "mode_logits" in out and vocabulary is None:
            keep["select_decoder"] = out["mode_logits"]
        if picked_by != "ranker" and out.get("logits") and hasattr(model, "selection"):
            keep["select_ranker"] = model.selection(out["logits"])
        if out.get("logits"):  # the ranker's per-metric logits, for its AUC against the sub-scores
            keep["ranker_logits"] = {m: v for m, v in out["logits"].items() if m != "imi"}
        return keep, scores

    return jax.jit(fn)


def _features(batch):
    return {k: jnp.asarray(batch[k]) for k in ("camera", "lidar_bev", "ego_status")}


def run_split(config, variables, prnorm, data, split: str, *, model, num_modes: int, num_steps: int,
              version: str, batch_size: int, max_scenes: int = 0, seed: int = 0, keep_candidates: int = 0,
              process_index=None, process_count=None, progress: bool = False, vocabulary=None):
    """Plans and scores every scene of (this process's share of) `split`; with `vocabulary` [V, T, 3] the
    ranker vocabulary is ranked after the num_modes candidates (`with_vocabulary`: every [S, K] below
    is then [S, K + V]).

    Returns dict(tokens [S], picked {metric: [S]}, cand_score [S, K] (PDMS/EPDMS of every
    candidate), cand_all {metric: [S, K]} (every candidate's sub-scores), sel_score [S, K] (the
    selection scores that picked), selections {"ranker", "decoder": [S, K]} (each selection the model
    gives, whichever picked), ranker_logits {metric: [S, K]} (the ranker's per-metric logits; empty
    without a ranker), kept (first `keep_candidates` scenes' candidates / references / scores / index /
    ground truth / scoring scene), failed [tokens]).
    """
    fn = make_plan_and_score(config, model, num_modes, num_steps, version, vocabulary)
    key = jax.random.PRNGKey(seed)
    tokens, picked, cand, sel, kept, failed, selections, rlogits = [], {}, [], [], [], [], {}, {}
    picked_by = ranker_lib.configured_pick(config)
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
            for m, v in out.get("ranker_logits", {}).items():
                rlogits.setdefault(m, []).append(np.asarray(v[i], np.float64))
            for name in ("ranker", "decoder"):
                if name != picked_by and f"select_{name}" in out:
                    selections.setdefault(name, []).append(np.asarray(out[f"select_{name}"][i], np.float64))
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
    nv = 0 if vocabulary is None else len(vocabulary)
    return {"tokens": tokens, "picked": pick_metrics(cand_all, sel, sel.shape[1] - nv if sel.size else 1, nv),
            "cand_all": cand_all, "cand_score": np.asarray(cand), "sel_score": sel, "kept": kept, "failed": failed,
            "ranker_logits": {m: np.asarray(v) for m, v in rlogits.items()},
            "selections": dict({k: np.asarray(v) for k, v in selections.items()}, **{picked_by: sel})}


def pick_metrics(cand_all: dict, sel_score: np.ndarray, k: int, num_vocabulary: int = 0) -> dict:
    """Sub-metrics [S] of the ranker's pick among the first k candidates (and the last `num_vocabulary`
    columns, the ranker vocabulary: `pick_columns`)."""
    if sel_score.size == 0:
        return {m: np.zeros((0,)) for m in cand_all}
    cols = pick_columns(k, sel_score.shape[1] - num_vocabulary, num_vocabulary)
    idx = cols[np.argmax(sel_score[:, cols], axis=1)]
    return {m: v[np.arange(len(idx)), idx] for m, v in cand_all.items()}


def k_sweep_table(cand_score: np.ndarray, sel_score: np.ndarray, ks, num_vocabulary: int = 0) -> list[dict]:
    """Per k: mean score of the ranker's pick among the first k candidates, and P_m over them. With
    `num_vocabulary` V > 0 the last V columns are the ranker vocabulary, always in the pick's choice
    (`pick_columns`): "oracle" is then over the first k and the V, "oracle_body" over the first k, and
    "vocabulary_share" the fraction of scenes whose pick is a vocabulary trajectory."""
    rows = []
    kmax = cand_score.shape[1] - num_vocabulary
    for k in ks:
        if k > kmax:
            raise ValueError(f"k_sweep value {k} exceeds the {kmax} candidates drawn")
        cols = pick_columns(int(k), kmax, num_vocabulary)
        idx = np.argmax(sel_score[:, cols], axis=1)
        pick = cand_score[:, cols][np.arange(len(idx)), idx]
        row = {"k": int(k), "score": float(np.nanmean(pick)), "p_m": float(np.nanmean(cand_score[:, :k])),
               "oracle": float(np.nanmean(np.nanmax(cand_score[:, cols], axis=1)))}
        if num_vocabulary:
            row["oracle_body"] = float(np.nanmean(np.nanmax(cand_score[:, :k], axis=1)))
            row["vocabulary_share"] = float(np.mean(idx >= k))
        rows.append(row)
    return rows


def validate(config, variables, prnorm, data, model=None) -> dict:
    """Mean validation score on data.val_split (training.eval_max_scenes scenes, 0 = all), all processes:
    `ranker_lib.summarize_picks` (score and pick, p_m, scenes, score_ranker / score_decoder)."""
    model = model or default_model(config)
    e = config.evaluation
    res = run_split(config, variables, prnorm, data, config.data.val_split, model=model, num_modes=e.k_infer,
                    num_steps=e.num_steps, version=e.version, batch_size=e.batch_size,
                    max_scenes=config.training.eval_max_scenes, seed=config.training.seed)
    score = res["cand_score"] if res["cand_score"].size else np.zeros((0, 1))
    return ranker_lib.summarize_picks(config, score,
                                      {k: np.reshape(v, score.shape) for k, v in res["selections"].items()})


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
             baselines: bool = True, pick: str | None = None, overrides=()) -> dict:
    """Evaluates a checkpoint (export or workdir) on a split; writes the files listed in the module docstring.

    pick: "ranker" or "decoder" overrides the checkpoint's ranker.pick (what picks the plan among the
    candidates; default: the checkpoint's, which training.choose_pick_on_val sets on val); "val" scores
    both picks on data.val_split first (`validate`'s draws) and evaluates `split` with the better one
    (summary["pick_on_val"] holds both val scores), for a checkpoint trained without the option.

    baselines: also score the non-learned baselines (`resad_jax.baselines`) on the same scenes, with
    the same scorer (computed once per split and cached beside the dataset); in summary["baselines"].
    overrides: inference-time `key=value` settings (`inference_overrides`: the references' perturbation,
    the sampler's spacing, the selection weights and pick), applied to the checkpoint's config before
    anything is drawn; in summary["overrides"], and the summary's config hash is the changed config's.
    Returns the summary dict.
    """
    t0 = time.perf_counter()
    config, variables, prnorm, info = ckpt_lib.load_for_inference(checkpoint, model_factory)
    config = inference_overrides(config, overrides)
    if data_root:
        config = config_lib.override(config, "data.data_root", str(data_root))
    pick_on_val = None
    if pick is not None:
        if pick not in ("ranker", "decoder", "val") or not config.ranker.enabled:
            raise ValueError(f"pick={pick!r}: expected 'ranker', 'decoder' or 'val', for a model with "
                             f"ranker.enabled (it is {config.ranker.enabled})")
        if pick == "val":
            chooser = config_lib.override(config, "training.choose_pick_on_val", True)
            if progress:
                print(f"[evaluate] scoring both picks on {config.data.val_split} to choose one", file=sys.stderr)
            val_data = data if data is not None else source_lib.NavsimSource(
                chooser, reference_versions=(chooser.evaluation.version,))
            pick_on_val = validate(chooser, variables, prnorm, val_data, model=(model_factory or default_model)(chooser))
            pick = pick_on_val["pick"]
            if progress:
                print(f"[evaluate] {config.data.val_split}: ranker pick {pick_on_val['score_ranker']:.4f}, decoder "
                      f"pick {pick_on_val['score_decoder']:.4f} -> {pick}", file=sys.stderr)
        config = config_lib.override(config, "ranker.pick", pick)
    e = config.evaluation
    split = split or config.data.test_split
    version = version or e.version
    k_infer = int(k_infer or e.k_infer)
    num_steps = int(num_steps or e.num_steps)
    batch_size = int(batch_size or e.batch_size)
    if version != config.scoring.version:
        config = config_lib.override(config, "scoring.version", version)
    model = (model_factory or default_model)(config)
    vocabulary = ckpt_lib.load_vocabulary(checkpoint, config) if config.evaluation.vocabulary else None
    check_vocabulary_pick(config, vocabulary)
    nv = 0 if vocabulary is None else len(vocabulary)
    compile_cache.enable(config)
    if data is None:
        data = source_lib.NavsimSource(config, reference_versions=(version,))  # only this version's PDM-Closed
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
                    keep_candidates=int(render), progress=progress, vocabulary=vocabulary)
    n_done = len(res["tokens"]) - len(res["failed"])
    complete = n_done == n_split
    if not complete and not allow_incomplete:
        raise IncompleteSplitError(
            f"split {split!r}: scored {n_done} of {n_split} scenes ({len(res['failed'])} failed"
            f"{', --max-scenes ' + str(max_scenes) if max_scenes else ''}); refusing to report a score on an "
            f"incomplete split (pass --allow-incomplete to write it anyway, marked incomplete)")
    # The reported pick: the ranker's choice among the first k_infer candidates (same rule as the sweep),
    # and the vocabulary's V after them with evaluation.vocabulary (`pick_columns`).
    cand, sel = res["cand_score"], res["sel_score"]
    cols = pick_columns(k_infer, k_draw, nv)
    res["picked"] = pick_metrics(res["cand_all"], sel, k_infer, nv)
    for kept in res["kept"]:
        kept["candidates"], kept["scores"] = kept["candidates"][cols], kept["scores"][cols]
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
        "pick": ranker_lib.configured_pick(config), "config_name": config.name, "config_hash": chash,
        "checkpoint": str(checkpoint),
        "checkpoint_step": info.get("step"), "code_version": info.get("code_version", ckpt_lib.code_version()),
        "seconds": round(time.perf_counter() - t0, 2),
    }
    if res["ranker_logits"]:
        # How well each ranker head separates the candidates that pass its sub-metric from those that
        # fail it (ROC AUC over every scene x the first K_infer candidates; 0.5 = chance, NaN = one class).
        summary["ranker_auc"] = tables.ranker_auc(res["ranker_logits"], res["cand_all"], k=k_infer)
    if cand.size and sel.size:
        # How well the selection orders the candidates within a scene (what the pick needs; a pooled AUC
        # also credits telling easy scenes from hard ones).
        # A scene whose planning failed (non-finite selection) is left out here; it is reported as failed.
        ok = np.all(np.isfinite(sel[:, cols]), axis=1)
        sel_ok, cand_ok = sel[ok][:, cols], cand[ok][:, cols]
        summary["within_scene"] = tables.within_scene_ranking(sel_ok, cand_ok)
        if version == "v1" and all(m in res["cand_all"] for m in tables.V1_METRICS):
            # the regret (best candidate - pick) split over the sub-metrics that lose it
            summary["within_scene"]["regret_by_metric"] = tables.regret_by_metric(
                sel_ok, {m: res["cand_all"][m][ok][:, cols] for m in tables.V1_METRICS})
        if res["ranker_logits"]:  # each head's logit alone as the selection: its Spearman with the PDMS
            summary["within_scene"]["heads"] = {
                m: tables.within_scene_ranking(lg[ok][:, cols], cand_ok)["spearman"]
                for m, lg in res["ranker_logits"].items()}
        if nv:
            # the same draw's pick among the body's k_infer candidates alone (what evaluation.vocabulary=false
            # reports), the vocabulary's share of the picks, its mean score and both oracles
            idx = np.argmax(sel[:, cols], axis=1)
            rows_i = np.arange(len(cand))
            body = cand[rows_i, np.argmax(sel[:, :k_infer], axis=1)]
            alone = cand[rows_i, k_draw + np.argmax(sel[:, k_draw:], axis=1)]  # the ranker's pick among the V alone
            summary["vocabulary"] = {
                "size": nv, "score_body_only": float(np.nanmean(body)), "score_vocabulary_only": float(np.nanmean(alone)),
                "picked_share": float(np.mean(idx >= k_infer)),
                "vocabulary_mean": float(np.nanmean(cand[:, k_draw:])),
                "oracle_body": float(np.nanmean(np.nanmax(cand[:, :k_infer], axis=1))),
                "oracle": float(np.nanmean(np.nanmax(cand[:, cols], axis=1)))}
    if pick_on_val is not None:
        summary["pick_on_val"] = pick_on_val
    if overrides:
        summary["overrides"] = list(overrides)
    if sweep:
        table = k_sweep_table(cand, sel, sweep, nv)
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
    return os.access(path, os.W_OK)


def _render(folder: Path, kept, data, split, version, overwrite) -> list[str]:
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


# --------------------------------------------------------------------------
# Names that moved (importable from here for one release)
# --------------------------------------------------------------------------

_MOVED = {"load_for_inference": ("resad_jax.checkpoint", "load_for_inference"),
          "_abstract_variables": ("resad_jax.checkpoint", "_abstract_variables"),
          "_prnorm_target": ("resad_jax.checkpoint", "_prnorm_target"),
          "_abstract_train_state": ("resad_jax.training.state", "abstract_train_state"),
          "_zeros_prnorm": ("resad_jax.training.state", "zeros_prnorm")}
_CLI = ("main", "build_parser")  # the command line, now in the repository's evaluate.py


def _evaluate_script():
    """The repository's evaluate.py as a module (where `main` / `build_parser` moved)."""
    path = Path(__file__).resolve().parent.parent / "evaluate.py"
    if not path.is_file():
        raise AttributeError(f"{__name__}.main moved to evaluate.py, which is not beside this package ({path})")
    spec = importlib.util.spec_from_file_location("_resad_evaluate_cli", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# The moved names, from their new homes with a DeprecationWarning (PEP 562), through the project's one
# forwarder. Not plain imports: an old name must warn when it is used. The new homes lie below this
# module (checkpoint, training.state); evaluate.py, where the command line went, imports this module,
# so it is loaded only when `main` or `build_parser` is asked for.
__getattr__ = deprecation.forwarder(
    __name__, _MOVED, outside={n: ("evaluate.py (the command line)", _evaluate_script) for n in _CLI})
