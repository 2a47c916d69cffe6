"""The PRNorm fit of a training run: the residuals of the train split against the (perturbed)
inertial references, fit once and cached in `<workdir>/prnorm.json`.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from resad_jax import residual as residual_lib
from resad_jax.training.step import make_references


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

