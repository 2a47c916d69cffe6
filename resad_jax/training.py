"""Training: the losses, the jitted train step (stages), mesh + sharding, PRNorm fit, the ranker caches.

The loop that trains and validates is `resad_jax.experiment.train_and_evaluate(config, workdir)`
(what `train.py` calls); the TrainState, the step plan and the optimizer are in `resad_jax.state`;
the model factory is `resad_jax.model.factory.default_model`. This module imports neither the
checkpoints nor the evaluation (the layers above it). Old names that moved are still importable from
here for one release, with a DeprecationWarning (`__getattr__` at the end).

Stages (paper sec. 3.3; RESAD_DECISIONS.md):
  * "diffusion" (steps 0 .. S1-1, S1 = training.max_steps or num_epochs * steps_per_epoch):
    L = w_traj L_diff + w_head L_heading + w_cls L_agent_cls + w_box L_agent_box + w_bev L_bev
    (+ the ranker loss when ranker.stage == "joint").
  * "ranker" (steps S1 .. S1+S2-1, S2 = training.ranker_steps, only when ranker.enabled): the rest of
    the model frozen (encoder in inference mode, no updates); L = w_imi L_imitation + w_m L_metric
    with per-metric targets computed on the fly by the jnp PDM scorer on the model's own K samples
    (`training.ranker_source="online"`), or, with "cached", computed once at the start of the stage
    for `training.ranker_draws` draws per train scene and saved in W/ranker_cache.npz; the steps then
    train the ranker alone on minibatches of that cache and the stage's validations re-rank cached
    validation candidates (`build_ranker_cache`, `validate_from_cache`).

One optimizer state for both stages: `optax.multi_transform` over two parameter groups ("main", and
"ranker" = every parameter under a path component containing "ranker"), each an AdamW with its own
warm-up + cosine schedule wrapped in a gate that passes zero updates (and leaves its state untouched)
outside the group's active steps. So the checkpoint layout never changes between stages.

Randomness: the step key is `fold_in(state.rng, state.step)`; resuming at step N reproduces a
straight run exactly (given the same data order, which the data iterator state restores).

Sharding: a `Mesh` over all devices with axes ("data", "model"); batches are sharded over "data",
parameters replicated (or, with training.mesh_model_axis > 1, each parameter's largest divisible
dimension split over "model"). The global batch (data.batch_size) is independent of the device
count; each process builds its share (batch_size / process_count) from its own data shard.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from resad_jax import deprecation
from resad_jax import config as config_lib
from resad_jax import diffusion as diffusion_lib
from resad_jax import losses as losses_lib
from resad_jax import residual as residual_lib
from resad_jax import state as state_lib
from resad_jax.losses import (agent_loss, bev_semantic_loss, diffusion_loss, imitation_targets,  # noqa: F401
                              ranker_imitation_targets, ranker_loss)
from resad_jax.model import resad as model_resad
from resad_jax.model.ranker import ranker_metrics, selection_score, summarize_picks
from resad_jax.pdm import score as pdm_score
from resad_jax.pdm.tables import SCORE_KEY

FEATURE_KEYS = ("camera", "lidar_bev", "ego_status")
TARGET_KEYS = ("trajectory", "agent_states", "agent_labels", "bev_semantic")


class NonFiniteError(FloatingPointError):
    """A loss term or the gradient became NaN/inf. `.step` and `.terms` name what and when."""

    def __init__(self, step: int, terms: Mapping[str, float]):
        self.step, self.terms = step, dict(terms)
        bad = [k for k, v in terms.items() if not math.isfinite(v)]
        super().__init__(f"non-finite value at step {step}: {', '.join(bad)} "
                         f"(all terms: {', '.join(f'{k}={v:.4g}' for k, v in terms.items())})")


# --------------------------------------------------------------------------
# Model access (the model interface: resad_jax/model/interface.py)
# --------------------------------------------------------------------------


def ranker_metric_names(config) -> tuple[str, ...]:
    """PDM sub-metrics the ranker predicts (and the scorer must provide) for this config."""
    return tuple(ranker_metrics(config))


# --------------------------------------------------------------------------
# References, PRNorm fit
# --------------------------------------------------------------------------


def make_references(key, ego_status: jax.Array, config, num_modes: int) -> jax.Array:
    """K (perturbed) inertial references [B, K, T, 2] (ego frame, metres) from ego_status [B, 8].

    v0 = ego_status[..., 4:6] (vx, vy). IRP (`residual.use_perturbation`) draws K perturbed
    velocities; without it every mode gets the unperturbed reference. Without residual modelling
    (`model.residual_modelling=False`) the references are zeros (the model predicts the trajectory).
    One definition: the model's `resad.make_references` (sampling uses the same function).
    """
    return model_resad.make_references(config, jnp.asarray(ego_status), key, num_modes)


def prnorm_granularity(config) -> str:
    """`residual.prnorm_granularity` with PRNorm on; "per_axis" (vanilla min-max) with it off."""
    return config.residual.prnorm_granularity if config.residual.use_prnorm else "per_axis"


def fit_prnorm_stats(batches, config) -> tuple[residual_lib.PRNormStats, dict]:
    """Fits PRNorm on an iterable of numpy batches with `ego_status` [B, 8] and `trajectory` [B, T, 3].

    Residuals are taken against the perturbed references (`residual.fit_with_perturbation`,
    `residual.fit_draws_per_scene` draws per sample, keyed by the training seed) as the model sees
    them. Returns (stats, info) with info = {num_samples, outside_fraction}: the share of normalized
    values outside [-gamma, gamma] (0 by construction on the fit data; reported for other splits).
    """
    r = config.residual
    fitter = residual_lib.PRNormFitter(gamma=r.gamma, granularity=prnorm_granularity(config), eps=r.eps)
    key = jax.random.PRNGKey(config.training.seed + 7919)
    draws = r.fit_draws_per_scene if (r.fit_with_perturbation and r.use_perturbation) else 1
    fit_cfg = config if (r.fit_with_perturbation or not r.use_perturbation) else dataclasses.replace(
        config, residual=dataclasses.replace(r, use_perturbation=False))
    refs_fn = jax.jit(lambda k, e: make_references(k, e, fit_cfg, draws))
    n = 0
    for i, batch in enumerate(batches):
        gt = np.asarray(batch["trajectory"], np.float32)[..., :2]
        refs = np.asarray(refs_fn(jax.random.fold_in(key, i), jnp.asarray(batch["ego_status"], jnp.float32)))
        fitter.update(gt[:, None] - refs)
        n += gt.shape[0]
    if n == 0:
        raise ValueError("fit_prnorm_stats: the train split yielded no samples")
    return fitter.result(), {"num_samples": n, "granularity": fitter.granularity, "draws_per_sample": draws}


def load_or_fit_prnorm(workdir: Path, config, batches_fn: Callable[[], Any]) -> residual_lib.PRNormStats:
    """PRNorm stats cached in `workdir/prnorm.json` (keyed by the data root and the fields that change
    them); fits on `batches_fn()` when missing or stale."""
    r = config.residual
    key = {"data_root": str(Path(config.data.data_root).absolute()), "split": config.data.train_split,
           "filter": config.data.train_scene_filter, "granularity": prnorm_granularity(config), "gamma": r.gamma,
           "eps": r.eps, "sigma_v": list(r.sigma_v), "perturb": r.use_perturbation and r.fit_with_perturbation,
           "draws": r.fit_draws_per_scene, "lateral": r.lateral_velocity, "residual": config.model.residual_modelling,
           "seed": config.training.seed}
    if config.training.ranker_holdout:  # the fit skips the held-out logs (absent at 0: older keys stay valid)
        key["ranker_holdout"] = config.training.ranker_holdout
    if r.sigma_full_speed > 0:  # the fit's perturbations are speed-relative (absent when off, as above)
        key["sigma_full_speed"], key["sigma_min_scale"] = r.sigma_full_speed, r.sigma_min_scale
    path = Path(workdir) / "prnorm.json"
    if path.exists():
        cached = json.loads(path.read_text())
        if cached.get("key") == key:
            return residual_lib.PRNormStats.from_dict(cached["stats"])
        print(f"[train] {path} was fit with other settings; refitting", file=sys.stderr)
    t0 = time.perf_counter()
    stats, info = fit_prnorm_stats(batches_fn(), config)
    info["seconds"] = round(time.perf_counter() - t0, 2)
    if jax.process_index() == 0:
        path.write_text(json.dumps({"key": key, "stats": stats.to_dict(), "info": info}, indent=2))
    print(f"[train] PRNorm fit on {info['num_samples']} samples ({info['granularity']}, {info['seconds']} s)",
          file=sys.stderr)
    return stats


# --------------------------------------------------------------------------
# Stages (the optimizer and the TrainState are in resad_jax/state.py)
# --------------------------------------------------------------------------


def check_stages(config) -> None:
    """Refuses a config whose ranker would never be trained (ranker.enabled, stage "second",
    training.ranker_steps 0): it would pick with a randomly initialised ranker."""
    if config.ranker.enabled and config.ranker.stage == "second" and config.training.ranker_steps <= 0:
        raise ValueError("ranker.enabled=true with ranker.stage='second' needs training.ranker_steps > 0 (it is "
                         f"{config.training.ranker_steps}): the ranker would never be trained and would pick at "
                         "random; set training.ranker_steps, ranker.stage=joint, or ranker.enabled=false")
    t = config.training
    if t.ranker_holdout > 0 and not (config.ranker.enabled and config.ranker.stage == "second"
                                     and t.ranker_source == "cached"):
        raise ValueError(f"training.ranker_holdout={t.ranker_holdout} holds train logs out for the cached ranker "
                         "stage; it needs ranker.enabled=true, ranker.stage='second' and "
                         f"training.ranker_source='cached' (got {config.ranker.enabled}, {config.ranker.stage!r}, "
                         f"{t.ranker_source!r}), else those logs would train nothing")



# --------------------------------------------------------------------------
# Losses of one batch
# --------------------------------------------------------------------------


def loss_weights(config) -> dict[str, float]:
    lw = config.loss
    return {"trajectory": lw.trajectory_weight, "heading": lw.heading_weight, "agent_class": lw.agent_class_weight,
            "agent_box": lw.agent_box_weight, "bev_semantic": lw.bev_semantic_weight,
            "ranker_imitation": lw.ranker_imitation_weight, "ranker_metric": lw.ranker_metric_weight,
            "mode_score": lw.mode_score_weight}


def _features(batch):
    return {k: batch[k] for k in FEATURE_KEYS}


def compute_losses(params, batch_stats, batch, key, prnorm, *, config, schedule, stage: str, model):
    """Weighted total loss and its terms for one batch.

    Args:
      batch: dict with the features, targets and (for the ranker) `scoring` (a batched ScoringScene),
        leading dim B.
      stage: "diffusion" or "ranker" (see the module docstring).
    Returns:
      (total, (terms dict of unweighted scalars, new batch_stats)).
    """
    m = model
    k_enc, k_ref, k_t, k_noise, k_dec, k_sample, k_rank = jax.random.split(key, 7)
    variables = {"params": params, "batch_stats": batch_stats}
    train_body = stage == "diffusion"
    terms: dict[str, jax.Array] = {}
    gt = batch["trajectory"]
    k_modes = config.training.num_modes
    if train_body:
        diffusion_head = config.model.trajectory_head == "diffusion"
        if diffusion_head:
            refs = make_references(k_ref, batch["ego_status"], config, k_modes)
        else:  # the MLP head predicts one trajectory / residual w.r.t. the unperturbed reference
            refs = make_references(k_ref, batch["ego_status"], dataclasses.replace(
                config, residual=dataclasses.replace(config.residual, use_perturbation=False)), 1)
        r = gt[:, None, :, :2] - refs
        r_t = residual_lib.normalize(r, prnorm)
        if diffusion_head:
            t = jax.random.randint(k_t, r_t.shape[:2], 0, schedule.num_timesteps)
            z_t = diffusion_lib.q_sample(schedule, r_t, t, jax.random.normal(k_noise, r_t.shape, r_t.dtype))
        else:
            t = z_t = None
        context, new_stats = m.train_forward(variables, _features(batch), z_t, t, refs, prnorm, k_dec)
        if diffusion_head:
            # Per-layer outputs [B, K, L, T, ...] of the cascaded decoder: DiffusionDrive sums the layers.
            dec = context["decoder"]
            preds = [dec["residual"][:, :, i] for i in range(dec["residual"].shape[2])]
            heads = [dec["heading"][:, :, i] for i in range(dec["heading"].shape[2])]
            space = config.loss.space
            to_metres = lambda p: residual_lib.denormalize(p, prnorm)  # noqa: E731
        else:
            mlp = context["mlp"]
            mlp = mlp["trajectory"] if isinstance(mlp, dict) else mlp  # [B, T, 3]
            preds, heads = [mlp[:, None, :, :2]], [mlp[:, None, :, 2]]
            # The MLP head outputs a normalized residual with PRNorm on, metres without (resad.py).
            space = "normalized" if config.residual.use_prnorm else "metric_raw"
            to_metres = (lambda p: residual_lib.denormalize(p, prnorm)) if config.residual.use_prnorm else (lambda p: p)
        traj, heading = 0.0, 0.0
        for p_out, h in zip(preds, heads):
            if space == "normalized":
                pred, tgt = p_out, r_t
            elif space == "metric":
                pred, tgt = residual_lib.denormalize(p_out, prnorm), r
            else:
                pred, tgt = p_out, r
            d = diffusion_loss(pred, tgt, h, gt[..., 2], pred_xy=to_metres(p_out) + refs, target_xy=gt[..., :2],
                               assignment=config.loss.assignment, mode_reduction=config.loss.mode_reduction)
            traj, heading = traj + d["trajectory"], heading + d["heading"]
        terms["trajectory"], terms["heading"] = traj, heading
        if diffusion_head and config.loss.mode_score_weight > 0 and "logit" in dec:
            # The decoder's per-mode score (the M0 pick): DiffusionDrive's classification of the mode
            # closest to the GT, per layer (summed like the regression).
            terms["mode_score"] = sum(
                losses_lib.mode_score_loss(dec["logit"][:, :, i], to_metres(p_out) + refs, gt[..., :2])
                for i, p_out in enumerate(preds))
        terms.update(agent_loss(context["agent_states"], context["agent_logits"], batch["agent_states"],
                                batch["agent_labels"], config.loss.agent_class_weight, config.loss.agent_box_weight))
        terms["bev_semantic"] = bev_semantic_loss(context["bev_semantic_logits"], batch["bev_semantic"])
    else:
        context, _ = m.encode(variables, _features(batch), train=False, key=k_enc)
        context = jax.lax.stop_gradient(context)
        new_stats = batch_stats
    use_ranker = config.ranker.enabled and (stage == "ranker" or config.ranker.stage == "joint")
    if use_ranker:
        sample = m.sample(variables, jax.lax.stop_gradient(context), batch["ego_status"], k_sample, k_modes,
                          config.evaluation.num_steps, prnorm)
        cands = jax.lax.stop_gradient(sample["candidates"])
        scores = pdm_score.score_candidates(batch["scoring"], cands, config.scoring.version)
        names = ranker_metric_names(config)
        logits = m.rank(variables, cands, context, train=True, key=k_rank)
        imi = ranker_imitation_targets(config, cands[..., :2], gt[..., :2], scores)
        terms.update(ranker_loss(logits, imi, {n: jax.lax.stop_gradient(scores[n]) for n in names}))
    w = loss_weights(config)
    total = sum(w[k] * v for k, v in terms.items())
    return total, (terms, new_stats)


# --------------------------------------------------------------------------
# Mesh, sharding, the jitted step
# --------------------------------------------------------------------------


def make_mesh(model_axis: int = 1, devices=None) -> Mesh:
    """Mesh ("data", "model") over all (global) devices."""
    devices = np.asarray(jax.devices() if devices is None else devices)
    n = devices.size
    if model_axis < 1 or n % model_axis:
        raise ValueError(f"training.mesh_model_axis={model_axis} must divide the device count {n}")
    return Mesh(devices.reshape(n // model_axis, model_axis), ("data", "model"))


def param_sharding(tree, mesh: Mesh):
    """Replicated, or with a 'model' axis > 1: each leaf's last dim divisible by it split over 'model'."""
    size = mesh.shape["model"]

    def spec(x):
        shape = np.shape(x)
        if size > 1:
            for d in range(len(shape) - 1, -1, -1):
                if shape[d] % size == 0 and shape[d] >= size:
                    parts = [None] * len(shape)
                    parts[d] = "model"
                    return NamedSharding(mesh, P(*parts))
        return NamedSharding(mesh, P())

    return jax.tree.map(spec, tree)


