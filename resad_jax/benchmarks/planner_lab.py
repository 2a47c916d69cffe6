"""Planner experiments on a small dataset held in memory (the numbers of resad_jax/TRAINING.md, "What made the
planner learn").

    python -m resad_jax.benchmarks.planner_lab build --config configs/resad_tiny.py --out runs/lab/data.pkl
    python -m resad_jax.benchmarks.planner_lab train --config configs/resad_tiny.py --data runs/lab/data.pkl \
        --workdir runs/lab/x [--set key=value ...]
    python -m resad_jax.benchmarks.planner_lab analyze --workdir runs/lab/x --data runs/lab/data.pkl [--k 8]

`build` featurises the train and val splits once (the pipeline's features and the ScoringScenes the
ranker and the validation need) and pickles them; `train` runs the real `experiment.train_and_evaluate`
with a `MemorySource` over that file (the same batches the grain pipeline would give, without reading
logs or building scoring scenes again), so a sweep pays the data side once. `analyze` plans every val
scene of a workdir's best (or latest) checkpoint and prints the pick's PDMS, P_m, the oracle, the decoder
score pick, the per-metric ranker AUC and the selection-weight search on val (test is never read).
"""

from __future__ import annotations

import argparse
import json
import pickle
import sys
import time
from pathlib import Path

import numpy as np

from resad_jax import checkpoint as ckpt_lib
from resad_jax import config as config_lib
from resad_jax import experiment
from resad_jax import training
from resad_jax.data import features as F
from resad_jax.data import pipeline
from resad_jax.data.source import NavsimSource
from resad_jax.model.ranker import Ranker, selection_score
from resad_jax.model.factory import default_model
from resad_jax.pdm import score as pdm_score
from resad_jax.pdm.constants import DT
from resad_jax.pdm.metrics import pdms_v1
from resad_jax.training.losses import imitation_targets, pdms_imitation_targets
from resad_jax.pdm.tables import V1_METRICS, auc, regret_by_metric, within_scene_ranking
from resad_jax.training.state import abstract_train_state, inference_variables

BATCH_KEYS = ("camera", "lidar_bev", "ego_status", "trajectory", "agent_states", "agent_labels", "bev_semantic")


def build(config, splits, out: Path) -> dict:
    """{split: {"tokens": [...], "arrays": {key: [N, ...]}, "scoring": ScoringScene stacked [N, ...]}}."""
    import jax

    src = NavsimSource(config)
    data = {}
    for split in splits:
        train = split == config.data.train_split
        loader = src.loader(split, train=train)
        t0 = time.perf_counter()
        rows, scenes = [], []
        for i, tok in enumerate(loader.tokens):
            rec, _ = pipeline.load_record(loader, tok, config.data)
            out_rec = F.expand_record(rec, config.data)
            out_rec["bev_semantic"] = np.asarray(out_rec["bev_semantic"], np.int32)
            rows.append({k: np.asarray(out_rec[k]) for k in BATCH_KEYS})
            scenes.append(src.scoring_scene(split, tok, train=train))
            if (i + 1) % 20 == 0:
                print(f"[lab] {split}: {i + 1}/{len(loader.tokens)} ({time.perf_counter() - t0:.0f} s)",
                      file=sys.stderr)
        data[split] = {"tokens": list(loader.tokens), "logs": [loader.log_of(t) for t in loader.tokens],
                       "arrays": {k: np.stack([r[k] for r in rows]) for k in BATCH_KEYS},
                       "scoring": jax.tree.map(lambda *xs: np.stack(xs), *scenes)}
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "wb") as f:
        pickle.dump(data, f, protocol=pickle.HIGHEST_PROTOCOL)
    return data


class _Iter:
    def __init__(self, src, bs, seed):
        self.src, self.bs, self.seed, self.pos = src, bs, seed, 0

    def __iter__(self):
        return self

    def __next__(self):
        n = self.src.num_train_samples
        idx = []
        for _ in range(self.bs):
            epoch, i = divmod(self.pos, n)
            idx.append(int(np.random.default_rng((self.seed, epoch)).permutation(n)[i]))
            self.pos += 1
        return self.src.rows(self.src.config.data.train_split, np.asarray(idx), with_scoring=self.src.with_scoring)

    def get_state(self):
        return {"pos": self.pos}

    def set_state(self, state):
        self.pos = int(state["pos"])


