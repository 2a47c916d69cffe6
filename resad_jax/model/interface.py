"""The one model interface the training loop, checkpoints and evaluation use (#15).

A planner model is any object with the methods of :class:`PlannerModel`. The project has two:
`resad_jax.model.resad.ResADModel` (ResAD and its ablations) and
`resad_jax.model.ego_mlp.EgoStatusMLPModel` (NAVSIM's blind baseline); the tests' stand-in
(`tests/train_helpers.FakeModel`) is a third. `resad_jax.model.factory.default_model(config)` picks
the implementation from the config. Nothing here imports a model, so the loop depends on this
contract and not on ResAD.

Variables are plain ``{"params", "batch_stats"}`` trees (what the optimizer and the checkpoints
hold). Shapes: B scenes, K candidates (modes), T waypoints, L decoder layers.

Two optional attributes are read with ``getattr`` and a default:
  ``selection(logits) -> [B, K]``: the score a ranker's logits are picked by (default: the
    config's weighted sub-metric sum, `resad_jax.model.ranker.selection_score`);
  ``ranker_context_keys``: the context entries ``rank`` reads (what the cached ranker stage
    stores per scene; default `training.ranker_context_keys(config)`).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

# The methods every implementation must have (`tests/test_model_interface.py` checks the three
# implementations against these names and the signatures below).
REQUIRED = ("init", "train_forward", "encode", "sample", "rank", "plan", "plan_from_context")


@runtime_checkable
class PlannerModel(Protocol):
    """The planner contract (all methods are pure functions of their arguments; jit-able). Implementations
    are built from the config (`Impl(config)`); the loop reads nothing else of them."""

    def init(self, config, key) -> dict:
        """-> {"params", "batch_stats"} for `config` from the PRNG `key`."""

    def train_forward(self, variables, features, z_t, t, references, prnorm, key) -> tuple[dict, dict]:
        """The training forward pass (train mode: dropout from `key`, batch statistics updated).

        z_t [B, K, T, 2] noisy normalized residuals and t [B, K] timesteps (None for the MLP heads),
        references [B, K, T, 2] metres. Returns (outputs, new batch_stats); outputs = the encoder
        context (auxiliary heads: agent_states, agent_logits, bev_semantic_logits) plus
        "decoder": {residual [B, K, L, T, 2] normalized, heading [B, K, L, T], logit [B, K, L]} or
        "mlp": [B, T, 3]."""

    def encode(self, variables, features, *, train=False, key=None) -> tuple[dict, dict]:
        """-> (context dict, batch_stats); eval mode unless `train`."""

    def sample(self, variables, context, ego_status, key, num_modes, num_steps, prnorm) -> dict:
        """K candidates from a context: {candidates [B, K, T, 3], references [B, K, T, 2],
        residuals [B, K, T, 2] metres}."""

    def rank(self, variables, candidates, context, *, train=False, key=None, members=False) -> dict:
        """Ranker logits {"imi": [B, K], <sub-metric>: [B, K], ...} of candidates [B, K, T, 3]; with
        members=True (train steps only) every ranker of an ensemble, {name: [R, B, K]} (R = 1 for one
        ranker), which the training losses average over (`ranker.ensemble`)."""

    def plan(self, variables, features, key, *, num_modes, num_steps, prnorm, noise=None) -> dict:
        """encode + plan_from_context."""

    def plan_from_context(self, variables, context, key, *, num_modes, num_steps, prnorm, noise=None) -> dict:
        """-> {trajectory [B, T, 3], candidates [B, K, T, 3], references [B, K, T, 2], scores [B, K],
        index [B]} (the pick is candidates[b, index[b]])."""
