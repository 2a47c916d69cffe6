"""Training losses (pure jnp; shapes in the docstrings; no config reads below the `weighted` helper).

- :func:`diffusion_loss`: L1 between predicted and target residuals over all K modes (paper's
  L_diff = sum_k L_rec(r_hat_k, r_k)), in PRNorm space by default, plus the heading L1.
- :func:`agent_loss`: NAVSIM Transfuser's agent loss: Hungarian matching of the 30 predicted boxes to
  the 30 ground-truth slots (cost = class_w * BCE cost + box_w * masked L1 of x, y), then masked box
  L1 over all 5 box parameters / #valid GT in the batch, and BCE over all slots. The matching runs in
  jnp (:mod:`resad_jax.assignment`) inside jit instead of scipy on the host.
- :func:`bev_semantic_loss`: cross-entropy over classes, mean over pixels and batch.
- :func:`mode_score_loss`: DiffusionDrive's classification of the decoder's per-mode score (the mode
  closest to the ground truth is the positive), sigmoid focal loss; it trains the head that picks
  when the ranker is off (ablation M0).
- :func:`ranker_loss`: the paper's ranker loss: soft-target imitation cross-entropy with
  y_i = softmax_i(-||tau_gt - tau_i||^2) plus per-metric BCE against PDM sub-scores;
  :func:`ranker_ensemble_loss` its mean over the members of a ranker ensemble (`ranker.ensemble`).

Deviation from the paper's notation: the paper writes L_diff as a sum over the K modes; we average
over modes (and points) so that `loss.trajectory_weight` keeps DiffusionDrive's meaning (the L1 of one
mode) and the loss scale does not change with K_train (`loss.mode_reduction="sum"` gives the sum).
"""

from __future__ import annotations

from typing import Mapping

import jax
import jax.numpy as jnp

from resad_jax import geometry as geo
from resad_jax.assignment import linear_sum_assignment
from resad_jax.pdm.tables import SCORE_KEY


def diffusion_loss(
    pred_residual: jax.Array,
    target_residual: jax.Array,
    pred_heading: jax.Array | None,
    target_heading: jax.Array | None,
    *,
    pred_xy: jax.Array | None = None,
    target_xy: jax.Array | None = None,
    assignment: str = "all",
    mode_reduction: str = "mean",
) -> dict[str, jax.Array]:
    """Trajectory (residual) L1 and heading L1.

    Args:
      pred_residual, target_residual: [B, K, T, 2] in the loss space (PRNorm-normalized or metres;
        the caller chooses; targets are treated as constants).
      pred_heading: [B, K, T] radians (or None: no heading term); target_heading: [B, T] radians
        (the same ground truth for every mode).
      pred_xy, target_xy: [B, K, T, 2] / [B, T, 2] absolute ego-frame positions in metres, used only to
        pick the winner mode when `assignment == "winner"` (DiffusionDrive: the mode closest to the GT).
      assignment: "all" (every mode regresses its own residual) or "winner".
      mode_reduction: "mean" or "sum" over modes (see the module docstring).

    Returns:
      dict(trajectory=scalar, heading=scalar): mean over batch and points (x and y summed per point
      is not used: plain element mean over (T, 2)).
    """
    target_residual = jax.lax.stop_gradient(target_residual)
    per_mode = jnp.mean(jnp.abs(pred_residual - target_residual), axis=(-1, -2))  # [B, K]
    k = per_mode.shape[-1]
    if assignment == "winner":
        if pred_xy is None or target_xy is None:
            raise ValueError("diffusion_loss: assignment='winner' needs pred_xy and target_xy")
        dist = jnp.mean(jnp.linalg.norm(jax.lax.stop_gradient(pred_xy) - target_xy[:, None], axis=-1), -1)
        weights = jax.nn.one_hot(jnp.argmin(dist, axis=-1), k, dtype=per_mode.dtype)  # [B, K]
    elif assignment == "all":
        weights = jnp.full_like(per_mode, 1.0 / k if mode_reduction == "mean" else 1.0)
    else:
        raise ValueError(f"diffusion_loss: assignment must be 'all' or 'winner', got {assignment!r}")
    out = {"trajectory": jnp.mean(jnp.sum(per_mode * weights, -1))}
    if pred_heading is not None and target_heading is not None:
        err = jnp.abs(geo.wrap_angle(pred_heading - jax.lax.stop_gradient(target_heading)[:, None], xp=jnp))  # [B, K, T]
        out["heading"] = jnp.mean(jnp.sum(jnp.mean(err, -1) * weights, -1))
    return out