class MemorySource:
    """The data-source interface of `experiment.train_and_evaluate` over a `build` pickle."""

    def __init__(self, config, data):
        import jax

        self.config, self.data, self._jax = config, data, jax
        # `analyze` needs only the val split (`build --splits val`); training needs the train split
        self.num_train_samples = len(data.get(config.data.train_split, {}).get("tokens", []))
        self.with_scoring = config.ranker.enabled

    def rows(self, split, idx, with_scoring=True):
        d = self.data[split]
        batch = {k: v[idx] for k, v in d["arrays"].items()}
        if with_scoring:
            batch["scoring"] = self._jax.tree.map(lambda x: x[idx], d["scoring"])
        return batch

    def fit_batches(self, batch_size: int = 256):
        a = self.data[self.config.data.train_split]["arrays"]
        for i in range(0, self.num_train_samples, batch_size):
            yield {"ego_status": a["ego_status"][i:i + batch_size], "trajectory": a["trajectory"][i:i + batch_size]}

    def train_iterator(self, local_bs, seed, process_index, process_count):
        return _Iter(self, local_bs, seed)

    def eval_batches(self, split, batch_size, max_scenes=0, process_index=None, process_count=None):
        toks = self.data[split]["tokens"]
        n = min(len(toks), max_scenes) if max_scenes else len(toks)
        for s in range(0, n, batch_size):
            idx = np.arange(s, s + batch_size)
            mask = idx < n
            idx = np.where(mask, idx, 0)
            yield self.rows(split, idx), [toks[i] if m else None for i, m in zip(idx, mask)], mask

    def num_scenes(self, split):
        return len(self.data[split]["tokens"])


def load_data(path):
    with open(path, "rb") as f:
        return pickle.load(f)


# --------------------------------------------------------------------------------------------------
# Analysis of a trained workdir on val
# --------------------------------------------------------------------------------------------------


def collect(config, variables, prnorm, src, split, k, seed=0, num_steps=None):
    """Per scene: every candidate's sub-scores and PDMS, the ranker logits, the decoder logits."""
    import jax
    import jax.numpy as jnp

    model = default_model(config)
    steps = num_steps or config.evaluation.num_steps

    @jax.jit
    def fn(variables, features, scoring, key):
        ctx, _ = model.encode(variables, features, train=False, key=None)
        out = model.plan_from_context(variables, ctx, key, num_modes=k, num_steps=steps, prnorm=prnorm)
        scores = pdm_score.score_candidates(scoring, out["candidates"], config.scoring.version)
        return {"logits": out["logits"], "mode_logits": out["mode_logits"], "scores": out["scores"],
                "candidates": out["candidates"]}, scores

    res = {"pdms": [], "metrics": {}, "logits": {}, "mode_logits": [], "sel": [], "cands": [], "gt": []}
    key = jax.random.PRNGKey(seed)
    for bi, (batch, toks, mask) in enumerate(src.eval_batches(split, config.evaluation.batch_size)):
        feats = {kk: jnp.asarray(batch[kk]) for kk in ("camera", "lidar_bev", "ego_status")}
        out, sc = jax.device_get(fn(variables, feats, batch["scoring"], jax.random.fold_in(key, bi)))
        m = np.asarray(mask)
        res["pdms"].append(np.asarray(sc["pdms"])[m])
        for name, v in sc.items():
            res["metrics"].setdefault(name, []).append(np.asarray(v)[m])
        for name, v in out["logits"].items():
            res["logits"].setdefault(name, []).append(np.asarray(v)[m])
        res["mode_logits"].append(np.asarray(out["mode_logits"])[m])
        res["sel"].append(np.asarray(out["scores"])[m])
        res["cands"].append(np.asarray(out["candidates"])[m])
        res["gt"].append(np.asarray(batch["trajectory"])[m])
    cat = lambda xs: np.concatenate(xs, 0)  # noqa: E731
    return {"pdms": cat(res["pdms"]), "metrics": {k2: cat(v) for k2, v in res["metrics"].items()},
            "logits": {k2: cat(v) for k2, v in res["logits"].items()}, "mode_logits": cat(res["mode_logits"]),
            "sel": cat(res["sel"]), "cands": cat(res["cands"]), "gt": cat(res["gt"])}


def pick(values, sel):
    idx = np.argmax(sel, axis=1)
    return values[np.arange(len(idx)), idx]


def selection(logits, weights):
    from jax.nn import log_sigmoid, log_softmax

    s = weights.get("imi", 0.0) * np.asarray(log_softmax(logits["imi"], axis=-1)) if "imi" in logits else 0.0
    for m, w in weights.items():
        if m != "imi" and w:
            s = s + w * np.asarray(log_sigmoid(logits[m]))
    return s