def state_sharding(state: state_lib.TrainState, mesh: Mesh):
    rep = NamedSharding(mesh, P())
    return state_lib.TrainState(step=rep, params=param_sharding(state.params, mesh),
                      batch_stats=jax.tree.map(lambda _: rep, state.batch_stats),
                      opt_state=param_sharding(state.opt_state, mesh), rng=rep,
                      prnorm=jax.tree.map(lambda _: rep, state.prnorm))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P("data"))


def local_batch_size(config, mesh: Mesh | None = None) -> int:
    """This process's share of the global batch (data.batch_size); checks divisibility."""
    b = config.data.batch_size
    pc = jax.process_count()
    ndata = (mesh.shape["data"] if mesh is not None else jax.device_count())
    if b % pc or b % ndata:
        raise ValueError(f"data.batch_size={b} must be divisible by the process count ({pc}) and the "
                         f"number of data-parallel devices ({ndata})")
    return b // pc


def shard_batch(batch, mesh: Mesh):
    """Host-local numpy batch (this process's rows) -> global jax arrays sharded over 'data'."""
    sharding = batch_sharding(mesh)
    return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), batch)


def make_train_step(config, tx, mesh: Mesh, state_shard, stage: str, model, donate: bool = True):
    """The jitted step `(state, batch) -> (state, metrics)` for one stage.

    metrics: the unweighted loss terms, `loss` (weighted total), `grad_norm`, `lr_step` (the step).
    Non-finite values are not raised here (jit); the loop checks them (see `check_finite`).
    """
    schedule = diffusion_lib.make_schedule(config.diffusion.num_timesteps, config.diffusion.schedule,
                                           config.diffusion.beta_start, config.diffusion.beta_end)

    def step_fn(state: state_lib.TrainState, batch):
        key = jax.random.fold_in(state.rng, state.step)
        grad_fn = jax.value_and_grad(compute_losses, has_aux=True)
        (total, (terms, new_stats)), grads = grad_fn(state.params, state.batch_stats, batch, key, state.prnorm,
                                                     config=config, schedule=schedule, stage=stage, model=model)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = dict(terms, loss=total, grad_norm=optax.tree.norm(grads))
        new = state.replace(step=state.step + 1, params=params, batch_stats=new_stats, opt_state=opt_state)
        return new, metrics

    rep = NamedSharding(mesh, P())
    return jax.jit(step_fn, in_shardings=(state_shard, batch_sharding(mesh)), out_shardings=(state_shard, rep),
                   donate_argnums=(0,) if donate else ())