def _bce_with_logits(logits, targets):
    """Elementwise numerically stable binary cross-entropy with logits (soft targets allowed)."""
    return jnp.maximum(logits, 0) - logits * targets + jnp.log1p(jnp.exp(-jnp.abs(logits)))


def sigmoid_focal_loss(logits, targets, alpha: float = 0.25, gamma: float = 2.0):
    """Elementwise sigmoid focal loss (Lin et al.; torchvision / mmdet `sigmoid_focal_loss`)."""
    p = jax.nn.sigmoid(logits)
    ce = _bce_with_logits(logits, targets)
    p_t = p * targets + (1 - p) * (1 - targets)
    a_t = alpha * targets + (1 - alpha) * (1 - targets)
    return a_t * ce * (1 - p_t) ** gamma


def closest_mode(pred_xy: jax.Array, target_xy: jax.Array) -> jax.Array:
    """Index [B] of the mode whose positions [B, K, T, 2] have the lowest mean L2 to target [B, T, 2]."""
    d = jnp.mean(jnp.linalg.norm(jax.lax.stop_gradient(pred_xy) - target_xy[:, None], axis=-1), -1)
    return jnp.argmin(d, axis=-1)


def mode_score_loss(logits: jax.Array, pred_xy: jax.Array, target_xy: jax.Array) -> jax.Array:
    """DiffusionDrive's trajectory classification loss on the decoder's per-mode score.

    Args:
      logits: [B, K] score logits of one decoder layer.
      pred_xy: [B, K, T, 2] that layer's predicted positions (metres; no gradient flows through them).
      target_xy: [B, T, 2] ground truth.
    Returns: scalar: sigmoid focal loss (alpha 0.25, gamma 2) against the one-hot of `closest_mode`,
      summed over modes and averaged over samples (DiffusionDrive normalizes by the number of positives,
      one per sample). DiffusionDrive's target is the anchor closest to the GT; ResAD's modes have no
      fixed anchors (perturbed references + noise), so the mode whose prediction is closest is the target.
    """
    target = jax.nn.one_hot(closest_mode(pred_xy, target_xy), logits.shape[-1], dtype=jnp.float32)
    return jnp.mean(jnp.sum(sigmoid_focal_loss(logits.astype(jnp.float32), target), -1))


def agent_matching(
    pred_states: jax.Array,
    pred_logits: jax.Array,
    gt_states: jax.Array,
    gt_valid: jax.Array,
    class_weight: float = 10.0,
    box_weight: float = 1.0,
) -> jax.Array:
    """Hungarian matching of predicted agent slots to ground-truth slots (NAVSIM Transfuser).

    Args:
      pred_states [B, N, 5], pred_logits [B, N], gt_states [B, N, 5], gt_valid [B, N] bool.
    Returns:
      int32 [B, N]: for each predicted slot, the matched GT slot (a permutation).
    """
    pred_states = jax.lax.stop_gradient(pred_states)
    pred_logits = jax.lax.stop_gradient(pred_logits)
    valid = gt_valid.astype(pred_states.dtype)
    # BCE cost of labelling prediction i with the label of GT j: [B, pred, gt].
    ce = _bce_with_logits(pred_logits[:, :, None], valid[:, None, :])
    l1 = valid[:, None, :] * jnp.sum(jnp.abs(pred_states[:, :, None, :2] - gt_states[:, None, :, :2]), -1)
    cost = class_weight * ce + box_weight * l1
    return jax.vmap(linear_sum_assignment)(cost)


