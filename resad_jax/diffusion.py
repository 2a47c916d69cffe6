"""Noise schedules, forward diffusion and the DDIM sampler (jnp, pure).

The model predicts x0 (diffusers' `prediction_type="sample"`). DDIM with eta = 0:

  eps_hat   = (x_t - sqrt(a_t) x0_hat) / sqrt(1 - a_t)
  x_{t_prev} = sqrt(a_prev) x0_hat + sqrt(1 - a_prev) eps_hat,   a_prev = 1 if t_prev < 0

Timesteps follow diffusers' DDIMScheduler: `leading` spacing gives
[(N-1-i) * (T // N)] (2 steps of 1000 -> [500, 0]); `trailing` gives
round(arange(T, 0, -T/N)) - 1 (2 steps -> [999, 499]). The previous timestep of t is
t - T // N, as diffusers computes it, so the last step always lands on a_prev = 1 for
`leading` spacing.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Schedule:
    """betas and alphas_cumprod, float32 `[T]`."""

    betas: jax.Array
    alphas_cumprod: jax.Array

    @property
    def num_timesteps(self) -> int:
        return self.betas.shape[0]


def make_schedule(num_timesteps: int = 1000, kind: str = "scaled_linear", beta_start: float = 1e-4,
                  beta_end: float = 0.02) -> Schedule:
    """Beta schedule as diffusers defines it.

    kinds: `scaled_linear` (betas = linspace(sqrt(b0), sqrt(b1), T)^2), `linear`
    (linspace(b0, b1, T)) and `cosine` (Nichol & Dhariwal's squaredcos_cap_v2, max beta 0.999).
    Computed in float64, stored float32.
    """
    if num_timesteps < 1:
        raise ValueError(f"num_timesteps must be >= 1, got {num_timesteps}")
    if kind == "scaled_linear":
        betas = np.linspace(beta_start**0.5, beta_end**0.5, num_timesteps, dtype=np.float64) ** 2
    elif kind == "linear":
        betas = np.linspace(beta_start, beta_end, num_timesteps, dtype=np.float64)
    elif kind == "cosine":
        def alpha_bar(t):
            return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

        betas = np.array([min(1 - alpha_bar((i + 1) / num_timesteps) / alpha_bar(i / num_timesteps), 0.999)
                          for i in range(num_timesteps)], dtype=np.float64)
    else:
        raise ValueError(f"unknown schedule kind {kind!r}; allowed: scaled_linear, linear, cosine")
    alphas_cumprod = np.cumprod(1.0 - betas)
    return Schedule(betas=jnp.asarray(betas, jnp.float32), alphas_cumprod=jnp.asarray(alphas_cumprod, jnp.float32))


def _alpha(schedule: Schedule, t, like):
    """a_t broadcast to `like`'s rank (t: scalar or `[...]` matching leading dims); 1 where t < 0."""
    t = jnp.asarray(t)
    a = jnp.where(t >= 0, schedule.alphas_cumprod[jnp.clip(t, 0, schedule.num_timesteps - 1)], 1.0)
    return a.reshape(a.shape + (1,) * (like.ndim - a.ndim)).astype(like.dtype)


def q_sample(schedule: Schedule, x0, t, noise):
    """Forward process: sqrt(a_t) x0 + sqrt(1 - a_t) noise.

    Args:
      x0, noise: `[..., *event]`.
      t: int, scalar or `[...]` (the leading dims of x0).
    """
    a = _alpha(schedule, t, x0)
    return jnp.sqrt(a) * x0 + jnp.sqrt(1.0 - a) * noise


def train_t_min(diffusion_config) -> int:
    """The smallest training timestep of `config.diffusion` (`train_t_min`), checked against its range."""
    t_min, n = int(diffusion_config.train_t_min), int(diffusion_config.num_timesteps)
    if not 0 <= t_min < n:
        raise ValueError(f"diffusion.train_t_min must be in [0, {n - 1}] (num_timesteps {n}), got {t_min}")
    return t_min


def ddim_timesteps(num_steps: int, num_timesteps: int = 1000, spacing: str = "leading") -> np.ndarray:
    """Inference timesteps, descending, int32 `[num_steps]` (diffusers' DDIMScheduler.set_timesteps)."""
    if not 1 <= num_steps <= num_timesteps:
        raise ValueError(f"num_steps must be in [1, {num_timesteps}], got {num_steps}")
    if spacing == "leading":
        ratio = num_timesteps // num_steps
        ts = (np.arange(num_steps) * ratio).round()[::-1]
    elif spacing == "trailing":
        ts = np.round(np.arange(num_timesteps, 0, -num_timesteps / num_steps)) - 1
    else:
        raise ValueError(f"unknown spacing {spacing!r}; allowed: leading, trailing")
    return ts.astype(np.int32)


def ddim_prev_timesteps(timesteps: np.ndarray, num_timesteps: int = 1000) -> np.ndarray:
    """diffusers' previous timestep: t - T // N (negative means a_prev = 1)."""
    return (np.asarray(timesteps) - num_timesteps // len(timesteps)).astype(np.int32)


def ddim_step(schedule: Schedule, x_t, x0_pred, t, t_prev, clip: float | None = None):
    """One deterministic DDIM step (eta = 0) for an x0-predicting model.

    Args:
      x_t, x0_pred: `[..., *event]`.
      t, t_prev: int scalars or `[...]`; t_prev < 0 means a_prev = 1.
      clip: if given, x0_pred is clipped to [-clip, clip] first.
    Returns:
      x_{t_prev}, same shape as x_t.
    """
    if clip is not None:
        x0_pred = jnp.clip(x0_pred, -clip, clip)
    a_t = _alpha(schedule, t, x_t)
    a_prev = _alpha(schedule, t_prev, x_t)
    eps = (x_t - jnp.sqrt(a_t) * x0_pred) / jnp.sqrt(jnp.maximum(1.0 - a_t, 1e-12))
    return jnp.sqrt(a_prev) * x0_pred + jnp.sqrt(1.0 - a_prev) * eps


def ddim_sample(denoise_fn: Callable, key, shape, schedule: Schedule, num_steps: int = 2,
                spacing: str = "leading", clip: float | None = None, noise=None, return_trajectory: bool = False):
    """DDIM sampling from pure noise with an x0-predicting denoiser.

    `denoise_fn(x_t, t)` gets `x_t` of `shape` and `t` an int32 scalar and returns x0_pred of `shape`.
    It is called exactly `num_steps` times (a `lax.fori_loop`, so the body is traced once).

    Args:
      key: PRNG key for the initial noise (unused when `noise` is given).
      shape: sample shape.
      noise: optional initial x_T of `shape` (reproducible studies).
      clip: clip x0_pred to [-clip, clip] in each step (and in the returned x0).
    Returns:
      The final x0 prediction (clipped if `clip`), or (x0, x_t_final) if return_trajectory.
    """
    ts = ddim_timesteps(num_steps, schedule.num_timesteps, spacing)
    prev = ddim_prev_timesteps(ts, schedule.num_timesteps)
    ts_j, prev_j = jnp.asarray(ts), jnp.asarray(prev)
    x = jax.random.normal(key, shape) if noise is None else jnp.asarray(noise)

    def body(i, carry):
        x_t, _ = carry
        t = ts_j[i]
        x0 = denoise_fn(x_t, t)
        if clip is not None:
            x0 = jnp.clip(x0, -clip, clip)
        return ddim_step(schedule, x_t, x0, t, prev_j[i]), x0

    x_final, x0 = jax.lax.fori_loop(0, num_steps, body, (x, jnp.zeros(shape, x.dtype)))
    return (x0, x_final) if return_trajectory else x0