# --------------------------------------------------------------------------
# The ranker stage from a cache of scored candidates (training.ranker_source="cached")
# --------------------------------------------------------------------------

RANKER_CONTEXT_KEYS = ("scene_tokens", "ego_status", "agent_tokens", "bev_feature", "agent_states", "agent_logits")
RANKER_CACHE_FILE = "ranker_cache.npz"


def ranker_context_keys(config) -> tuple[str, ...]:
    """The encoder outputs the ranker reads (`ranker.context`)."""
    if config.ranker.context != "perception":
        return ("scene_tokens", "ego_status")
    return RANKER_CONTEXT_KEYS + (("bev_semantic_logits",) if config.ranker.semantic_at_waypoints else ())


_CANDIDATE_PROGRAMS: dict = {}


def make_candidate_program(config, model, num_modes: int, num_steps: int, version: str | None = None):
    """jit((variables, features, trajectory [B, T, 3], scoring, prnorm, key) -> dict) with the body frozen:
    `context` (the ranker's inputs from the encoder, eval mode), `candidates` [B, K, T, 3] (K samples,
    DDIM `num_steps`, drawn exactly as `plan` draws them for that key), `imitation` [B, K] (soft
    targets), `targets` {metric: [B, K]} (the jnp PDM scorer's sub-scores, `scoring.version`) and `score`
    [B, K] (PDMS / EPDMS of `version`, default `scoring.version`): what one online ranker step computes
    before the ranker, and what a validation computes before ranking. One program per (model, K, steps,
    versions), shared by the train cache and the validation cache when their shapes agree."""
    names = ranker_metric_names(config)
    train_version = config.scoring.version
    version = version or train_version
    keys = tuple(getattr(model, "ranker_context_keys", None) or ranker_context_keys(config))
    cache_key = (id(model), config_lib.config_hash(config), num_modes, num_steps, version)
    if cache_key in _CANDIDATE_PROGRAMS:
        return _CANDIDATE_PROGRAMS[cache_key][1]

    def fn(variables, features, trajectory, scoring, prnorm, key):
        ctx, _ = model.encode(variables, features, train=False, key=None)
        sample = model.sample(variables, ctx, features["ego_status"], key, num_modes, num_steps, prnorm)
        cands = sample["candidates"]
        scores = pdm_score.score_candidates(scoring, cands, train_version)
        final = scores if version == train_version else pdm_score.score_candidates(scoring, cands, version)
        out = {"context": {k: ctx[k] for k in keys}, "candidates": cands,
               "imitation": ranker_imitation_targets(config, cands[..., :2], trajectory[..., :2], scores),
               "targets": {n: scores[n] for n in names}, "score": final.get(SCORE_KEY[version])}
        if "mode_logits" in sample:
            out["mode_logits"] = sample["mode_logits"]
        return out

    if len(_CANDIDATE_PROGRAMS) > 4:
        _CANDIDATE_PROGRAMS.clear()
    _CANDIDATE_PROGRAMS[cache_key] = (model, jax.jit(fn))  # the model is kept so its id stays unique
    return _CANDIDATE_PROGRAMS[cache_key][1]