def weight_search(r, metrics=("nc", "dac", "ep", "ttc", "c")):
    """Grid over the imitation weight and a few metric weightings; mean PDMS of the pick on this split."""
    rows = []
    for w_imi in (0.0, 0.01, 0.03, 0.1, 0.3, 1.0):
        for name, mw in {"ones": dict.fromkeys(metrics, 1.0),
                         "safety": {"nc": 3.0, "dac": 3.0, "ep": 1.0, "ttc": 1.0, "c": 0.5},
                         "pdm": {"nc": 1.0, "dac": 1.0, "ep": 5 / 12, "ttc": 5 / 12, "c": 2 / 12}}.items():
            w = dict(mw, imi=w_imi)
            rows.append((float(np.mean(pick(r["pdms"], selection(r["logits"], w)))), w_imi, name))
    return sorted(rows, reverse=True)


def analyze(workdir, data, k, split="val", seed=0, num_steps=None, latest=False, weights=None, overrides=()):
    """Inference-time `overrides` (e.g. diffusion.spacing=trailing) change the sampler, not the weights."""
    config = config_lib.from_json((Path(workdir) / "config.json").read_text())
    trained = config
    config = config_lib.apply_overrides(config, overrides)
    model = default_model(config)
    target = abstract_train_state(trained, default_model(trained))
    mgr = ckpt_lib.CheckpointManager(workdir, max(config.training.keep_checkpoints, 1))
    best = (mgr.best_step() is not None) and not latest
    state, _, meta = mgr.restore(target, best=best)
    mgr.close()
    src = MemorySource(config, data)
    variables = inference_variables(state)
    r = collect(config, variables, state.prnorm, src, split, k, seed=seed, num_steps=num_steps)
    out = {"step": meta.get("step"), "stage": meta.get("stage"), "k": k, "scenes": int(len(r["pdms"])),
           "pick": float(np.mean(pick(r["pdms"], r["sel"]))), "p_m": float(np.mean(r["pdms"])),
           "oracle": float(np.mean(r["pdms"].max(1))),
           "decoder_pick": float(np.mean(pick(r["pdms"], r["mode_logits"]))),
           "pick_metrics": {m: float(np.mean(pick(v, r["sel"]))) for m, v in r["metrics"].items()}}
    if r["logits"]:
        out["auc"] = {m: auc(r["logits"][m], r["metrics"][m] >= 0.5) for m in r["logits"] if m in r["metrics"]}
        out["auc"]["imi_closest"] = auc(r["logits"]["imi"], np.eye(k, dtype=bool)[np.argmin(
            np.sum((r["cands"][..., :2] - r["gt"][:, None, :, :2]) ** 2, axis=(-1, -2)), 1)])
        out["weight_search"] = weight_search(r)[:6]
        if weights:
            out["pick_with_weights"] = float(np.mean(pick(r["pdms"], selection(r["logits"], weights))))
    return out


def body_rows(cache: dict, k: int) -> dict:
    """A ranker cache's rows without their vocabulary (`ranker.vocabulary_size`): the first k (the body's
    K_train) candidates, targets and imitation targets (renormalised over those k)."""
    out = {"context": cache["context"], "candidates": cache["candidates"][:, :k],
           "targets": {m: v[:, :k] for m, v in cache["targets"].items()}}
    imi = np.asarray(cache["imitation"][:, :k], np.float64)
    total = imi.sum(-1, keepdims=True)
    # Where a vocabulary entry took all of the mass (float32 underflow for the body's), uniform.
    out["imitation"] = np.where(total > 1e-30, imi / np.maximum(total, 1e-30), 1.0 / k).astype(np.float32)
    return out


def pdms_imitation(targets: dict, temperature: float) -> np.ndarray:
    """softmax(PDMS / T) over each cached row's candidates, PDMS (v1) from its cached sub-scores: what
    `ranker.imitation_target="pdms"` gives a training run's cache, for a cache built without it."""
    t = {m: np.asarray(v, np.float32) for m, v in targets.items()}
    pdms = pdms_v1(t["nc"], t["dac"], t["ep"], t["ttc"], t["c"])
    return np.asarray(pdms_imitation_targets(pdms, temperature), np.float32)


def vocabulary_weights(targets: dict, metrics, k: int) -> dict:
    """Per-candidate BCE weights of a cached row (`losses.ranker_loss`'s candidate_weights): 1 for the
    body's first k candidates, 0 for the vocabulary after them, for each metric in `metrics`."""
    out = {}
    for m in metrics:
        if m not in targets:
            raise ValueError(f"lab.vocab_skip: no cached target {m!r} (have {sorted(targets)})")
        w = np.ones(np.shape(targets[m]), np.float32)
        w[:, k:] = 0.0
        out[m] = w
    return out