def agent_loss(
    pred_states: jax.Array,
    pred_logits: jax.Array,
    gt_states: jax.Array,
    gt_valid: jax.Array,
    class_weight: float = 10.0,
    box_weight: float = 1.0,
) -> dict[str, jax.Array]:
    """NAVSIM Transfuser agent loss with in-jit Hungarian matching.

    Args:
      pred_states [B, N, 5] (x, y, heading, length, width, ego frame), pred_logits [B, N],
      gt_states [B, N, 5], gt_valid [B, N] bool.
    Returns:
      dict(agent_box, agent_class) scalars (unweighted): box L1 summed over the 5 parameters of the
      matched valid GT, divided by the number of valid GT boxes in the whole batch (min 1); BCE of the
      matched labels averaged over all B*N slots.
    """
    match = agent_matching(pred_states, pred_logits, gt_states, gt_valid, class_weight, box_weight)
    gt_s = jnp.take_along_axis(gt_states, match[..., None], axis=1)
    gt_v = jnp.take_along_axis(gt_valid, match, axis=1).astype(pred_states.dtype)
    num_gt = jnp.maximum(jnp.sum(gt_valid.astype(pred_states.dtype)), 1.0)
    box = jnp.sum(jnp.sum(jnp.abs(pred_states - gt_s), -1) * gt_v) / num_gt
    cls = jnp.mean(_bce_with_logits(pred_logits, gt_v))
    return {"agent_box": box, "agent_class": cls}


def bev_semantic_loss(logits: jax.Array, labels: jax.Array) -> jax.Array:
    """Cross-entropy. logits [B, H, W, C] float, labels [B, H, W] int in [0, C). Mean over pixels."""
    logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
    nll = -jnp.take_along_axis(logp, labels[..., None].astype(jnp.int32), axis=-1)[..., 0]
    return jnp.mean(nll)


def imitation_targets(candidates_xy: jax.Array, gt_xy: jax.Array) -> jax.Array:
    """Soft imitation targets y_i = softmax_i(-sum_t ||tau_gt(t) - tau_i(t)||^2).

    candidates_xy [B, K, T, 2], gt_xy [B, T, 2] (metres) -> [B, K] (rows sum to 1)."""
    d2 = jnp.sum(jnp.square(candidates_xy - gt_xy[:, None]), axis=(-1, -2))
    return jax.nn.softmax(-d2, axis=-1)


def pdms_imitation_targets(scores: jax.Array, temperature: float) -> jax.Array:
    """Listwise soft targets y_i = softmax_i(S_i / T) of the candidates' PDMS (or EPDMS) `scores`
    [B, K] -> [B, K] (rows sum to 1): the better a candidate scores against the others of its scene,
    the more of the mass it gets (`ranker.imitation_target="pdms"`)."""
    if not temperature > 0:
        raise ValueError(f"ranker.imitation_temperature must be > 0, got {temperature}")
    return jax.nn.softmax(scores.astype(jnp.float32) / temperature, axis=-1)


def ranker_imitation_targets(config, candidates_xy: jax.Array, gt_xy: jax.Array,
                             scores: Mapping[str, jax.Array]) -> jax.Array:
    """The "imi" head's target under `config.ranker.imitation_target`: the expert's
    (:func:`imitation_targets`) or the candidates' own score's (:func:`pdms_imitation_targets` of the
    scorer's PDMS / EPDMS [B, K] in `scores`, that of `config.scoring.version`; read only then)."""
    r = config.ranker
    if r.imitation_target == "expert":
        return imitation_targets(candidates_xy, gt_xy)
    if r.imitation_target == "pdms":
        key = SCORE_KEY[config.scoring.version]
        if key not in scores:
            raise KeyError(f"ranker.imitation_target='pdms' needs the scorer's {key!r}; it gave {sorted(scores)}")
        return pdms_imitation_targets(scores[key], r.imitation_temperature)
    raise ValueError(f"ranker.imitation_target must be 'expert' or 'pdms', got {r.imitation_target!r}")


