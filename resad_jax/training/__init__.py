"""Training: the train state, the losses, the jitted train step of both stages, mesh + sharding,
the PRNorm fit and the cached ranker stage.

  state.py         `TrainState`, the step plan, the optimizer, `create_train_state` /
                   `abstract_train_state` (what checkpoint and evaluation import: the lowest layer here)
  losses.py        the loss terms (pure jnp)
  step.py          the losses of one batch and the jitted step of each stage; `check_finite`
  sharding.py      the mesh, parameter / state / batch shardings, the process's share of a batch
  prnorm.py        the PRNorm fit of a run (cached in the workdir)
  ranker_cache.py  the ranker stage from a cache of scored candidates, and the validation cache

The loop that trains and validates is `resad_jax.experiment.train_and_evaluate(config, workdir)`
(what `train.py` calls); the model factory is `resad_jax.model.factory.default_model`. This package
imports neither the checkpoints nor the evaluation (the layers above it). The names below are the
package's public ones (`from resad_jax import training as T; T.make_train_step(...)`). Old names that
moved are still importable from here for one release, with a DeprecationWarning (`__getattr__` at
the end).

One optimizer state for both stages (the stages: `step.py`): `optax.multi_transform` over two
parameter groups ("main", and "ranker" = every parameter under a path component containing
"ranker"), each an AdamW with its own warm-up + cosine schedule wrapped in a gate that passes zero
updates (and leaves its state untouched) outside the group's active steps. So the checkpoint layout
never changes between stages.
"""

from resad_jax import deprecation
from resad_jax.model.ranker import ranker_metrics, selection_score, summarize_picks
from resad_jax.pdm.tables import SCORE_KEY
from resad_jax.training import losses, prnorm, ranker_cache, sharding, state, step
from resad_jax.training.losses import (agent_loss, bev_semantic_loss, diffusion_loss, imitation_targets,
                                       ranker_ensemble_loss, ranker_imitation_targets, ranker_loss)
from resad_jax.training.prnorm import fit_prnorm_stats, load_or_fit_prnorm, prnorm_granularity
from resad_jax.training.ranker_cache import (RANKER_CACHE_FILE, RANKER_CONTEXT_KEYS, build_ranker_cache,
                                             build_validation_cache, cached_ranker_batch, cached_ranker_loss,
                                             cached_ranker_rows, load_or_build_ranker_cache,
                                             make_cached_ranker_device_step, make_cached_ranker_step,
                                             make_candidate_program, ranker_context_keys, ranker_scene_batches,
                                             validate_from_cache)
from resad_jax.training.sharding import (batch_sharding, local_batch_size, make_mesh, param_sharding, shard_batch,
                                         state_sharding)
from resad_jax.training.step import (FEATURE_KEYS, TARGET_KEYS, NonFiniteError, check_finite, check_stages,
                                     compute_losses, loss_weights, make_references, make_train_step,
                                     ranker_metric_names)

__all__ = [
    "FEATURE_KEYS", "TARGET_KEYS", "NonFiniteError", "RANKER_CACHE_FILE", "RANKER_CONTEXT_KEYS", "SCORE_KEY",
    "agent_loss", "batch_sharding", "bev_semantic_loss", "build_ranker_cache", "build_validation_cache",
    "cached_ranker_batch", "cached_ranker_loss", "cached_ranker_rows", "check_finite", "check_stages", "compute_losses", "diffusion_loss",
    "fit_prnorm_stats", "imitation_targets", "load_or_build_ranker_cache", "load_or_fit_prnorm", "local_batch_size",
    "loss_weights", "make_cached_ranker_device_step", "make_cached_ranker_step", "make_candidate_program", "make_mesh", "make_references",
    "make_train_step", "param_sharding", "prnorm_granularity", "ranker_context_keys", "ranker_imitation_targets",
    "ranker_ensemble_loss", "ranker_loss", "ranker_metric_names", "ranker_metrics", "ranker_scene_batches", "selection_score",
    "shard_batch", "state_sharding", "summarize_picks", "validate_from_cache",
    "losses", "prnorm", "ranker_cache", "sharding", "state", "step",
]

# --------------------------------------------------------------------------
# Names that moved (importable from here for one release)
# --------------------------------------------------------------------------

_MOVED = {
    **{n: "resad_jax.training.state" for n in ("TrainState", "StepPlan", "make_step_plan", "make_optimizer",
                                               "clip_by_group_norm", "param_labels", "create_train_state", "_gated",
                                               "_schedule")},
    "default_model": "resad_jax.model.factory",
    "score_candidates": "resad_jax.pdm.score",
    **{n: "resad_jax.experiment" for n in ("train_and_evaluate", "_Progress", "_mean_metrics", "_tensorboard",
                                           "_write_jsonl", "_check_workdir_config", "_flat_config",
                                           "_report_compile")},
}


__getattr__ = deprecation.forwarder(__name__, _MOVED)