def conditional_weights(targets: dict, metrics) -> dict:
    """Per-candidate BCE weights that train the heads in `metrics` only on the candidates that pass NC and
    DAC (weight 1 where nc * dac > 0, else 0): a candidate failing either has EP 0 and fails TTC in
    NAVSIM's scoring, so without this the EP and TTC heads learn the collisions again instead of the
    progress or the near misses of the candidates that do not collide, which is what their terms add
    to the multipliers' in the selection."""
    for m in ("nc", "dac", *metrics):
        if m not in targets:
            raise ValueError(f"lab.conditional: no cached target {m!r} (have {sorted(targets)})")
    passing = (np.asarray(targets["nc"], np.float32) * np.asarray(targets["dac"], np.float32) > 0).astype(np.float32)
    return {m: passing for m in metrics}


def _merge_weights(a: dict | None, b: dict) -> dict:
    """Per-metric candidate weights `a` and `b` multiplied where both name a metric."""
    out = dict(a or {})
    for m, w in b.items():
        out[m] = out[m] * w if m in out else w
    return out


def log_folds(data: dict, n: int, folds: int) -> np.ndarray:
    """Fold [n] of each val scene of a `build` pickle: its log's position among the split's sorted log
    names, modulo `folds` (a log's scenes stay in one fold)."""
    logs = data.get("val", {}).get("logs")
    if logs is None:
        raise ValueError("lab.cross_fit needs each val scene's log name: rebuild the pickle (planner_lab build) "
                         "with this version")
    if len(logs) != n:
        raise ValueError(f"lab.cross_fit: the pickle names the logs of {len(logs)} val scenes, the validation "
                         f"cache holds {n}")
    if folds < 2 or folds > len(set(logs)):
        raise ValueError(f"lab.cross_fit={folds}: expected 2 to {len(set(logs))} folds (the val split's logs)")
    order = {name: i for i, name in enumerate(sorted(set(logs)))}
    return np.asarray([order[name] % folds for name in logs])


def validation_rows(val: dict, data: dict, config) -> dict:
    """The validation cache's scenes as ranker-cache rows (the body's K_infer candidates, no
    vocabulary): context, candidates, targets, and the imitation target of `config.ranker`
    (`ranker.imitation_target`: the softmax of the distance to the logged trajectory, or of the PDMS)."""
    gt = np.asarray(data["val"]["arrays"]["trajectory"], np.float32)
    cand = np.asarray(val["candidates"], np.float32)
    if len(gt) != len(cand):
        raise ValueError(f"validation_rows: {len(gt)} val trajectories against {len(cand)} cached scenes")
    if config.ranker.imitation_target == "pdms":
        imi = pdms_imitation(val["targets"], config.ranker.imitation_temperature)
    else:
        imi = np.asarray(imitation_targets(cand[..., :2], gt[..., :2]), np.float32)
    return {"context": val["context"], "candidates": cand, "imitation": imi,
            "targets": {m: np.asarray(v, np.float32) for m, v in val["targets"].items()}}


def logged_agents(context: dict, data: dict) -> dict:
    """The context with the val scenes' logged agent boxes at t = 0 (the agent targets of the `build`
    pickle, [S, A, 5] with their labels) as the detections the ranker reads: agent_states, and
    agent_logits +-8 (probability 0.9997 for a logged agent, 0.0003 for an empty slot)."""
    arr = data["val"]["arrays"]
    states, labels = np.asarray(arr["agent_states"], np.float32), np.asarray(arr["agent_labels"], bool)
    if "agent_states" not in context:
        raise ValueError("lab.gt_agents: the ranker context has no agent_states (ranker.context='perception' "
                         "reads them)")
    want = np.shape(context["agent_states"])
    if states.shape != tuple(want):
        raise ValueError(f"lab.gt_agents: logged agents {states.shape} against the context's detections {tuple(want)}")
    return dict(context, agent_states=states, agent_logits=np.where(labels, 8.0, -8.0).astype(np.float32))


GT_AGENT_MODES = ("targets", "now", "cv", "future")