def ranker_ensemble_loss(member_logits: Mapping[str, jax.Array], imitation_target: jax.Array,
                         metric_targets: Mapping[str, jax.Array], **kwargs) -> dict[str, jax.Array]:
    """`ranker_loss` of every member of a ranker ensemble, averaged: `member_logits` {name: [R, B, K]}
    (`model.rank(..., members=True)`), the same targets for every member (R = 1 is `ranker_loss`)."""
    r = next(iter(member_logits.values())).shape[0]
    if r == 1:
        return ranker_loss({k: v[0] for k, v in member_logits.items()}, imitation_target, metric_targets, **kwargs)
    terms = jax.vmap(lambda lg: ranker_loss(lg, imitation_target, metric_targets, **kwargs))(dict(member_logits))
    return {k: jnp.mean(v) for k, v in terms.items()}


def ranker_loss(
    logits: Mapping[str, jax.Array],
    imitation_target: jax.Array,
    metric_targets: Mapping[str, jax.Array],
    metric_weights: Mapping[str, float] | None = None,
    valid: jax.Array | None = None,
    imitation_key: str = "imi",
    candidate_weights: Mapping[str, jax.Array] | None = None,
) -> dict[str, jax.Array]:
    """The paper's ranker loss.

    Args:
      logits: dict with `imitation_key` ("imi") [B, K] and one logit [B, K] per metric name in `metric_targets`.
      imitation_target: [B, K] soft targets (:func:`imitation_targets`), rows sum to 1.
      metric_targets: dict metric name -> [B, K] scores in [0, 1] from the PDM scorer (EP is
        continuous; BCE with soft targets).
      metric_weights: optional per-metric weights (default 1).
      valid: optional [B] bool/float mask of samples that count (padded batch rows).
      candidate_weights: optional {metric: [B, K]} weights of each candidate's BCE for that metric
        (a metric's BCE is then the weighted mean over the row's candidates instead of the mean; a
        row whose weights are all 0 adds nothing); metrics not in it weigh every candidate 1.

    Returns:
      dict(ranker_imitation, ranker_metric): the imitation cross-entropy -sum_i y_i log softmax(s_im)_i
      averaged over samples, and the BCE summed over metrics and averaged over samples and candidates.
    """
    b = imitation_target.shape[0]
    w = jnp.ones((b,), jnp.float32) if valid is None else valid.astype(jnp.float32)
    denom = jnp.maximum(jnp.sum(w), 1.0)
    logp = jax.nn.log_softmax(logits[imitation_key].astype(jnp.float32), axis=-1)
    imi = -jnp.sum(jax.lax.stop_gradient(imitation_target) * logp, -1)
    total_bce = jnp.zeros((b,), jnp.float32)
    for name, target in metric_targets.items():
        if name not in logits:
            raise KeyError(f"ranker_loss: the ranker has no head for metric {name!r}; heads: {sorted(logits)}")
        elementwise = _bce_with_logits(logits[name].astype(jnp.float32), jax.lax.stop_gradient(target))
        if candidate_weights is not None and name in candidate_weights:
            cw = candidate_weights[name].astype(jnp.float32)
            bce = jnp.sum(elementwise * cw, -1) / jnp.maximum(jnp.sum(cw, -1), 1e-6)
        else:
            bce = jnp.mean(elementwise, -1)
        total_bce = total_bce + (1.0 if metric_weights is None else metric_weights.get(name, 1.0)) * bce
    return {
        "ranker_imitation": jnp.sum(imi * w) / denom,
        "ranker_metric": jnp.sum(total_bce * w) / denom,
    }