def build_validation_cache(config, variables, prnorm, data, model) -> dict:
    """Candidates, context and scores of the validation scenes (this process's share) drawn exactly as
    `evaluation.validate` draws them (same keys, K_infer, DDIM steps, metric version), for validations
    of the ranker stage, where only the ranker changes: {"context", "candidates", "score" [S, K],
    "targets" {metric: [S, K]} (the ranker's sub-metric targets, `scoring.version`), "mode_logits" [S, K]
    (the decoder's per-mode score, when the model gives one)}."""
    e = config.evaluation
    fn = make_candidate_program(config, model, e.k_infer, e.num_steps, e.version)
    key = jax.random.PRNGKey(config.training.seed)
    parts = []
    for bi, (batch, _toks, mask) in enumerate(data.eval_batches(config.data.val_split, e.batch_size,
                                                                config.training.eval_max_scenes)):
        feats = {k: jnp.asarray(batch[k]) for k in FEATURE_KEYS}
        out = fn(variables, feats, jnp.asarray(batch["trajectory"]), batch["scoring"], prnorm, jax.random.fold_in(key, bi))
        keep = np.asarray(mask, bool)
        out = jax.device_get({k: out[k] for k in ("context", "candidates", "score", "targets", "mode_logits")
                              if k in out})
        parts.append(jax.tree.map(lambda x: np.asarray(x)[keep], out))
    return jax.tree.map(lambda *xs: np.concatenate(xs), *parts)


