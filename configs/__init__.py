"""Experiment configs: each module exposes `get_config() -> resad_jax.config.Config`."""
