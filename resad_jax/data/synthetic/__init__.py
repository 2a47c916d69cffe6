"""Synthetic NAVSIM-format datasets: a procedural driving world written through the NAVSIM writer.

    python -m resad_jax.data.synthetic --out data/synthetic --train-logs 20 --test-logs 5 --seed 0 \\
        [--image-size 480 270] [--frames-per-log 30] [--workers 2] [--stats] [--overwrite]

Writes ``<out>/maps`` (one nuPlan GeoPackage for ``us-nv-las-vegas-strip`` + stubs),
``<out>/navsim_logs/{train,test}/<log>.pkl`` (OpenScene frame dicts, 2 Hz),
``<out>/sensor_blobs/{train,test}/<log>/{CAM_*,MergedPointCloud}/<token>.{jpg,pcd}``,
``<out>/scene_filters/{navtrain,navtest}.yaml`` (NAVSIM scene filters: 4 history + 10 future
frames, frame_interval 1, tokens of every window whose current frame has a route) and
``<out>/synthetic_meta/<split>/<log>.json`` (per-frame behaviour tags, used by ``--stats``).

Modules: `world` (`WorldMap`: road network -> GeoPackage layers), `sim` (traffic + the ego expert,
10 Hz), `render` (cameras, LiDAR), `generator` (`generate`: the dataset, `generate_log`: one log),
`stats` (statistics and expert PDM scores of a written dataset; loads jax, so it is not imported
here), `__main__` (the command line). Details: README.md in this folder. Deterministic: the map
depends on ``--seed`` only, log ``i`` of split ``k`` on (seed, k, i); the same arguments give
byte-identical files (also with a different ``--workers``). Image size only changes the images
and intrinsics.

Deviations from real NAVSIM data (on purpose): one map location; 8 cameras of which CAM_L0, CAM_F0,
CAM_R0 are rendered and the other five are plain sky/ground images (``--all-cameras`` renders them
too); camera distortion is zero (images are rendered undistorted); one spinning LiDAR instead of
five merged ones; ``anns`` cover objects within 70 m; annotated classes: vehicle, pedestrian,
bicycle, traffic_cone, barrier.
"""

from __future__ import annotations

from resad_jax import deprecation
from resad_jax.data.synthetic.generator import (
    ANN_RADIUS, LOCATION, PRESETS, SPLIT_IDS, estimate_size_mb, generate, generate_log, map_layers,
    route_elements, stratified_scenarios)
from resad_jax.data.synthetic.sim import SCENARIO_WEIGHTS, SCENARIOS

__all__ = ["ANN_RADIUS", "LOCATION", "PRESETS", "SCENARIOS", "SCENARIO_WEIGHTS", "SPLIT_IDS", "estimate_size_mb",
           "generate", "generate_log", "map_layers", "route_elements", "stratified_scenarios"]

# Names the old module `resad_jax/data/synthetic.py` held that live elsewhere now: the statistics (they
# need jax; the generator does not) and the command line.
_MOVED = {
    **{n: "resad_jax.data.synthetic.stats" for n in ("BEHAVIOURS", "EP_FAIL", "PDMS_OK", "dataset_stats",
                                                     "expert_pdm_scores", "format_stats", "scene_behaviour")},
    "main": "resad_jax.data.synthetic.__main__",
}


__getattr__ = deprecation.forwarder(__name__, _MOVED)
