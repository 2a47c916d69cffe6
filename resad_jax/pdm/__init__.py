"""jnp NAVSIM PDM score: v1 PDMS (scene, simulate, metrics, score) and v2 EPDMS (metrics_v2),
with PDM-Closed (pdm_closed) as the EP reference. See resad_jax/pdm/README.md.

No LAPACK in these programs: the curvature fit solves its (tridiagonal) normal equations with
`simulate.tridiagonal_spd_solve` (pure jnp), because the batched `jnp.linalg.solve` (LAPACK getrf through
`ParallelBatchMap`) intermittently deadlocked XLA:CPU in jaxlib 0.10.2 (README.md, "Deadlock").
"""

from resad_jax.pdm.scene import (  # noqa: F401
    ScoringScene, SceneError, candidate_arrays, common_sizes, pad_scene, scene_from_json, scene_sizes, stack_scenes,
)
from resad_jax.pdm.score import reference_states, score_trajectories, score_trajectories_jit  # noqa: F401