def validate_from_cache(config, variables, cache: dict, model) -> dict:
    """`evaluation.validate`'s summary (`summarize_picks`) from a `build_validation_cache`: the ranker ranks
    the cached candidates, each pick's score is read from the cached scores (the decoder's pick from the
    cached per-mode scores)."""
    selections = {}
    if len(cache["candidates"]) and config.ranker.enabled:
        logits = model.rank(variables, jnp.asarray(cache["candidates"]), jax.tree.map(jnp.asarray, cache["context"]),
                            train=False, key=None)
        select = getattr(model, "selection", None)
        selections["ranker"] = np.asarray(selection_score(logits, config) if select is None else select(logits))
    elif config.ranker.enabled:
        selections["ranker"] = np.zeros(np.shape(cache["score"]))
    if "mode_logits" in cache:
        selections["decoder"] = np.asarray(cache["mode_logits"])
    return summarize_picks(config, cache["score"], selections)


def _flatten_cache(tree: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            out.update(_flatten_cache(v, f"{prefix}{k}/"))
        else:
            out[prefix + k] = v
    return out


def _unflatten_cache(flat: Mapping[str, np.ndarray]) -> dict:
    out: dict = {}
    for k, v in flat.items():
        node = out
        *parents, leaf = k.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = v
    return out


def ranker_scene_batches(config, data, batch_size: int):
    """(eval-style batches, number of scenes, what they are) the cached ranker stage draws candidates on:
    the held-out train logs (training.ranker_holdout > 0, the source's `ranker_batches`) or the whole
    train split."""
    split = config.data.train_split
    if config.training.ranker_holdout > 0:
        if not hasattr(data, "ranker_batches"):
            raise ValueError(f"training.ranker_holdout={config.training.ranker_holdout} needs a data source that "
                             f"holds train logs out (resad_jax.data.source.NavsimSource); {type(data).__name__} "
                             "has no ranker_batches")
        return (data.ranker_batches(batch_size), data.num_ranker_scenes,
                f"the train logs held out for the ranker (split {split!r})")
    return data.eval_batches(split, batch_size), data.num_scenes(split), f"the train split {split!r}"


def build_ranker_cache(config, variables, prnorm, data, model, *, seed: int = 0, progress: bool = True) -> dict:
    """Scored candidates of every train scene (this process's share; with training.ranker_holdout > 0
    only the held-out logs' scenes, `ranker_scene_batches`), `training.ranker_draws` draws of
    K_train candidates each (fresh noise and IRP draws per draw), as host arrays [N * draws, ...]:
    {"context": {...}, "candidates", "imitation", "targets": {metric: ...}}."""
    t, e = config.training, config.evaluation
    if t.ranker_draws < 1:
        raise ValueError(f"training.ranker_draws must be >= 1 with ranker_source='cached', got {t.ranker_draws}")
    batches, num_scenes, where = ranker_scene_batches(config, data, e.batch_size)
    fn = make_candidate_program(config, model, t.num_modes, e.num_steps)
    base = jax.random.fold_in(jax.random.PRNGKey(seed), 0x52414E4B)  # "RANK"
    parts, t0, done = [], time.perf_counter(), 0
    total = t.ranker_draws * num_scenes
    # Each batch is read (sensors decoded, features built, scoring scenes stacked) once and sampled
    # `ranker_draws` times: the host work does not grow with the draws.
    for bi, (batch, _toks, mask) in enumerate(batches):
        feats = {k: jnp.asarray(batch[k]) for k in FEATURE_KEYS}
        traj = jnp.asarray(batch["trajectory"])
        keep = np.asarray(mask, bool)
        for d in range(t.ranker_draws):
            out = fn(variables, feats, traj, batch["scoring"], prnorm, jax.random.fold_in(jax.random.fold_in(base, d), bi))
            out = {k: out[k] for k in ("context", "candidates", "imitation", "targets")}
            parts.append(jax.tree.map(lambda x: np.asarray(x)[keep], jax.device_get(out)))
            done += int(keep.sum())
        if progress and jax.process_index() == 0:
            rate = done / max(time.perf_counter() - t0, 1e-9)
            sys.stderr.write(f"\r[train] ranker cache: {done}/{total} scene draws scored ({t.ranker_draws} per "
                             f"scene), {rate:.1f} draws/s   ")
    if progress and jax.process_index() == 0:
        sys.stderr.write("\n")
    if not parts:
        raise ValueError(f"ranker cache: {where} gave no scenes")
    return jax.tree.map(lambda *xs: np.concatenate(xs), *parts)


def load_or_build_ranker_cache(workdir: Path, config, variables, prnorm, data, model, plan: state_lib.StepPlan,
                               progress: bool = True) -> tuple[dict, float]:
    """The ranker cache of this workdir (built at the start of the ranker stage and saved in
    `<workdir>/ranker_cache.npz`, so a resumed run does not rebuild it), keyed by the config hash and
    the diffusion-stage length (the frozen body it was sampled from). Returns (cache, build seconds;
    0 when loaded)."""
    path = Path(workdir) / (RANKER_CACHE_FILE if jax.process_count() == 1
                            else f"ranker_cache.p{jax.process_index()}.npz")
    # What the cached candidates depend on: everything but the ranker stage's length and the loop's
    # bookkeeping (so a longer ranker stage, another ranker clip or selection weights reuse the cache).
    t = config.training
    key_config = dataclasses.replace(config, training=dataclasses.replace(
        t, ranker_steps=0, eval_every_steps=0, log_every_steps=0, checkpoint_every_steps=0, keep_checkpoints=0,
        ranker_grad_clip_norm=0.0),
        ranker=dataclasses.replace(config.ranker, **{f"weight_{m}": 0.0 for m in
                                                     ("imitation", "nc", "dac", "ep", "ttc", "c", "ddc", "tlc", "lk")}))
    key = f"{config_lib.config_hash(key_config)}:{plan.diffusion_steps}"
    if path.exists():
        try:
            with np.load(path, allow_pickle=False) as z:
                if str(z["__key__"]) == key:
                    return _unflatten_cache({k: z[k] for k in z.files if k != "__key__"}), 0.0
            print(f"[train] {path} was built for another config or diffusion stage; rebuilding", file=sys.stderr)
        except (OSError, ValueError, KeyError) as err:
            print(f"[train] {path} is unreadable ({err}); rebuilding", file=sys.stderr)
    t0 = time.perf_counter()
    cache = build_ranker_cache(config, variables, prnorm, data, model, seed=config.training.seed, progress=progress)
    seconds = time.perf_counter() - t0
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, __key__=np.asarray(key), **_flatten_cache(cache))
    os.replace(tmp, path)
    n = len(cache["candidates"])
    if jax.process_index() == 0:
        print(f"[train] ranker cache: {n} scene draws x {cache['candidates'].shape[1]} candidates in {seconds:.1f} s "
              f"-> {path}", file=sys.stderr, flush=True)
    return cache, seconds


