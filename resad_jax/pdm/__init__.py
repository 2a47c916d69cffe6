"""jnp NAVSIM PDM score: v1 PDMS (scene, build, simulate, metrics, score) and v2 EPDMS (metrics_v2,
score), with PDM-Closed (pdm_closed) as the EP reference. See resad_jax/pdm/README.md.

Layering (each module imports only those above it, plus `resad_jax.geometry`, numpy and jax):
constants, config, lane_graph, deprecation (the forwarder of moved names) -> scene (the ScoringScene
pytree) -> edge_grid (the point-in-polygon grid), route (the map graph and the route search) -> build
(scenario dict -> scene),
batch (pad / stack scenes) -> simulate -> metrics -> metrics_v2 -> pdm_closed -> score.

The public names below (`score_trajectories`, `scene_from_json`, ...) are loaded on first use
(PEP 562), so `resad_jax.pdm.constants` and `resad_jax.pdm.config` (which `resad_jax.config` and
the numpy-only synthetic world import) do not pull in jax.

No LAPACK in these programs: the curvature fit solves its (tridiagonal) normal equations with
`simulate.tridiagonal_spd_solve` (pure jnp), because the batched `jnp.linalg.solve` (LAPACK getrf through
`ParallelBatchMap`) intermittently deadlocked XLA:CPU in jaxlib 0.10.2 (README.md, "Deadlock").
"""

import importlib

_EXPORTS = {
    "ScoringConfig": "config",
    "ScoringScene": "scene",
    "SceneError": "scene",
    "candidate_arrays": "build",
    "common_sizes": "batch",
    "pad_scene": "batch",
    "scene_from_json": "build",
    "scene_sizes": "scene",
    "stack_scenes": "batch",
    "reference_states": "score",
    "score_trajectories": "score",
    "score_trajectories_jit": "score",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    """The public names, from their modules on first use (a lazy import, PEP 562)."""
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
