"""Inertial references, inertial-reference perturbation (IRP) and PRNorm (paper sec. 3.2-3.3).

All functions are pure jnp, rank-polymorphic over leading dimensions, and work under
`jit` and `vmap`. Trajectories are in the ego frame at t = 0 (x forward, y left), in metres.

  * `inertial_reference`: paper eq. 3, p(t) = p0 + v0 * t with p0 = 0 in the ego frame.
  * `perturb_velocity`: IRP, v'_k = v0 + delta_k, delta_k ~ N(0, diag(sx^2, sy^2)).
  * PRNorm: r~ = 2 gamma (r - r_min) / (r_max - r_min + eps) - gamma, with r_min / r_max
    fitted on the training residuals, one per waypoint and axis (`per_point`, default, see
    RESAD_DECISIONS.md) or one per axis (`per_axis`, the paper's literal equation).
    `denormalize` is the exact inverse.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np


def default_times(horizon_s: float = 4.0, interval_s: float = 0.5) -> np.ndarray:
    """Waypoint times (0.5, 1.0, ..., 4.0 s by default), float32 `[T]`."""
    n = int(round(horizon_s / interval_s))
    return (np.arange(1, n + 1, dtype=np.float64) * interval_s).astype(np.float32)


def inertial_reference(velocity, times=None, lateral_velocity: bool = True):
    """Constant-velocity extrapolation of the ego (paper eq. 3).

    Args:
      velocity: `[..., 2]` ego velocity (vx, vy) in m/s, ego frame.
      times: `[T]` seconds after t = 0; default 0.5 ... 4.0 s.
      lateral_velocity: if False use v0 = (vx, 0) (the author branch's variant).
    Returns:
      `[..., T, 2]` reference positions in metres, ego frame.
    """
    velocity = jnp.asarray(velocity)
    t = jnp.asarray(default_times() if times is None else times, dtype=velocity.dtype)
    if not lateral_velocity:
        velocity = velocity * jnp.array([1.0, 0.0], dtype=velocity.dtype)
    return velocity[..., None, :] * t[:, None]


def perturb_velocity(key, velocity, num_modes: int, sigma=(1.5, 0.75), keep_first: bool = False,
                     full_speed: float = 0.0, min_scale: float = 0.1):
    """K perturbed initial velocities (IRP).

    Args:
      key: a `jax.random` key.
      velocity: `[..., 2]` (vx, vy) in m/s.
      num_modes: K.
      sigma: (sigma_vx, sigma_vy) in m/s; the covariance is diag(sigma^2).
      keep_first: if True mode 0 is left unperturbed.
      full_speed: 0 (default) keeps sigma for every speed (the paper); > 0 scales it by
        clip(|v| / full_speed, min_scale, 1) per sample (`speed_scale`), a smaller spread at low speed.
    Returns:
      `[..., K, 2]`.
    """
    velocity = jnp.asarray(velocity)
    shape = velocity.shape[:-1] + (num_modes, 2)
    delta = jax.random.normal(key, shape, dtype=velocity.dtype) * jnp.asarray(sigma, dtype=velocity.dtype)
    if full_speed > 0:
        delta = delta * speed_scale(velocity, full_speed, min_scale)[..., None, None]
    if keep_first:
        delta = delta.at[..., 0, :].set(0.0)
    return velocity[..., None, :] + delta


def speed_scale(velocity, full_speed: float, min_scale: float):
    """clip(|v| / full_speed, min_scale, 1) `[...]` for velocities `[..., 2]`: the factor of the
    speed-relative IRP sigma (1 at and above `full_speed`)."""
    speed = jnp.linalg.norm(jnp.asarray(velocity), axis=-1)
    return jnp.clip(speed / full_speed, min_scale, 1.0)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PRNormStats:
    """Min-max bounds of the residuals.

    Attributes:
      r_min, r_max: `[T, 2]` float32 (per_point), or `[T, 2]` with equal rows (per_axis).
      gamma: output half-range; normalized residuals of the fit data lie in [-gamma, gamma].
      eps: epsilon_0 of the paper's equation (keeps degenerate bounds finite).
    """

    r_min: jax.Array
    r_max: jax.Array
    gamma: float = dataclasses.field(default=1.0, metadata=dict(static=True))
    eps: float = dataclasses.field(default=1e-6, metadata=dict(static=True))

    def to_dict(self) -> dict:
        return {"r_min": np.asarray(self.r_min).tolist(), "r_max": np.asarray(self.r_max).tolist(),
                "gamma": float(self.gamma), "eps": float(self.eps)}

    @classmethod
    def from_dict(cls, d: dict) -> "PRNormStats":
        return cls(r_min=jnp.asarray(d["r_min"], jnp.float32), r_max=jnp.asarray(d["r_max"], jnp.float32),
                   gamma=float(d["gamma"]), eps=float(d["eps"]))

    @classmethod
    def identity(cls, num_poses: int = 8, gamma: float = 1.0) -> "PRNormStats":
        """Bounds [-gamma, gamma] (normalize is then ~the identity): PRNorm switched off."""
        ones = jnp.ones((num_poses, 2), jnp.float32) * gamma
        return cls(r_min=-ones, r_max=ones, gamma=gamma, eps=0.0)


def _reduce_bounds(r_min, r_max, granularity):
    if granularity == "per_point":
        return r_min, r_max
    if granularity == "per_axis":
        return (jnp.broadcast_to(jnp.min(r_min, axis=0, keepdims=True), r_min.shape),
                jnp.broadcast_to(jnp.max(r_max, axis=0, keepdims=True), r_max.shape))
    raise ValueError(f"granularity must be 'per_point' or 'per_axis', got {granularity!r}")


def fit_prnorm(residuals, gamma: float = 1.0, granularity: Literal["per_point", "per_axis"] = "per_point",
               eps: float = 1e-6) -> PRNormStats:
    """Fits PRNorm bounds on residuals `[..., T, 2]` (all leading dims are samples)."""
    r = jnp.asarray(residuals, jnp.float32)
    r = r.reshape((-1,) + r.shape[-2:])
    if r.shape[0] == 0:
        raise ValueError("fit_prnorm: no residuals to fit")
    r_min, r_max = _reduce_bounds(jnp.min(r, axis=0), jnp.max(r, axis=0), granularity)
    return PRNormStats(r_min=r_min, r_max=r_max, gamma=gamma, eps=eps)


class PRNormFitter:
    """Streaming PRNorm fit: `update(batch)` per batch of residuals `[..., T, 2]`, then `result()`.

    Equals `fit_prnorm` on the concatenation of all batches.
    """

    def __init__(self, gamma: float = 1.0, granularity: str = "per_point", eps: float = 1e-6):
        if granularity not in ("per_point", "per_axis"):
            raise ValueError(f"granularity must be 'per_point' or 'per_axis', got {granularity!r}")
        self.gamma, self.granularity, self.eps = gamma, granularity, eps
        self._min = None
        self._max = None
        self.count = 0

    def update(self, residuals) -> None:
        r = np.asarray(residuals, np.float32)
        r = r.reshape((-1,) + r.shape[-2:])
        if r.shape[0] == 0:
            return
        if not np.all(np.isfinite(r)):
            raise ValueError("PRNormFitter.update: residuals contain NaN or inf")
        mn, mx = r.min(axis=0), r.max(axis=0)
        self._min = mn if self._min is None else np.minimum(self._min, mn)
        self._max = mx if self._max is None else np.maximum(self._max, mx)
        self.count += r.shape[0]

    def result(self) -> PRNormStats:
        if self._min is None:
            raise ValueError("PRNormFitter.result: no residuals were given to update()")
        r_min, r_max = _reduce_bounds(jnp.asarray(self._min), jnp.asarray(self._max), self.granularity)
        return PRNormStats(r_min=r_min, r_max=r_max, gamma=self.gamma, eps=self.eps)


def normalize(r, stats: PRNormStats):
    """PRNorm: residuals `[..., T, 2]` (metres) -> normalized `[..., T, 2]`."""
    scale = stats.r_max - stats.r_min + stats.eps
    return 2.0 * stats.gamma * (r - stats.r_min) / scale - stats.gamma


def denormalize(r_tilde, stats: PRNormStats):
    """Exact inverse of `normalize`."""
    scale = stats.r_max - stats.r_min + stats.eps
    return (r_tilde + stats.gamma) * scale / (2.0 * stats.gamma) + stats.r_min
