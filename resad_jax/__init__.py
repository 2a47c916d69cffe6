"""resad_jax: ResAD (normalized residual trajectory diffusion) in JAX/Flax."""

__version__ = "0.1.0"
