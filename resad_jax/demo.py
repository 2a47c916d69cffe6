"""A foundation smoke run: config, inertial references + IRP, PRNorm fit, DDIM round trip.

`python -m resad_jax.demo [--config configs/resad_tiny.py] [--set key=value ...]`
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from resad_jax import config as C
from resad_jax import diffusion, residual


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--config", default="configs/resad_tiny.py")
    ap.add_argument("--set", nargs="*", default=[], dest="overrides")
    args = ap.parse_args(argv)
    cfg = C.load_config(args.config, args.overrides)
    print(C.format_tree(cfg))
    key = jax.random.PRNGKey(cfg.training.seed)
    k1, k2, k3 = jax.random.split(key, 3)
    # Toy ground truth: constant-velocity motion plus a lateral manoeuvre.
    v0 = jax.random.uniform(k1, (256, 2), minval=jnp.array([0.0, -0.5]), maxval=jnp.array([15.0, 0.5]))
    t = jnp.asarray(residual.default_times(cfg.residual.horizon_s, cfg.residual.interval_s))
    gt = residual.inertial_reference(v0, t) + jnp.stack([0 * t, 0.2 * t**2], -1)
    refs = residual.inertial_reference(
        residual.perturb_velocity(k2, v0, cfg.training.num_modes, cfg.residual.sigma_v), t,
        cfg.residual.lateral_velocity)
    r = gt[:, None] - refs
    stats = residual.fit_prnorm(r, cfg.residual.gamma, cfg.residual.prnorm_granularity)
    z = residual.normalize(r, stats)
    sched = diffusion.make_schedule(cfg.diffusion.num_timesteps, cfg.diffusion.schedule)
    x0 = diffusion.ddim_sample(lambda x, tt: z, k3, z.shape, sched, cfg.evaluation.num_steps, clip=cfg.residual.gamma)
    err = float(jnp.max(jnp.abs(residual.denormalize(x0, stats) - r)))
    print(f"\nK={cfg.training.num_modes} references for {v0.shape[0]} scenes; normalized residual range "
          f"[{float(z.min()):.3f}, {float(z.max()):.3f}]; DDIM({cfg.evaluation.num_steps} steps, "
          f"timesteps {diffusion.ddim_timesteps(cfg.evaluation.num_steps).tolist()}) oracle round-trip "
          f"max error {err:.2e} m")
    return 0 if np.isfinite(err) and err < 1e-3 else 1


if __name__ == "__main__":
    raise SystemExit(main())
