"""The train step of both stages: the losses of one batch (`compute_losses`), the jitted step
(`make_train_step`), the stage check and the host-side finite check.

Stages (paper sec. 3.3; RESAD_DECISIONS.md):
  * "diffusion" (steps 0 .. S1-1, S1 = training.max_steps or num_epochs * steps_per_epoch):
    L = w_traj L_diff + w_head L_heading + w_cls L_agent_cls + w_box L_agent_box + w_bev L_bev
    (+ the ranker loss when ranker.stage == "joint").
  * "ranker" (steps S1 .. S1+S2-1, S2 = training.ranker_steps, only when ranker.enabled): the rest of
    the model frozen (encoder in inference mode, no updates); L = w_imi L_imitation + w_m L_metric
    with per-metric targets computed on the fly by the jnp PDM scorer on the model's own K samples
    (`training.ranker_source="online"`; the "cached" source is `resad_jax.training.ranker_cache`).

Randomness: the step key is `fold_in(state.rng, state.step)`; resuming at step N reproduces a
straight run exactly (given the same data order, which the data iterator state restores).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from resad_jax import diffusion as diffusion_lib
from resad_jax import residual as residual_lib
from resad_jax.model import resad as model_resad
from resad_jax.model.ranker import ranker_metrics
from resad_jax.pdm import score as pdm_score
from resad_jax.training import losses as losses_lib
from resad_jax.training import state as state_lib
from resad_jax.training.losses import (agent_loss, bev_semantic_loss, diffusion_loss, ranker_ensemble_loss,
                                       ranker_imitation_targets)
from resad_jax.training.sharding import batch_sharding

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
# Model access (the model interface: resad_jax/model/interface.py), references
# --------------------------------------------------------------------------


def ranker_metric_names(config) -> tuple[str, ...]:
    """PDM sub-metrics the ranker predicts (and the scorer must provide) for this config."""
    return tuple(ranker_metrics(config))


def make_references(key, ego_status: jax.Array, config, num_modes: int) -> jax.Array:
    """K (perturbed) inertial references [B, K, T, 2] (ego frame, metres) from ego_status [B, 8].

    v0 = ego_status[..., 4:6] (vx, vy). IRP (`residual.use_perturbation`) draws K perturbed
    velocities; without it every mode gets the unperturbed reference. Without residual modelling
    (`model.residual_modelling=False`) the references are zeros (the model predicts the trajectory).
    One definition: the model's `resad.make_references` (sampling uses the same function).
    """
    return model_resad.make_references(config, jnp.asarray(ego_status), key, num_modes)


# --------------------------------------------------------------------------
# Stages (the optimizer and the TrainState are in resad_jax/training/state.py)
# --------------------------------------------------------------------------


def check_stages(config) -> None:
    """Refuses a config whose ranker would never be trained (ranker.enabled, stage "second",
    training.ranker_steps 0): it would pick with a randomly initialised ranker."""
    if config.ranker.enabled and config.ranker.stage == "second" and config.training.ranker_steps <= 0:
        raise ValueError("ranker.enabled=true with ranker.stage='second' needs training.ranker_steps > 0 (it is "
                         f"{config.training.ranker_steps}): the ranker would never be trained and would pick at "
                         "random; set training.ranker_steps, ranker.stage=joint, or ranker.enabled=false")
    t = config.training
    if config.ranker.vocabulary_size != 0 and not (config.ranker.enabled and config.ranker.stage == "second"
                                                   and t.ranker_source == "cached"):
        raise ValueError(f"ranker.vocabulary_size={config.ranker.vocabulary_size} adds trajectories to the cached "
                         "ranker stage's rows; it needs ranker.enabled=true, ranker.stage='second' and "
                         f"training.ranker_source='cached' (got {config.ranker.enabled}, {config.ranker.stage!r}, "
                         f"{t.ranker_source!r})")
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
            t = jax.random.randint(k_t, r_t.shape[:2], diffusion_lib.train_t_min(config.diffusion),
                                   schedule.num_timesteps)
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
        logits = m.rank(variables, cands, context, train=True, key=k_rank, members=True)
        imi = ranker_imitation_targets(config, cands[..., :2], gt[..., :2], scores)
        terms.update(ranker_ensemble_loss(logits, imi, {n: jax.lax.stop_gradient(scores[n]) for n in names}))
    w = loss_weights(config)
    total = sum(w[k] * v for k, v in terms.items())
    return total, (terms, new_stats)


# --------------------------------------------------------------------------
# The jitted step
# --------------------------------------------------------------------------


def make_train_step(config, tx, mesh: Mesh, state_shard, stage: str, model, donate: bool = True):
    """The jitted step `(state, batch) -> (state, metrics)` for one stage.

    metrics: the unweighted loss terms, `loss` (weighted total), `grad_norm`, `lr_step` (the step).
    The diffusion stage also updates the body's moving average when the state has one
    (training.ema_decay; its n-th update is the one after step n, n = state.step).
    Non-finite values are not raised here (jit); the loop checks them (see `check_finite`).
    """
    schedule = diffusion_lib.make_schedule(config.diffusion.num_timesteps, config.diffusion.schedule,
                                           config.diffusion.beta_start, config.diffusion.beta_end)
    ema = state_lib.ema_decay(config)

    def step_fn(state: state_lib.TrainState, batch):
        key = jax.random.fold_in(state.rng, state.step)
        grad_fn = jax.value_and_grad(compute_losses, has_aux=True)
        (total, (terms, new_stats)), grads = grad_fn(state.params, state.batch_stats, batch, key, state.prnorm,
                                                     config=config, schedule=schedule, stage=stage, model=model)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = dict(terms, loss=total, grad_norm=optax.tree.norm(grads))
        new = state.replace(step=state.step + 1, params=params, batch_stats=new_stats, opt_state=opt_state)
        if stage == "diffusion" and state.ema is not None:  # the body's average (training.ema_decay)
            new = new.replace(ema=state_lib.update_ema(state.ema, params, new_stats, ema, state.step))
        return new, metrics

    rep = NamedSharding(mesh, P())
    return jax.jit(step_fn, in_shardings=(state_shard, batch_sharding(mesh)), out_shardings=(state_shard, rep),
                   donate_argnums=(0,) if donate else ())


def check_finite(step: int, metrics: Mapping[str, Any]) -> dict[str, float]:
    """Host-side check of one step's metrics; raises NonFiniteError naming the step and the term."""
    vals = {k: float(v) for k, v in jax.device_get(dict(metrics)).items()}
    if not all(math.isfinite(v) for v in vals.values()):
        raise NonFiniteError(step, vals)
    return vals

