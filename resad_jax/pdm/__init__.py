"""jnp PDM score (NAVSIM v1 PDMS; v2 EPDMS in metrics_v2) -- see resad_jax/pdm/README.md."""

from resad_jax.pdm.scene import ScoringScene, SceneError, scene_from_json, stack_scenes  # noqa: F401