def scene_agents(context: dict, data: dict, mode: str, num_poses: int, interval_s: float) -> dict:
    """The context with the val scenes' logged agents of the ScoringScenes (every object the PDM score
    collides with, `agent_valid` at t = 0, [S, A_s]) in place of the detections, per waypoint
    ([S, T, A_s, 5], `agent_distance_features`' per-waypoint form): "now" the boxes at t = 0 at every
    waypoint, "cv" those boxes moved by their logged t = 0 velocity to each waypoint's time (a
    constant-velocity forecast from perfect state), "future" the logged boxes at each waypoint's time
    (perfect forecast; agents not valid then count as absent). agent_logits +-8 as in `logged_agents`."""
    sc = data["val"]["scoring"]
    boxes, valid = np.asarray(sc.agent_boxes, np.float32), np.asarray(sc.agent_valid, bool)  # [S, 51, A, 5]
    if "agent_states" not in context:
        raise ValueError("lab.gt_agents: the ranker context has no agent_states (ranker.context='perception' "
                         "reads them)")
    if len(boxes) != len(context["agent_states"]):
        raise ValueError(f"lab.gt_agents: {len(boxes)} scoring scenes against {len(context['agent_states'])} "
                         "cached val scenes")
    steps = np.round(np.arange(1, num_poses + 1) * interval_s / DT).astype(int)  # 10 Hz log steps
    if steps[-1] >= boxes.shape[1]:
        raise ValueError(f"lab.gt_agents: waypoint at {steps[-1]} log steps, the scoring scenes hold {boxes.shape[1]}")
    if mode == "future":
        states, present = boxes[:, steps], valid[:, steps]
    elif mode in ("now", "cv"):
        states = np.repeat(boxes[:, :1], num_poses, axis=1)
        present = np.repeat(valid[:, :1], num_poses, axis=1)
        if mode == "cv":
            t = (steps * DT).astype(np.float32)[None, :, None, None]
            vel = np.asarray(sc.agent_velocity, np.float32)[:, :1]  # [S, 1, A, 2] ego frame
            states = states.copy()
            states[..., :2] += vel * t
    else:
        raise ValueError(f"lab.gt_agents={mode!r}: expected one of {GT_AGENT_MODES}")
    return dict(context, agent_states=states, agent_logits=np.where(present, 8.0, -8.0).astype(np.float32))


def restore_workdir(workdir):
    """(config, train state, meta) of a trained workdir's latest checkpoint, in the workdir's own config."""
    workdir = Path(workdir)
    config = config_lib.from_json((workdir / "config.json").read_text())
    mgr = ckpt_lib.CheckpointManager(workdir, max(config.training.keep_checkpoints, 1))
    try:
        state, _, meta = mgr.restore(abstract_train_state(config, default_model(config)))
    finally:
        mgr.close()
    return config, state, meta


