"""The model factory: config -> the `resad_jax.model.interface.PlannerModel` that trains, restores and
evaluates it. Training, checkpoint restores, evaluation and the benchmarks all build their model here.
"""

from __future__ import annotations

from resad_jax.model.ego_mlp import EgoStatusMLPModel
from resad_jax.model.interface import PlannerModel
from resad_jax.model.resad import ResADModel


def default_model(config) -> PlannerModel:
    """ResAD and its ablations (:class:`resad_jax.model.resad.ResADModel`); the ego-status MLP baseline
    for `model.trajectory_head="ego_mlp"` (:class:`resad_jax.model.ego_mlp.EgoStatusMLPModel`)."""
    if config.model.trajectory_head == "ego_mlp":
        return EgoStatusMLPModel(config)
    return ResADModel(config)