def cached_ranker_batch(cache: dict, index: int, batch_size: int, seed: int) -> dict:
    """Minibatch `index` (0-based within the ranker stage) of the cache: consecutive slices of one random
    permutation per epoch (seeded by (seed, epoch)), so a resumed run continues the same sequence."""
    n = len(cache["candidates"])
    rows = []
    for j in range(batch_size):
        epoch, i = divmod(index * batch_size + j, n)
        rows.append(int(_epoch_permutation(seed, epoch, n)[i]))
    idx = np.asarray(rows)
    return jax.tree.map(lambda x: x[idx], cache)


_PERMS: dict = {}


def _epoch_permutation(seed: int, epoch: int, n: int) -> np.ndarray:
    k = (seed, epoch, n)
    if k not in _PERMS:
        if len(_PERMS) > 8:
            _PERMS.clear()
        _PERMS[k] = np.random.default_rng((seed, 0x52414E4B, epoch)).permutation(n)
    return _PERMS[k]


def cached_ranker_loss(params, batch_stats, batch, key, *, config, model):
    """(weighted ranker loss, its terms) of a `cached_ranker_batch`, the ranker's dropout on."""
    w = loss_weights(config)
    logits = model.rank({"params": params, "batch_stats": batch_stats}, batch["candidates"], batch["context"],
                        train=True, key=key)
    terms = ranker_loss(logits, batch["imitation"], batch["targets"])
    return sum(w[k] * v for k, v in terms.items()), terms


