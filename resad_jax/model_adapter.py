"""The training/evaluation view of the model: `resad_jax.model.resad`'s entry points behind the small
adapter API that resad_jax.training documents (so the loop can also run a stand-in model in tests).

Variables here are plain {"params", "batch_stats"} trees (what the optimizer and the checkpoints
hold); the adapter re-binds them to the config for every resad call.
"""

from __future__ import annotations

import jax


class ResADModel:
    def __init__(self, config):
        self.config = config

    def _bound(self, variables):
        from resad_jax.model import resad

        return resad.bind(self.config, variables["params"], variables.get("batch_stats") or {})

    def init(self, config, key):
        from resad_jax.model import resad

        v = resad.init(config, key)
        return {"params": v["params"], "batch_stats": v.get("batch_stats") or {}}

    def train_forward(self, variables, features, z_t, t, references, prnorm, key):
        from resad_jax.model import resad

        out, updates = resad.train_forward(self._bound(variables), features, z_t, t, references, prnorm, key)
        return out, updates.get("batch_stats", variables.get("batch_stats") or {})

    def encode(self, variables, features, *, train=False, key=None):
        from resad_jax.model import resad

        if train:
            ctx, updates = resad.encode(self._bound(variables), features, train=True, key=key)
            return ctx, updates.get("batch_stats", variables.get("batch_stats") or {})
        return resad.encode(self._bound(variables), features), variables.get("batch_stats") or {}

    def sample(self, variables, context, ego_status, key, num_modes, num_steps, prnorm):
        from resad_jax.model import resad

        return resad.sample_from_context(self._bound(variables), context, key, num_modes, num_steps, prnorm=prnorm)

    def rank(self, variables, candidates, context, *, train=False, key=None):
        from resad_jax.model import resad

        return resad.rank(self._bound(variables), candidates, context, train=train, key=key)

    def selection(self, logits):
        """The ranker's selection score [B, K] from its logits (what `plan` picks the argmax of)."""
        from resad_jax.model.ranker import selection_score

        return selection_score(logits, self.config)

    def plan(self, variables, features, key, *, num_modes, num_steps, prnorm, noise=None):
        from resad_jax.model import resad

        return resad.plan(self._bound(variables), features, key, num_modes, num_steps, noise=noise, prnorm=prnorm)

    def plan_from_context(self, variables, context, key, *, num_modes, num_steps, prnorm, noise=None):
        from resad_jax.model import resad

        return resad.plan_from_context(self._bound(variables), context, key, num_modes, num_steps, noise=noise,
                                       prnorm=prnorm)