def ranker_sweep(workdir, data, variants, steps: int, seed: int = 0, lr: float = 1e-3, batch_size: int = 0,
                 dump: str | Path | None = None):
    """Fresh rankers trained on a workdir's ranker cache (`training.ranker_source="cached"`), one per
    variant (a list of `ranker.*` overrides), with that workdir's frozen body; each scored on val
    (cached val candidates drawn as `evaluation.validate` draws them): pick, P_m, oracle, per-metric AUC,
    the within-scene ranking of the selection and the Spearman of each head's logit with the PDMS
    within a scene (`pdm.tables.within_scene_ranking`), and the selection-weight search. Only the ranker is compiled per variant (seconds), so ranker
    architecture / input / loss choices can be compared on the same candidates. `dump`: an .npz with the
    val candidates' PDMS ("score" [S, K]) and sub-scores ("target_<metric>"), and each variant's selection
    score ("selection_<i>") and logits ("logit_<i>_<head>"), for analyses beyond the printed rows."""
    import jax
    import jax.numpy as jnp
    import optax

    workdir = Path(workdir)
    config, state, meta = restore_workdir(workdir)
    with np.load(workdir / training.RANKER_CACHE_FILE) as z:
        cache = training.ranker_cache._unflatten_cache({k: z[k] for k in z.files if k != "__key__"})
    src = MemorySource(config, data)
    body = inference_variables(state)
    t0 = time.perf_counter()
    val = training.build_validation_cache(config, body, state.prnorm, src, default_model(config))
    print(f"[lab] val cache: {len(val['candidates'])} scenes in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    n = len(cache["candidates"])
    bs = batch_size or config.data.batch_size
    names = training.ranker_metric_names(config)
    rows, sels, heads = [], [], []
    for overrides in variants:
        # "lab.warmup=N" (warm-up steps; default steps // 10), "lab.clip=X" (global-norm clip; default
        # none), "lab.steps=N" (default --steps) and "lab.seed=N" (the ranker's init, minibatch order and
        # dropout; default --seed) set the lab's own optimizer, to compare it with the training's ranker
        # stage or to measure the ranker's seed-to-seed spread on one cache. The cache's rows: "lab.body_only=1"
        # keeps the body's K_train candidates only (`body_rows`), "lab.imitation_pdms=T" replaces the
        # imitation targets by softmax(PDMS / T) of the cached sub-scores (`pdms_imitation`), and
        # "lab.vocab_skip=ep+ttc" leaves the vocabulary out of those metrics' BCE (`vocabulary_weights`).
        # "lab.cross_fit=F" trains on val itself, cross-fitted: the val scenes' logs in F folds
        # (`log_folds`), and each fold scored by a ranker trained on the other folds' val rows
        # (`validation_rows`: the body's candidates as validation draws them) instead of the train cache,
        # i.e. a ranker whose training scenes are drawn like the ones it ranks (a diagnostic: how much of
        # the pick's gap comes from training on the body's own train scenes). With it, "lab.gt_agents=1"
        # gives the ranker the scenes' logged agent boxes at t = 0 instead of the detections
        # (`logged_agents`; a diagnostic: what perfect detection at t = 0 would buy); "lab.gt_agents=now" /
        # "=cv" / "=future" the ScoringScenes' objects per waypoint (`scene_agents`: at t = 0, moved at their
        # logged t = 0 velocity, or logged at each waypoint's time; what a motion forecast would buy).
        # "lab.conditional=ep+ttc" trains those heads only on the candidates that pass NC and DAC
        # (`conditional_weights`).
        lab = {o.split("=", 1)[0][4:]: o.split("=", 1)[1] for o in overrides if o.startswith("lab.")}
        unknown = set(lab) - {"warmup", "clip", "steps", "seed", "body_only", "imitation_pdms", "vocab_skip",
                              "cross_fit", "gt_agents", "conditional"}
        if unknown:
            raise ValueError(f"--variant: unknown lab settings {sorted(unknown)} (lab.warmup, lab.clip, lab.steps, "
                             "lab.seed, lab.body_only, lab.imitation_pdms, lab.vocab_skip, lab.cross_fit, "
                             "lab.gt_agents, lab.conditional)")
        skip = [m for m in lab.pop("vocab_skip", "").split("+") if m]
        conditional = [m for m in lab.pop("conditional", "").split("+") if m]
        gt_mode = lab.pop("gt_agents", None)
        gt_mode = {"1": "targets", "0": None}.get(gt_mode, gt_mode)
        if gt_mode is not None and gt_mode not in GT_AGENT_MODES:
            raise ValueError(f"--variant: lab.gt_agents={gt_mode!r}: expected 1 (= targets) or one of {GT_AGENT_MODES}")
        lab = {k: float(v) for k, v in lab.items()}
        vseed = int(lab.get("seed", seed))
        n_steps = int(lab.get("steps", steps))
        cfg = config_lib.apply_overrides(config, [o for o in overrides if not o.startswith("lab.")])

        def gt_context(context):  # the logged agents of lab.gt_agents in place of the detections
            if gt_mode == "targets":
                return logged_agents(context, data)
            return scene_agents(context, data, gt_mode, cfg.model.num_poses, cfg.residual.interval_s)
        model = default_model(cfg)
        rows_cache = body_rows(cache, config.training.num_modes) if lab.get("body_only") else cache
        if lab.get("imitation_pdms"):  # the imitation head's target: softmax(PDMS / T) over each row
            rows_cache = dict(rows_cache, imitation=pdms_imitation(rows_cache["targets"], lab["imitation_pdms"]))
        if skip:  # those metrics' BCE leaves out the vocabulary candidates (after the body's K)
            rows_cache = dict(rows_cache, target_weights=vocabulary_weights(rows_cache["targets"], skip,
                                                                            config.training.num_modes))
        if conditional:  # those metrics' BCE only on the candidates that pass NC and DAC
            rows_cache = dict(rows_cache, target_weights=_merge_weights(
                rows_cache.get("target_weights"), conditional_weights(rows_cache["targets"], conditional)))
        args = lambda c, x: (x, c["scene_tokens"], c["ego_status"], c.get("agent_tokens"), c.get("bev_feature"),  # noqa: E731
                             c.get("agent_states"), c.get("agent_logits"), c.get("bev_semantic_logits"),
                             c.get("lidar_occupancy"))

        def fit_and_rank(rows_cache, eval_idx):
            """A fresh ranker trained on `rows_cache`; its logits on the val rows `eval_idx`, and its losses."""
            small = jax.tree.map(lambda x: jnp.asarray(x[:2]), rows_cache["context"])
            rparams = Ranker(cfg).init(jax.random.PRNGKey(vseed),
                                       *args(small, jnp.asarray(rows_cache["candidates"][:2])))["params"]
            warm = int(lab.get("warmup", max(n_steps // 10, 1)))
            sched = optax.warmup_cosine_decay_schedule(lr / 3 if warm else lr, lr, warm, n_steps, 1e-6)
            tx = optax.adamw(sched, weight_decay=cfg.training.weight_decay)
            if lab.get("clip", 0) > 0:
                tx = optax.chain(optax.clip_by_global_norm(lab["clip"]), tx)
            opt = tx.init(rparams)

            @jax.jit
            def step(rp, opt, batch, key, body):
                def loss_fn(rp):
                    return training.cached_ranker_loss(dict(body["params"], ranker=rp), body["batch_stats"], batch,
                                                       key, config=cfg, model=model)[0]

                loss, g = jax.value_and_grad(loss_fn)(rp)
                up, opt = tx.update(g, opt, rp)
                return optax.apply_updates(rp, up), opt, loss

            losses = []
            for i in range(n_steps):
                b = jax.tree.map(jnp.asarray, training.cached_ranker_batch(rows_cache, i, bs, vseed))
                rparams, opt, loss = step(rparams, opt, b, jax.random.fold_in(jax.random.PRNGKey(vseed + 1), i), body)
                if i % 100 == 0 or i == n_steps - 1:
                    losses.append(float(loss))
            variables = {"params": dict(body["params"], ranker=rparams), "batch_stats": body["batch_stats"]}
            lg = jax.device_get(model.rank(variables, jnp.asarray(val["candidates"][eval_idx]),
                                           jax.tree.map(lambda x: jnp.asarray(x[eval_idx]), eval_context),
                                           train=False, key=None))
            return {k: np.asarray(v) for k, v in lg.items()}, losses

        t0 = time.perf_counter()
        n_val = len(val["candidates"])
        if gt_mode is not None and not lab.get("cross_fit"):
            raise ValueError("lab.gt_agents replaces the val scenes' detections; the train cache has none to "
                             "replace: use it with lab.cross_fit")
        eval_context = gt_context(val["context"]) if gt_mode is not None else val["context"]
        if lab.get("cross_fit"):  # rankers trained on the other folds' val rows, each scored on its own fold
            if skip:
                raise ValueError("lab.cross_fit trains on val rows, which have no vocabulary: drop lab.vocab_skip")
            folds = int(lab["cross_fit"])
            fold_of = log_folds(data, n_val, folds)
            vrows = validation_rows(val, data, cfg)
            if gt_mode is not None:  # the scenes' logged agent boxes in place of the detections
                vrows = dict(vrows, context=gt_context(vrows["context"]))
            if lab.get("imitation_pdms"):
                vrows["imitation"] = pdms_imitation(vrows["targets"], lab["imitation_pdms"])
            if conditional:
                vrows["target_weights"] = conditional_weights(vrows["targets"], conditional)
            logits, losses = {}, []
            for f in range(folds):
                train_idx, eval_idx = np.flatnonzero(fold_of != f), np.flatnonzero(fold_of == f)
                lg, ls = fit_and_rank(jax.tree.map(lambda x: x[train_idx], vrows), eval_idx)
                losses = losses or ls
                for k, v in lg.items():
                    logits.setdefault(k, np.zeros((n_val,) + v.shape[1:], v.dtype))[eval_idx] = v
        else:
            logits, losses = fit_and_rank(rows_cache, np.arange(n_val))
        score = np.asarray(val["score"], np.float64)
        sel = np.asarray(selection_score(logits, cfg))
        r = {"pdms": score, "logits": logits}
        row = {"overrides": overrides, "steps": n_steps, "train_s": round(time.perf_counter() - t0, 1),
               "loss_first_last": [round(losses[0], 3), round(losses[-1], 3)],
               "pick": float(np.mean(pick(score, sel))), "p_m": float(np.mean(score)),
               "oracle": float(np.mean(score.max(1))),
               "auc": {m: round(auc(logits[m], np.asarray(val["targets"][m]) >= 0.5), 3) for m in names},
               "within_scene": within_scene_ranking(sel, score),
               "regret_by_metric": {m: round(v, 4) for m, v in regret_by_metric(sel, val["targets"]).items()}
               if all(m in val["targets"] for m in V1_METRICS) else None,
               "within_scene_heads": {m: round(within_scene_ranking(logits[m], score)["spearman"], 3)
                                      for m in list(names) + ["imi"]},
               "weight_search": weight_search(r)[:3]}
        print(json.dumps(row), flush=True)
        rows.append(row)
        sels.append(sel)
        heads.append(logits)
    if len(sels) > 1:  # the variants as an ensemble: the pick of their mean selection score
        picks = [r["pick"] for r in rows]
        ens = {"ensemble_of": len(sels), "pick": float(np.mean(pick(score, np.mean(sels, axis=0)))),
               "variant_picks_mean_min_max": [float(np.mean(picks)), min(picks), max(picks)]}
        print(json.dumps(ens), flush=True)
        rows.append(ens)
    if dump:
        arrays = {"score": score}
        tokens = data.get("val", {}).get("tokens", [])
        if len(tokens) == len(score):  # the validation cache keeps the split's order
            arrays["tokens"] = np.asarray(tokens, dtype=str)
        arrays.update({f"target_{m}": np.asarray(v) for m, v in val["targets"].items()})
        for i, (sel, lg) in enumerate(zip(sels, heads)):
            arrays[f"selection_{i}"] = sel
            arrays.update({f"logit_{i}_{h}": v for h, v in lg.items()})
        Path(dump).parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(dump, **arrays)
        print(f"[lab] wrote {dump}", file=sys.stderr)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build")
    b.add_argument("--config", required=True)
    b.add_argument("--out", required=True)
    b.add_argument("--splits", default="train,val")
    b.add_argument("--set", action="append", default=[])
    t = sub.add_parser("train")
    t.add_argument("--config", required=True)
    t.add_argument("--data", required=True)
    t.add_argument("--workdir", required=True)
    t.add_argument("--set", action="append", default=[])
    a = sub.add_parser("analyze")
    a.add_argument("--workdir", required=True)
    a.add_argument("--data", required=True)
    a.add_argument("--k", type=int, default=8)
    a.add_argument("--steps", type=int, default=None)
    a.add_argument("--latest", action="store_true")
    a.add_argument("--seed", type=int, default=0)
    a.add_argument("--weights", default="", help="e.g. imi=0.1,nc=1,dac=1,ep=1,ttc=1,c=1")
    a.add_argument("--set", action="append", default=[], help="inference-time config override")
    r = sub.add_parser("ranker", help="train fresh rankers on a workdir's ranker cache, compare them on val")
    r.add_argument("--workdir", required=True)
    r.add_argument("--data", required=True)
    r.add_argument("--steps", type=int, default=1000)
    r.add_argument("--lr", type=float, default=1e-3)
    r.add_argument("--batch-size", type=int, default=0)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--variant", action="append", default=[],
                   help="';'-separated overrides of one variant, e.g. 'ranker.num_layers=2;ranker.d_ffn=256' "
                        "('' = the workdir's ranker); repeat for more")
    r.add_argument("--dump", default=None, help="write the val scores, sub-scores and every variant's selection "
                                                 "and logits to this .npz")
    args = p.parse_args(argv)
    if args.cmd == "ranker":
        variants = [[o for o in v.split(";") if o] for v in (args.variant or [""])]
        ranker_sweep(args.workdir, load_data(args.data), variants, args.steps, seed=args.seed, lr=args.lr,
                     batch_size=args.batch_size, dump=args.dump)
        return 0
    if args.cmd == "build":
        cfg = config_lib.load_config(args.config, args.set)
        build(cfg, args.splits.split(","), Path(args.out))
        return 0
    if args.cmd == "train":
        cfg = config_lib.load_config(args.config, args.set)
        t0 = time.perf_counter()
        res = experiment.train_and_evaluate(cfg, args.workdir, data=MemorySource(cfg, load_data(args.data)),
                                            progress=False)
        res["wall_s"] = round(time.perf_counter() - t0, 1)
        res["config_hash"] = config_lib.config_hash(cfg)
        print(json.dumps({k: v for k, v in res.items() if k != "train"}, default=str))
        (Path(args.workdir) / "lab_result.json").write_text(json.dumps(res, default=str, indent=1))
        return 0
    w = dict((kv.split("=")[0], float(kv.split("=")[1])) for kv in args.weights.split(",") if kv) or None
    out = analyze(args.workdir, load_data(args.data), args.k, seed=args.seed, num_steps=args.steps,
                  latest=args.latest, weights=w, overrides=args.set)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
