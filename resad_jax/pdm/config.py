"""`ScoringConfig`: the PDM scorer's metric version and the caps of a `ScoringScene`'s padding sizes.

It lives in the scorer's own package so that `resad_jax.pdm` needs nothing from the experiment
config; `resad_jax.config` re-exports it as the `scoring` section of `Config`
(`resad_jax.config.ScoringConfig` is this class).
"""

from __future__ import annotations

import dataclasses
from typing import Literal


@dataclasses.dataclass(frozen=True)
class ScoringConfig:
    """PDM scorer metric version and the caps of the padding sizes.

    `scene_from_json` measures what each scene needs and pads every size to a bucket
    (`resad_jax.pdm.build.bucket_size`: the former fixed defaults 64 / 128 / 64 / 64 / 256 / 256 /
    128 / 256 / 2, then 1.5x, 2x, 3x, 4x, ... steps); the values here only cap them (a scene that
    needs more raises a SceneError naming the field). The caps are set well above what we expect of
    real NAVSIM maps within the 100 m scoring radius (an estimate, not measured on nuPlan maps here:
    dense intersections with a few hundred lanes and lane connectors, polygons of up to ~1000
    vertices, a few hundred annotated objects, a 30-roadblock centerline); they cost nothing until a
    scene needs them.
    """

    version: Literal["v1", "v2"] = "v1"
    max_polygons: int = 1024  # roadblock + intersection + car-park polygons
    max_polygon_vertices: int = 4096  # vertices of the largest polygon
    max_lanes: int = 2048  # lanes + lane connectors
    max_agents: int = 1024
    max_centerline_points: int = 8192
    # Polygon edges in blocks of 8 (constants.EDGE_BLOCK) for the fast point-in-polygon tests.
    max_lane_edge_blocks: int = 32768
    max_area_edge_blocks: int = 16384
    # Uniform grid over the polygon edges (exact point-in-polygon acceleration, edge_grid.edge_grid).
    grid_cells: int = 1024  # the grid's cell count (fixed: it sets the layout, not a cap)
    grid_cell_capacity: int = 16384  # edge slots per cell (all local words together)
    grid_local_words: int = 32  # uint32 words of a cell's polygon bit set (32 polygons per cell each)
