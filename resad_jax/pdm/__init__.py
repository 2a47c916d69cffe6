"""jnp NAVSIM PDM score: v1 PDMS (scene, simulate, metrics, score) and v2 EPDMS (metrics_v2),
with PDM-Closed (pdm_closed) as the EP reference. See resad_jax/pdm/README.md.

Importing this package switches XLA:CPU to synchronous dispatch (`jax_cpu_enable_async_dispatch
= False`) unless the environment sets JAX_CPU_ENABLE_ASYNC_DISPATCH: with asynchronous dispatch
(jax 0.10.2) the v2 scorer's programs intermittently deadlock on CPU - the host thread blocks in
BlockUntilReady while every XLA worker thread waits for work (reproduced with
`python -m resad_jax.pdm compare-reference ... --version v2`: stalls with async dispatch, passes
in under a minute without). GPU dispatch is unaffected.
"""

import os

import jax

if "JAX_CPU_ENABLE_ASYNC_DISPATCH" not in os.environ:
    jax.config.update("jax_cpu_enable_async_dispatch", False)

from resad_jax.pdm.scene import ScoringScene, SceneError, candidate_arrays, scene_from_json, stack_scenes  # noqa: E402,F401
from resad_jax.pdm.score import reference_states, score_trajectories, score_trajectories_jit  # noqa: E402,F401