def make_cached_ranker_step(config, tx, mesh: Mesh, state_shard, model, donate: bool = True):
    """The jitted ranker-stage step on a cached minibatch (`cached_ranker_batch`): the ranker's forward
    (dropout on) and loss only; same optimizer and metrics as the online ranker step."""

    def step_fn(state: state_lib.TrainState, batch):
        key = jax.random.fold_in(state.rng, state.step)
        (total, terms), grads = jax.value_and_grad(cached_ranker_loss, has_aux=True)(
            state.params, state.batch_stats, batch, key, config=config, model=model)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = dict(terms, loss=total, grad_norm=optax.tree.norm(grads))
        return state.replace(step=state.step + 1, params=params, opt_state=opt_state), metrics

    rep = NamedSharding(mesh, P())
    return jax.jit(step_fn, in_shardings=(state_shard, batch_sharding(mesh)), out_shardings=(state_shard, rep),
                   donate_argnums=(0,) if donate else ())


def check_finite(step: int, metrics: Mapping[str, Any]) -> dict[str, float]:
    """Host-side check of one step's metrics; raises NonFiniteError naming the step and the term."""
    vals = {k: float(v) for k, v in jax.device_get(dict(metrics)).items()}
    if not all(math.isfinite(v) for v in vals.values()):
        raise NonFiniteError(step, vals)
    return vals


# --------------------------------------------------------------------------
# Names that moved (importable from here for one release)
# --------------------------------------------------------------------------

_MOVED = {
    **{n: "resad_jax.state" for n in ("TrainState", "StepPlan", "make_step_plan", "make_optimizer",
                                      "clip_by_group_norm", "param_labels", "create_train_state", "_gated",
                                      "_schedule")},
    "default_model": "resad_jax.model.factory",
    "score_candidates": "resad_jax.pdm.score",
    **{n: "resad_jax.experiment" for n in ("train_and_evaluate", "_Progress", "_mean_metrics", "_tensorboard",
                                           "_write_jsonl", "_check_workdir_config", "_flat_config",
                                           "_report_compile")},
}


__getattr__ = deprecation.forwarder(__name__, _MOVED)
