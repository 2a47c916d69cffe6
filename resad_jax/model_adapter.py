"""The training/evaluation view of the model: `resad_jax.model.resad`'s entry points behind a small
adapter API (so the loop can also run a stand-in model in tests), and the model factory
:func:`default_model` (config -> adapter) that training, checkpoint restores and evaluation share.

The factory lives here, in the model layer, so that every layer above (training -> checkpoint ->
evaluation -> experiment) imports it at module top.

Variables here are plain {"params", "batch_stats"} trees (what the optimizer and the checkpoints
hold); the adapter re-binds them to the config for every resad call.

The adapter API (what `resad_jax.training`, `resad_jax.evaluation` and the tests' stand-in use):
  init(config, key) -> {"params", "batch_stats"}
  train_forward(variables, features, z_t [B,K,T,2] | None, t [B,K] | None, references [B,K,T,2],
      prnorm, key) -> (outputs, new batch_stats); outputs = the context dict (aux heads) plus
      "decoder": dict(residual [B,K,L,T,2] normalized, heading [B,K,L,T]) or "mlp": [B,T,3]
  encode(variables, features, *, train, key) -> (context dict, batch_stats)      (eval mode)
  sample(variables, context, ego_status, key, num_modes, num_steps, prnorm)
      -> dict(candidates [B,K,T,3], references [B,K,T,2], residuals [B,K,T,2] metres)
  rank(variables, candidates, context, *, train, key) -> dict of logits [B, K] ("imi" + metrics)
  plan(variables, features, key, *, num_modes, num_steps, prnorm) -> dict(trajectory [B,T,3],
      candidates [B,K,T,3], references [B,K,T,2], scores [B,K], index [B])
  plan_from_context(variables, context, key, *, num_modes, num_steps, prnorm) -> as plan
"""

from __future__ import annotations

from resad_jax.model import resad
from resad_jax.model.ego_mlp import EgoStatusMLPModel
from resad_jax.model.ranker import selection_score


def default_model(config):
    """The adapter over resad_jax.model.resad (:class:`ResADModel`); the ego-status MLP baseline
    (`model.trajectory_head="ego_mlp"`) has its own (resad_jax/model/ego_mlp.py)."""
    if config.model.trajectory_head == "ego_mlp":
        return EgoStatusMLPModel(config)
    return ResADModel(config)


class ResADModel:
    def __init__(self, config):
        self.config = config

    def _bound(self, variables):
        return resad.bind(self.config, variables["params"], variables.get("batch_stats") or {})

    def init(self, config, key):
        v = resad.init(config, key)
        return {"params": v["params"], "batch_stats": v.get("batch_stats") or {}}

    def train_forward(self, variables, features, z_t, t, references, prnorm, key):
        out, updates = resad.train_forward(self._bound(variables), features, z_t, t, references, prnorm, key)
        return out, updates.get("batch_stats", variables.get("batch_stats") or {})

    def encode(self, variables, features, *, train=False, key=None):
        if train:
            ctx, updates = resad.encode(self._bound(variables), features, train=True, key=key)
            return ctx, updates.get("batch_stats", variables.get("batch_stats") or {})
        return resad.encode(self._bound(variables), features), variables.get("batch_stats") or {}

    def sample(self, variables, context, ego_status, key, num_modes, num_steps, prnorm):
        return resad.sample_from_context(self._bound(variables), context, key, num_modes, num_steps, prnorm=prnorm)

    def rank(self, variables, candidates, context, *, train=False, key=None):
        return resad.rank(self._bound(variables), candidates, context, train=train, key=key)

    def selection(self, logits):
        """The ranker's selection score [B, K] from its logits (what `plan` picks the argmax of)."""
        return selection_score(logits, self.config)

    def plan(self, variables, features, key, *, num_modes, num_steps, prnorm, noise=None):
        return resad.plan(self._bound(variables), features, key, num_modes, num_steps, noise=noise, prnorm=prnorm)

    def plan_from_context(self, variables, context, key, *, num_modes, num_steps, prnorm, noise=None):
        return resad.plan_from_context(self._bound(variables), context, key, num_modes, num_steps, noise=noise,
                                       prnorm=prnorm)
