"""Training: TrainState, the jitted train step (losses, optimizer, stages), mesh + sharding, the loop.

Entry point: :func:`train_and_evaluate(config, workdir)` (what `train.py` calls).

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
from typing import Any, Callable, Iterator, Mapping

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from resad_jax import compile_cache
from resad_jax import config as config_lib
from resad_jax import diffusion as diffusion_lib
from resad_jax import losses as losses_lib
from resad_jax import residual as residual_lib
from resad_jax.losses import agent_loss, bev_semantic_loss, diffusion_loss, imitation_targets, ranker_loss  # noqa: F401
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
# Model access (the model helper's resad.py API, wrapped in one place)
# --------------------------------------------------------------------------


# The train step talks to the model through a small adapter object (`model=`), so the loop is tested
# with a tiny stand-in model and runs the real ResAD through `default_model()`. The adapter API:
#   init(config, key) -> {"params", "batch_stats"}
#   train_forward(variables, features, z_t [B,K,T,2] | None, t [B,K] | None, references [B,K,T,2],
#       prnorm, key) -> (outputs, new batch_stats); outputs = the context dict (aux heads) plus
#       "decoder": dict(residual [B,K,L,T,2] normalized, heading [B,K,L,T]) or "mlp": [B,T,3]
#   encode(variables, features, *, train, key) -> (context dict, batch_stats)      (eval mode)
#   sample(variables, context, ego_status, key, num_modes, num_steps, prnorm)
#       -> dict(candidates [B,K,T,3], references [B,K,T,2], residuals [B,K,T,2] metres)
#   rank(variables, candidates, context, *, train, key) -> dict of logits [B, K] ("imi" + metrics)
#   plan(variables, features, key, *, num_modes, num_steps, prnorm) -> dict(trajectory [B,T,3],
#       candidates [B,K,T,3], references [B,K,T,2], scores [B,K], index [B])
#   plan_from_context(variables, context, key, *, num_modes, num_steps, prnorm) -> as plan


def default_model(config):
    """The adapter over resad_jax.model.resad (see resad_jax/model_adapter.py); the ego-status MLP
    baseline (`model.trajectory_head="ego_mlp"`) has its own (resad_jax/model/ego_mlp.py)."""
    if config.model.trajectory_head == "ego_mlp":
        from resad_jax.model.ego_mlp import EgoStatusMLPModel

        return EgoStatusMLPModel(config)
    from resad_jax.model_adapter import ResADModel

    return ResADModel(config)


def ranker_metric_names(config) -> tuple[str, ...]:
    """PDM sub-metrics the ranker predicts (and the scorer must provide) for this config."""
    from resad_jax.model.ranker import ranker_metrics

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
    from resad_jax.model.resad import make_references as model_references

    return model_references(config, jnp.asarray(ego_status), key, num_modes)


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
# Optimizer and state
# --------------------------------------------------------------------------


def _gated(inner: optax.GradientTransformation, active_fn: Callable[[jax.Array], jax.Array]):
    """Applies `inner` only on steps where `active_fn(count)`; elsewhere zero updates, state unchanged."""

    def init(params):
        return (jnp.zeros([], jnp.int32), inner.init(params))

    def update(updates, state, params=None):
        count, inner_state = state
        active = active_fn(count)
        new_updates, new_inner = inner.update(updates, inner_state, params)
        new_updates = jax.tree.map(lambda u: jnp.where(active, u, jnp.zeros_like(u)), new_updates)
        new_inner = jax.tree.map(lambda n, o: jnp.where(active, n, o), new_inner, inner_state)
        return new_updates, (count + 1, new_inner)

    return optax.GradientTransformation(init, update)


def _schedule(peak: float, end: float, warmup_steps: int, total_steps: int):
    total_steps = max(int(total_steps), 1)
    warmup_steps = int(min(max(warmup_steps, 0), total_steps - 1))
    # DiffusionDrive's WarmupCosLR: linear warm-up from lr/3, cosine to min_lr.
    return optax.warmup_cosine_decay_schedule(peak / 3.0 if warmup_steps else peak, peak, warmup_steps,
                                              total_steps, end_value=end)


def param_labels(params) -> Any:
    """'ranker' for parameters under a path component containing 'ranker', else 'main'."""
    def label(path, _):
        names = [str(getattr(k, "key", getattr(k, "name", k))) for k in path]
        return "ranker" if any("ranker" in n.lower() for n in names) else "main"

    return jax.tree_util.tree_map_with_path(label, params)


@dataclasses.dataclass(frozen=True)
class StepPlan:
    """How many steps each stage runs and the warm-up length (all in optimizer steps)."""

    diffusion_steps: int
    ranker_steps: int
    warmup_steps: int

    @property
    def total_steps(self) -> int:
        return self.diffusion_steps + self.ranker_steps

    @property
    def final_stage(self) -> str:
        """The stage whose checkpoints compete for "best" (the one the exported model comes from)."""
        return "ranker" if self.ranker_steps > 0 else "diffusion"

    def stage(self, step: int) -> str:
        return "diffusion" if step < self.diffusion_steps else "ranker"


def make_step_plan(config, steps_per_epoch: int) -> StepPlan:
    t = config.training
    s1 = t.max_steps if t.max_steps > 0 else int(t.num_epochs * max(steps_per_epoch, 1))
    s2 = t.ranker_steps if config.ranker.enabled else 0
    if s1 < 1:
        raise ValueError(f"training.max_steps / num_epochs give {s1} diffusion steps; need >= 1")
    return StepPlan(s1, s2, int(round(t.warmup_epochs * max(steps_per_epoch, 1))))


def check_stages(config) -> None:
    """Refuses a config whose ranker would never be trained (ranker.enabled, stage "second",
    training.ranker_steps 0): it would pick with a randomly initialised ranker."""
    if config.ranker.enabled and config.ranker.stage == "second" and config.training.ranker_steps <= 0:
        raise ValueError("ranker.enabled=true with ranker.stage='second' needs training.ranker_steps > 0 (it is "
                         f"{config.training.ranker_steps}): the ranker would never be trained and would pick at "
                         "random; set training.ranker_steps, ranker.stage=joint, or ranker.enabled=false")


def make_optimizer(config, params, plan: StepPlan) -> optax.GradientTransformation:
    """AdamW + warm-up/cosine per stage group; global-norm clipping per group (training.grad_clip_norm
    for the body, training.ranker_grad_clip_norm for the ranker; 0 = off)."""
    t = config.training
    s1, s2 = plan.diffusion_steps, plan.ranker_steps
    main = optax.adamw(_schedule(t.learning_rate, t.min_learning_rate, plan.warmup_steps, s1),
                       weight_decay=t.weight_decay)
    joint = config.ranker.stage == "joint"
    ranker_total = s1 + s2 if joint else s2
    ranker_warm = plan.warmup_steps if joint else min(plan.warmup_steps, max(s2 // 10, 0))
    ranker = optax.adamw(_schedule(t.learning_rate, t.min_learning_rate, ranker_warm, ranker_total),
                         weight_decay=t.weight_decay)
    groups = {
        "main": _gated(main, lambda c: c < s1),
        "ranker": _gated(ranker, (lambda c: c < s1 + s2) if joint else (lambda c: (c >= s1) & (c < s1 + s2))),
    }
    norms = {"main": t.grad_clip_norm, "ranker": t.ranker_grad_clip_norm}
    chain = [clip_by_group_norm(norms, param_labels(params))] if any(v > 0 for v in norms.values()) else []
    return optax.chain(*chain, optax.multi_transform(groups, param_labels(params)))


def clip_by_group_norm(max_norms: dict, labels) -> optax.GradientTransformation:
    """Global-norm clipping per parameter group: the leaves labelled g (a tree like the gradients, as
    `param_labels` gives) are scaled together so that their joint norm is at most max_norms[g];
    groups with max_norms[g] <= 0 pass unchanged. Stateless (optax.EmptyState, as
    optax.clip_by_global_norm, so checkpoints of either restore into the other)."""

    def update(updates, state, params=None):
        del params
        flat, treedef = jax.tree_util.tree_flatten(updates)
        labs = treedef.flatten_up_to(labels)
        out = list(flat)
        for group, max_norm in max_norms.items():
            idx = [i for i, lab in enumerate(labs) if lab == group]
            if max_norm <= 0 or not idx:
                continue
            norm = optax.tree.norm([flat[i] for i in idx])
            scale = jnp.where(norm > max_norm, max_norm / jnp.maximum(norm, 1e-30), 1.0)
            for i in idx:
                out[i] = (flat[i] * scale).astype(flat[i].dtype)
        return jax.tree_util.tree_unflatten(treedef, out), state

    return optax.GradientTransformation(lambda params: optax.EmptyState(), update)


@struct.dataclass
class TrainState:
    """Everything that changes during training (a pytree; checkpointed as a whole).

    step: int32 []; params / batch_stats: flax variable trees; opt_state: optax state;
    rng: uint32 [2] base key (the step key is fold_in(rng, step)); prnorm: PRNormStats (constant).
    """

    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: Any
    rng: jax.Array
    prnorm: Any


def create_train_state(config, prnorm, plan: StepPlan, model, key=None) -> tuple[TrainState, optax.GradientTransformation]:
    """Fresh state: model.init(config, key) params/batch_stats, optimizer state, rng, PRNorm stats."""
    key = jax.random.PRNGKey(config.training.seed) if key is None else key
    k_init, k_rng = jax.random.split(key)
    variables = model.init(config, k_init)
    params = variables["params"]
    batch_stats = variables.get("batch_stats", {})
    tx = make_optimizer(config, params, plan)
    state = TrainState(step=jnp.zeros([], jnp.int32), params=params, batch_stats=batch_stats,
                       opt_state=tx.init(params), rng=k_rng, prnorm=prnorm)
    return state, tx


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


def score_candidates(scoring, candidates, version: str):
    """jnp PDM scores of candidates [B, K, 8, 3] against a batched ScoringScene -> dict of [B, K]."""
    from resad_jax.pdm.score import score_trajectories

    return jax.vmap(lambda s, c: score_trajectories(s, c, version=version))(scoring, candidates)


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
        scores = score_candidates(batch["scoring"], cands, config.scoring.version)
        names = ranker_metric_names(config)
        logits = m.rank(variables, cands, context, train=True, key=k_rank)
        terms.update(ranker_loss(logits, imitation_targets(cands[..., :2], gt[..., :2]),
                                 {n: jax.lax.stop_gradient(scores[n]) for n in names}))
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


def state_sharding(state: TrainState, mesh: Mesh):
    rep = NamedSharding(mesh, P())
    return TrainState(step=rep, params=param_sharding(state.params, mesh),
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

    def step_fn(state: TrainState, batch):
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
    return RANKER_CONTEXT_KEYS if config.ranker.context == "perception" else ("scene_tokens", "ego_status")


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
        cands = model.sample(variables, ctx, features["ego_status"], key, num_modes, num_steps, prnorm)["candidates"]
        scores = score_candidates(scoring, cands, train_version)
        final = scores if version == train_version else score_candidates(scoring, cands, version)
        return {"context": {k: ctx[k] for k in keys}, "candidates": cands,
                "imitation": imitation_targets(cands[..., :2], trajectory[..., :2]),
                "targets": {n: scores[n] for n in names}, "score": final.get(SCORE_KEY[version])}

    if len(_CANDIDATE_PROGRAMS) > 4:
        _CANDIDATE_PROGRAMS.clear()
    _CANDIDATE_PROGRAMS[cache_key] = (model, jax.jit(fn))  # the model is kept so its id stays unique
    return _CANDIDATE_PROGRAMS[cache_key][1]


def build_validation_cache(config, variables, prnorm, data, model) -> dict:
    """Candidates, context and scores of the validation scenes (this process's share) drawn exactly as
    `evaluation.validate` draws them (same keys, K_infer, DDIM steps, metric version), for validations
    of the ranker stage, where only the ranker changes: {"context", "candidates", "score" [S, K],
    "targets" {metric: [S, K]} (the ranker's sub-metric targets, `scoring.version`)}."""
    e = config.evaluation
    fn = make_candidate_program(config, model, e.k_infer, e.num_steps, e.version)
    key = jax.random.PRNGKey(config.training.seed)
    parts = []
    for bi, (batch, _toks, mask) in enumerate(data.eval_batches(config.data.val_split, e.batch_size,
                                                                config.training.eval_max_scenes)):
        feats = {k: jnp.asarray(batch[k]) for k in FEATURE_KEYS}
        out = fn(variables, feats, jnp.asarray(batch["trajectory"]), batch["scoring"], prnorm, jax.random.fold_in(key, bi))
        keep = np.asarray(mask, bool)
        out = jax.device_get({k: out[k] for k in ("context", "candidates", "score", "targets")})
        parts.append(jax.tree.map(lambda x: np.asarray(x)[keep], out))
    return jax.tree.map(lambda *xs: np.concatenate(xs), *parts)


def validate_from_cache(config, variables, cache: dict, model) -> dict:
    """`evaluation.validate`'s summary (score of the pick, P_m, scenes) from a `build_validation_cache`:
    the ranker ranks the cached candidates, the pick's score is read from the cached scores."""
    if len(cache["candidates"]) == 0:
        local = np.zeros(4)
    else:
        logits = model.rank(variables, jnp.asarray(cache["candidates"]), jax.tree.map(jnp.asarray, cache["context"]),
                            train=False, key=None)
        select = getattr(model, "selection", None)
        if select is None:
            from resad_jax.model.ranker import selection_score

            sel = selection_score(logits, config)
        else:
            sel = select(logits)
        idx = np.argmax(np.asarray(sel), axis=-1)
        score = np.asarray(cache["score"], np.float64)
        pick = score[np.arange(len(idx)), idx]
        local = np.array([np.nansum(pick), np.sum(np.isfinite(pick)), np.nansum(score), np.sum(np.isfinite(score))])
    total = local
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        total = np.asarray(multihost_utils.process_allgather(local)).sum(0)
    return {"score": float(total[0] / max(total[1], 1.0)), "p_m": float(total[2] / max(total[3], 1.0)),
            "scenes": int(total[1])}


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


def build_ranker_cache(config, variables, prnorm, data, model, *, seed: int = 0, progress: bool = True) -> dict:
    """Scored candidates of every train scene (this process's share), `training.ranker_draws` draws of
    K_train candidates each (fresh noise and IRP draws per draw), as host arrays [N * draws, ...]:
    {"context": {...}, "candidates", "imitation", "targets": {metric: ...}}."""
    t, e = config.training, config.evaluation
    if t.ranker_draws < 1:
        raise ValueError(f"training.ranker_draws must be >= 1 with ranker_source='cached', got {t.ranker_draws}")
    split = config.data.train_split
    fn = make_candidate_program(config, model, t.num_modes, e.num_steps)
    base = jax.random.fold_in(jax.random.PRNGKey(seed), 0x52414E4B)  # "RANK"
    parts, t0, done = [], time.perf_counter(), 0
    total = t.ranker_draws * data.num_scenes(split)
    # Each batch is read (sensors decoded, features built, scoring scenes stacked) once and sampled
    # `ranker_draws` times: the host work does not grow with the draws.
    for bi, (batch, _toks, mask) in enumerate(data.eval_batches(split, e.batch_size)):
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
        raise ValueError(f"ranker cache: the train split {split!r} gave no scenes")
    return jax.tree.map(lambda *xs: np.concatenate(xs), *parts)


def load_or_build_ranker_cache(workdir: Path, config, variables, prnorm, data, model, plan: StepPlan,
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

    def step_fn(state: TrainState, batch):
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
# The loop
# --------------------------------------------------------------------------


class _Progress:
    """One-line progress bar on stderr: step, stage, loss, steps/s, ETA."""

    def __init__(self, total: int, start: int, enabled: bool):
        self.total, self.start, self.enabled = total, start, enabled and jax.process_index() == 0
        self.t0 = time.perf_counter()
        self.last = 0.0

    def update(self, step: int, stage: str, loss: float):
        if not self.enabled:
            return
        now = time.perf_counter()
        if now - self.last < 0.5 and step != self.total:
            return
        self.last = now
        done = step - self.start
        dt = max(time.perf_counter() - self.t0, 1e-9)
        rate = done / dt
        eta = (self.total - step) / rate if rate > 0 else float("inf")
        eta_s = time.strftime("%H:%M:%S", time.gmtime(eta)) if math.isfinite(eta) else "?"
        width = 24
        fill = int(width * step / max(self.total, 1))
        sys.stderr.write(f"\r[{'#' * fill}{'.' * (width - fill)}] {step}/{self.total} {stage:9s} "
                         f"loss {loss:8.4f} | {rate:6.2f} steps/s | ETA {eta_s}  ")
        sys.stderr.flush()

    def close(self):
        if self.enabled:
            sys.stderr.write("\n")


def _mean_metrics(window: list[dict]) -> dict[str, float]:
    keys = list(dict.fromkeys(k for w in window for k in w))
    return {k: float(np.mean([w[k] for w in window if k in w])) for k in keys}


_TB: dict = {}


def _tensorboard(workdir: Path):
    """A tensorboardX SummaryWriter on W/tensorboard when that optional package is installed."""
    if "w" not in _TB or _TB.get("dir") != str(workdir):
        try:
            from tensorboardX import SummaryWriter  # optional

            _TB.update(w=SummaryWriter(str(workdir / "tensorboard")), dir=str(workdir))
        except ImportError:
            _TB.update(w=None, dir=str(workdir))
    return _TB["w"]


def _write_jsonl(path: Path, record: dict):
    if jax.process_index() == 0:
        with open(path, "a") as f:
            f.write(json.dumps(record) + "\n")
        tb = _tensorboard(path.parent)
        if tb is not None:
            for k, v in record.items():
                if isinstance(v, (int, float)) and k != "step":
                    tb.add_scalar(k, v, record["step"])
            tb.flush()


def _check_workdir_config(workdir: Path, config) -> None:
    """Writes W/config.json, or checks that a resumed workdir was trained with the same config."""
    path = workdir / "config.json"
    text = config_lib.to_json(config)
    if path.exists():
        old = config_lib.from_json(path.read_text())
        if config_lib.config_hash(old) != config_lib.config_hash(config):
            diffs = []
            for k, v in _flat_config(config).items():
                if _flat_config(old).get(k) != v:
                    diffs.append(f"{k}: {_flat_config(old).get(k)!r} -> {v!r}")
            allowed = {"training.max_steps", "training.ranker_steps", "training.ranker_source",
                       "training.ranker_draws", "training.eval_every_steps",
                       "training.log_every_steps", "training.checkpoint_every_steps", "data.data_root",
                       "data.num_workers", "evaluation.batch_size"}
            blocking = [d for d in diffs if d.split(":")[0] not in allowed]
            if blocking:
                raise ValueError(f"workdir {workdir} holds a run with a different config; use a new --workdir "
                                 f"or the same settings. Differences:\n  " + "\n  ".join(blocking))
    if jax.process_index() == 0:
        path.write_text(text)


def _flat_config(config) -> dict:
    out = {}

    def walk(d, prefix):
        for k, v in d.items():
            if isinstance(v, dict):
                walk(v, prefix + k + ".")
            else:
                out[prefix + k] = v

    walk(config_lib.to_dict(config), "")
    return out


def _report_compile(program: str, seconds: float, cache) -> dict:
    """A stderr line per compiled program (trace + lower + compile, or load from the persistent
    cache, as jax.monitoring reports them) and the `compile_s/<program>` entry that the next
    metrics.jsonl record carries."""
    if jax.process_index() == 0:
        print(f"\n[train] compiled {program} in {seconds:.1f} s (persistent cache: {cache or 'off'})",
              file=sys.stderr, flush=True)
    return {f"compile_s/{program}": round(seconds, 3)}


def train_and_evaluate(config, workdir, *, model=None, data=None, progress: bool = True,
                       validate_fn: Callable | None = None, stop_at_step: int | None = None) -> dict:
    """Trains `config` in `workdir` (resuming when it holds checkpoints) and validates periodically.

    Args:
      config: resolved Config (train.py applies --data-root / --max-steps / --set before).
      workdir: folder for config.json, prnorm.json, metrics.jsonl, checkpoints/, best/.
      model: the model adapter (default: the real ResAD, `default_model()`).
      data: a data source (default: `resad_jax.data.source.NavsimSource(config)`) with
        `num_train_samples`, `fit_batches()`, `train_iterator(local_batch_size, seed, process_index,
        process_count)` (an iterator of numpy batches with get_state/set_state) and what the
        validation needs.
      validate_fn: `(config, variables, prnorm, data) -> dict(score=..., ...)`; default:
        `resad_jax.evaluation.validate` (mean PDMS on data.val_split); skipped when
        training.eval_every_steps == 0.
      stop_at_step: stop (after saving a checkpoint) once this step is reached, as if interrupted;
        a later call in the same workdir resumes. Ctrl-C does the same at the current step.
    Returns:
      dict(step, stage, final training metrics, last validation summary, workdir).
    """
    from resad_jax.checkpoint import CheckpointManager

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    check_stages(config)
    _check_workdir_config(workdir, config)
    model = default_model(config) if model is None else model
    compile_dir = compile_cache.enable(config)
    compile_timer = compile_cache.CompileTimer()
    if data is None:
        from resad_jax.data.source import NavsimSource

        data = NavsimSource(config)
    default_validation = validate_fn is None
    if validate_fn is None and config.training.eval_every_steps > 0:
        from resad_jax.evaluation import validate as validate_fn
    t = config.training
    mesh = make_mesh(t.mesh_model_axis)
    local_bs = local_batch_size(config, mesh)
    steps_per_epoch = max(data.num_train_samples // config.data.batch_size, 1)
    plan = make_step_plan(config, steps_per_epoch)
    prnorm = load_or_fit_prnorm(workdir, config, data.fit_batches)
    state, tx = create_train_state(config, prnorm, plan, model)
    shard = state_sharding(state, mesh)
    ckpt = CheckpointManager(workdir, t.keep_checkpoints)
    it = data.train_iterator(local_bs, t.seed, jax.process_index(), jax.process_count())
    metrics_path = workdir / "metrics.jsonl"
    if ckpt.latest_step() is not None:
        state, data_state, meta = ckpt.restore(state)
        if data_state:
            it.set_state(data_state)
        print(f"[train] resumed from {workdir}/checkpoints/{int(state.step)} ({meta.get('stage')})", file=sys.stderr)
    state = jax.device_put(state, shard)
    steps = {}
    step = int(state.step)
    bar = _Progress(plan.total_steps, step, progress)
    window: list[dict] = []
    last_vals: dict = {}
    last_val: dict = {}
    t_window = time.perf_counter()
    compile_notes: dict = {}  # compile_s/<program> entries for the next metrics record
    pending = None  # (step, metrics) of the previous step: checked one step late to keep the device busy
    val_cache = None  # validation candidates of the (frozen-body) cached ranker stage

    def meta_for(s):
        return {"stage": plan.stage(s - 1 if s > 0 else 0), "config_hash": config_lib.config_hash(config),
                "total_steps": plan.total_steps}

    def flush_pending():
        nonlocal pending, t_window
        if pending is None:
            return
        s, mtr = pending
        pending = None
        vals = check_finite(s, mtr)
        last_vals.clear()
        last_vals.update(vals)
        window.append(vals)
        bar.update(s + 1, plan.stage(s), vals["loss"])
        stage_ends = plan.stage(s) != plan.stage(s + 1)
        if (s + 1) % max(t.log_every_steps, 1) == 0 or s + 1 == plan.total_steps or stage_ends:
            rec = {"step": s + 1, "stage": plan.stage(s), **_mean_metrics(window)}
            dt = time.perf_counter() - t_window
            rec["steps_per_s"] = len(window) / max(dt, 1e-9)
            rec["samples_per_s"] = rec["steps_per_s"] * config.data.batch_size
            rec.update(compile_notes)
            compile_notes.clear()
            _write_jsonl(metrics_path, rec)
            window.clear()
            t_window = time.perf_counter()

    def variables_of(st):
        return {"params": st.params, "batch_stats": st.batch_stats}

    try:
        while step < plan.total_steps:
            stage = plan.stage(step)
            first = stage not in steps
            from_cache = stage == "ranker" and t.ranker_source == "cached"
            if first:
                if from_cache:
                    flush_pending()
                    with compile_timer.measure() as compiled:
                        ranker_cache, build_s = load_or_build_ranker_cache(
                            workdir, config, variables_of(state), state.prnorm, data, model, plan, progress)
                    if build_s:
                        compile_notes.update(_report_compile("ranker_cache", compiled.seconds, compile_dir))
                        compile_notes["ranker_cache_build_s"] = round(build_s, 3)
                    steps[stage] = make_cached_ranker_step(config, tx, mesh, shard, model)
                else:
                    steps[stage] = make_train_step(config, tx, mesh, shard, stage, model)
                    if hasattr(it, "set_stage"):  # the diffusion stage reads no scoring scene
                        it.set_stage(stage)
            if from_cache:
                batch = shard_batch(cached_ranker_batch(ranker_cache, step - plan.diffusion_steps, local_bs,
                                                        t.seed + jax.process_index()), mesh)
            else:
                batch = shard_batch(next(it), mesh)
            with compile_timer.measure() as compiled:
                state, metrics = steps[stage](state, batch)
            flush_pending()  # the previous step's record first: the compile note belongs to this stage
            if first:
                compile_notes.update(_report_compile(f"train_step/{stage}", compiled.seconds, compile_dir))
            pending = (step, metrics)
            step += 1
            save_now = (step % max(t.checkpoint_every_steps, 1) == 0) or step == plan.total_steps
            eval_now = validate_fn is not None and t.eval_every_steps > 0 and (
                step % t.eval_every_steps == 0 or step == plan.total_steps)
            if save_now or eval_now:
                flush_pending()
            score = None
            if eval_now:
                with compile_timer.measure() as compiled:
                    if from_cache and default_validation:
                        # Ranker stage, body frozen: the validation scenes' candidates are drawn and
                        # scored once; each validation only re-ranks them (same numbers as validate).
                        if val_cache is None:
                            val_cache = build_validation_cache(config, variables_of(state), state.prnorm, data,
                                                               model)
                        last_val = validate_from_cache(config, variables_of(state), val_cache, model)
                    else:
                        last_val = dict(validate_fn(config, variables_of(state), state.prnorm, data))
                val_rec = {"step": step, "stage": stage,
                           **{f"val_{k}": v for k, v in last_val.items() if isinstance(v, (int, float))}}
                if compiled.seconds > 0.5:
                    val_rec.update(_report_compile("validation", compiled.seconds, compile_dir))
                score = last_val.get("score")
                _write_jsonl(metrics_path, val_rec)
            stop = stop_at_step is not None and step >= stop_at_step
            if save_now or eval_now or stop:
                flush_pending()
                # Only the final stage's validations compete for "best": a score taken before the ranker
                # stage would otherwise let a model with an untrained ranker be exported.
                best_score = score if stage == plan.final_stage else None
                ckpt.save(step, state, it.get_state(), meta_for(step), score=best_score)
            if stop:
                break
        flush_pending()
    except KeyboardInterrupt:
        pending = None
        done = int(state.step)
        if done > 0 and done not in (ckpt._latest.all_steps() or []):
            ckpt.save(done, state, it.get_state(), meta_for(done))
            print(f"\n[train] interrupted; saved step {step} in {workdir}/checkpoints (rerun to resume)",
                  file=sys.stderr)
        raise
    finally:
        bar.close()
        ckpt.close()
    return {"step": step, "workdir": str(workdir), "train": dict(last_vals), "validation": last_val,
            "plan": dataclasses.asdict(plan)}
