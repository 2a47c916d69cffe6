"""The paper's ablations as config transformations (imported by the configs/ablation_*.py files).

Component table (paper Tab. "Ablation study on the influence of each component"):

  M0  base model: diffusion on the raw trajectory (vanilla min-max normalization), no ranker, no IRP
  M1  M0 + ranker
  M2  M1 + TRM (trajectory residual modelling w.r.t. the inertial reference; per-axis min-max)
  M3  M2 + PRNorm (per-waypoint min-max of the residuals)
  M4  M3 + IRP (inertial reference perturbation)  == full ResAD

Plug-and-play table (Transfuser's MLP head, one trajectory):

  transfuser              the plain Transfuser trajectory head on the raw trajectory
  transfuser_trm          + TRM (the head regresses the residual w.r.t. the unperturbed reference)
  transfuser_trm_prnorm   + PRNorm

`M0`..`M4` switch exactly these fields: model.residual_modelling, residual.use_prnorm,
residual.use_perturbation, ranker.enabled.
"""

import dataclasses

from resad_jax.config import Config


def _set(c: Config, *, residual_modelling: bool, use_prnorm: bool, use_perturbation: bool, ranker: bool,
         name: str) -> Config:
    return dataclasses.replace(
        c, name=name,
        model=dataclasses.replace(c.model, residual_modelling=residual_modelling),
        residual=dataclasses.replace(c.residual, use_prnorm=use_prnorm, use_perturbation=use_perturbation),
        ranker=dataclasses.replace(c.ranker, enabled=ranker),
    )


LEVELS = {
    "m0_base": dict(residual_modelling=False, use_prnorm=False, use_perturbation=False, ranker=False),
    "m1_ranker": dict(residual_modelling=False, use_prnorm=False, use_perturbation=False, ranker=True),
    "m2_trm": dict(residual_modelling=True, use_prnorm=False, use_perturbation=False, ranker=True),
    "m3_prnorm": dict(residual_modelling=True, use_prnorm=True, use_perturbation=False, ranker=True),
    "m4_irp": dict(residual_modelling=True, use_prnorm=True, use_perturbation=True, ranker=True),
}


def component(base: Config, level: str) -> Config:
    """`base` with the switches of ablation `level` (a key of LEVELS)."""
    if level not in LEVELS:
        raise KeyError(f"unknown ablation {level!r}; one of {', '.join(LEVELS)}")
    return _set(base, name=f"{base.name}_{level}", **LEVELS[level])


PLUG_AND_PLAY = {
    "transfuser": dict(residual_modelling=False, use_prnorm=False),
    "transfuser_trm": dict(residual_modelling=True, use_prnorm=False),
    "transfuser_trm_prnorm": dict(residual_modelling=True, use_prnorm=True),
}


def transfuser(base: Config, variant: str) -> Config:
    """The Transfuser MLP planner (NAVSIM's recipe: L1 weight 10, BEV weight 10, Adam 1e-4, no decay),
    optionally with TRM / PRNorm. One candidate (K = 1), no ranker, no IRP."""
    if variant not in PLUG_AND_PLAY:
        raise KeyError(f"unknown variant {variant!r}; one of {', '.join(PLUG_AND_PLAY)}")
    v = PLUG_AND_PLAY[variant]
    c = _set(base, name=f"{variant}" if base.name.startswith("resad_navsim") else f"{base.name}_{variant}",
             residual_modelling=v["residual_modelling"], use_prnorm=v["use_prnorm"], use_perturbation=False,
             ranker=False)
    return dataclasses.replace(
        c,
        model=dataclasses.replace(c.model, trajectory_head="mlp"),
        loss=dataclasses.replace(c.loss, trajectory_weight=10.0, bev_semantic_weight=10.0),
        training=dataclasses.replace(c.training, num_modes=1, learning_rate=1e-4, weight_decay=0.0,
                                     warmup_epochs=0.0, ranker_steps=0),
        evaluation=dataclasses.replace(c.evaluation, k_infer=1, k_sweep=(1,)),
    )


def transfuser_on_recipe(base: Config, variant: str) -> Config:
    """`transfuser(base, variant)` trained with `base`'s learning rate and warm-up instead of NAVSIM's
    (Adam 1e-4 is a 100-epoch schedule): the benchmark rows all share one step budget and schedule."""
    c = transfuser(base, variant)
    return dataclasses.replace(c, training=dataclasses.replace(
        c.training, learning_rate=base.training.learning_rate, warmup_epochs=base.training.warmup_epochs))
