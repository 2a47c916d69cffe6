"""`ScoringScene`: one scene for the jnp PDM scorer, as fixed-size padded arrays.

This module is the pytree only: its fields (documented on the class), `validate`, the names of its
array fields and of its padding sizes, and the dtype rule of its grid indices. The scene is built on
the host by `resad_jax.pdm.build.scene_from_json` (the scenario schema of
`shared/fixtures/pdm_reference/README.md` sec. 1 -> `ScoringScene`); `resad_jax.pdm.batch` pads
built scenes to common sizes and stacks them.

Frame: every coordinate of a `ScoringScene` is in the **ego frame at t = 0** (origin at the ego's
rear axle, x along its heading), in float32. The scene's global pose is kept in `origin` (for
plotting only). All PDM metrics are invariant to this rigid transform; working locally keeps
float32 exact to ~1e-6 m even when the map frame is 2 km away.

Time: agents and red lights are sampled at 10 Hz, t = 0.0 ... 5.0 s (`NUM_OBS_STEPS` = 51).
Ego state vectors follow NAVSIM's `StateIndex` layout (`STATE_DIM` = 11):
x, y, heading, vx, vy, ax, ay, steering angle, steering rate, angular velocity, angular
acceleration (velocities / accelerations at the rear axle, in the ego's own frame).

The names that moved out of this module (#15: the build to `pdm.build`, the route search to `pdm.route`, padding and
stacking to `pdm.batch`, the host polygon geometry to `resad_jax.geometry`, the re-exported constants to
`pdm.constants`) still import from here for one release, with a DeprecationWarning.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import numpy as np

from resad_jax.pdm import deprecation
from resad_jax.pdm.constants import EDGE_BLOCK, NUM_HISTORY_10HZ, NUM_OBS_STEPS, NUM_POSES, STATE_DIM

NUM_REFERENCE_POSES = NUM_POSES + 1  # PDM-Closed's poses at 10 Hz, t = 0 ... 4 s


class SceneError(ValueError):
    """A scenario is malformed or does not fit the padding sizes; the message names the field."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ScoringScene:
    """Padded scene arrays (ego frame at t = 0, float32). P = config.max_polygons,
    L = config.max_lanes, V = config.max_polygon_vertices, A = config.max_agents,
    C = config.max_centerline_points, T = NUM_OBS_STEPS (51).

    Drivable areas (nuPlan ROADBLOCK, INTERSECTION, CARPARK_AREA layers):
      area_polygons [P, V, 2], area_vertex_mask [P, V] bool, area_valid [P] bool,
      area_kind [P] int32 (0 roadblock, 1 intersection, 2 car park).
    Lanes and lane connectors (nuPlan LANE, LANE_CONNECTOR):
      lane_polygons [L, V, 2], lane_vertex_mask [L, V], lane_valid [L],
      lane_on_route [L] (lane of a corrected-route roadblock; DDC's "on-route lanes"),
      lane_is_connector [L], lane_speed_limit [L] (m/s, 15 when unknown),
      lane_red [L, T] bool (on-route -- given-route -- lane connector whose light is red at step t).
    The same polygons' edges in blocks of EDGE_BLOCK (= 8) edges, for the point-in-polygon tests:
      area_edge_blocks [BA, 8, 4] / lane_edge_blocks [BL, 8, 4] (x1, y1, x2, y2; padding edges lie at
      y = 1e9 and never cross), area_block_owner [BA] / lane_block_owner [BL] int32 (polygon index,
      -1 for padding blocks). BA = config.max_area_edge_blocks, BL = config.max_lane_edge_blocks.
    Edge grid (exact acceleration structure for the point-in-polygon tests, built by `edge_grid.edge_grid`;
      derived from the edge blocks, so rebuild it if polygons are replaced): all edges E = [area
      edges (BA * 8), lane edges (BL * 8)] in that order, indexed by uniform cells over their
      bounding box (+ 1 m): grid_cells [NC, CAP] int16 (edge indices, E = "none"; NC =
      config.grid_cells, CAP = config.grid_cell_capacity), grid_slot_bit [NC, CAP] int8 and grid_map
      [NC, 32 * config.grid_local_words] int16 (per-cell local polygon numbering), grid_lo [2],
      grid_cell_size [2] (m), grid_shape [2] int32 (nx, ny; cell = iy * nx + ix), grid_max_count
      [W_l] int32. A cell lists every edge that can cross the +x ray of a point in the cell, so the
      even-odd count from the cell's list is the dense one.
    Centerline (route-corrected Dijkstra path of baseline paths, as NAVSIM's PDMPath):
      centerline [C, 3] (x, y, unwrapped heading), centerline_mask [C], centerline_progress [C] (m).
      speed_limit [] : the starting lane's speed limit (15 m/s when null), for PDM-Closed.
    Agents (log replay, linearly interpolated to 10 Hz):
      agent_boxes [T, A, 5] (centre x, y, heading, length, width), agent_velocity [T, A, 2]
      (ego frame), agent_valid [T, A] bool, agent_type [A] int32 (index into ALL_TYPES),
      agent_is_agent [A] bool (vehicle / pedestrian / bicycle), agent_first_velocity [A, 2] and
      agent_first_heading [A] (first observed 10 Hz state: what nuPlan's collision
      classification reads), agent_exists [A] bool, agent_overlaps_ego_at_start [A] bool.
    Ego:
      ego_state [11] (t = 0; x = y = heading = 0 by construction), ego_history [4, 11]
      (t = -1.5, -1.0, -0.5, 0.0), ego_history_10hz [16, 11] (t = -1.5 ... 0.0, linear),
      previous_ego [11] (t = -0.5, for EC).
    Human: human_trajectory [8, 3] (ego frame, t = 0.5 ... 4.0 s), has_human [] bool.
    origin [3]: the global rear-axle pose of the ego at t = 0 (float32; informational).
    PDM-Closed reference (optional, model-independent, so computed once per scene and cached with it,
      as NAVSIM's metric cache stores PDM-Closed's trajectory): pdm_closed = None, or a dict
      {version: [41, 3]} of PDM-Closed's ego-frame poses at 10 Hz ranked with that version's metrics
      (`pdm_closed.pdm_closed_poses`). `score.score_trajectories` uses the entry of its version instead
      of simulating PDM-Closed inside the scoring program (the largest part of its compile).
    """

    area_polygons: Any
    area_vertex_mask: Any
    area_valid: Any
    area_kind: Any
    lane_polygons: Any
    lane_vertex_mask: Any
    lane_valid: Any
    lane_on_route: Any
    lane_is_connector: Any
    lane_speed_limit: Any
    lane_red: Any
    area_edge_blocks: Any
    area_block_owner: Any
    lane_edge_blocks: Any
    lane_block_owner: Any
    grid_cells: Any
    grid_slot_bit: Any
    grid_map: Any
    grid_lo: Any
    grid_cell_size: Any
    grid_shape: Any
    grid_max_count: Any
    centerline: Any
    centerline_mask: Any
    centerline_progress: Any
    speed_limit: Any
    agent_boxes: Any
    agent_velocity: Any
    agent_valid: Any
    agent_type: Any
    agent_is_agent: Any
    agent_first_velocity: Any
    agent_first_heading: Any
    agent_exists: Any
    agent_overlaps_ego_at_start: Any
    ego_state: Any
    ego_history: Any
    ego_history_10hz: Any
    previous_ego: Any
    human_trajectory: Any
    has_human: Any
    origin: Any
    pdm_closed: Any = None

    def validate(self) -> "ScoringScene":
        """Checks shapes, dtypes and mask consistency; raises SceneError naming the field."""
        P, V = np.shape(self.area_polygons)[-3], np.shape(self.area_polygons)[-2]
        L = np.shape(self.lane_polygons)[-3]
        T, A = np.shape(self.agent_boxes)[-3], np.shape(self.agent_boxes)[-2]
        C = np.shape(self.centerline)[-2]
        expect = {
            "area_polygons": (P, V, 2),
            "area_vertex_mask": (P, V),
            "area_valid": (P,),
            "area_kind": (P,),
            "lane_polygons": (L, V, 2),
            "lane_vertex_mask": (L, V),
            "lane_valid": (L,),
            "lane_on_route": (L,),
            "lane_is_connector": (L,),
            "lane_speed_limit": (L,),
            "lane_red": (L, T),
            "area_edge_blocks": (np.shape(self.area_edge_blocks)[-3], EDGE_BLOCK, 4),
            "area_block_owner": (np.shape(self.area_edge_blocks)[-3],),
            "lane_edge_blocks": (np.shape(self.lane_edge_blocks)[-3], EDGE_BLOCK, 4),
            "lane_block_owner": (np.shape(self.lane_edge_blocks)[-3],),
            "grid_cells": tuple(np.shape(self.grid_cells)[-2:]),
            "grid_slot_bit": tuple(np.shape(self.grid_cells)[-2:]),
            "grid_map": (np.shape(self.grid_cells)[-2], np.shape(self.grid_map)[-1]),
            "grid_lo": (2,),
            "grid_cell_size": (2,),
            "grid_shape": (2,),
            "grid_max_count": (np.shape(self.grid_map)[-1] // 32,),
            "centerline": (C, 3),
            "centerline_mask": (C,),
            "centerline_progress": (C,),
            "speed_limit": (),
            "agent_boxes": (T, A, 5),
            "agent_velocity": (T, A, 2),
            "agent_valid": (T, A),
            "agent_type": (A,),
            "agent_is_agent": (A,),
            "agent_first_velocity": (A, 2),
            "agent_first_heading": (A,),
            "agent_exists": (A,),
            "agent_overlaps_ego_at_start": (A,),
            "ego_state": (STATE_DIM,),
            "ego_history": (4, STATE_DIM),
            "ego_history_10hz": (NUM_HISTORY_10HZ, STATE_DIM),
            "previous_ego": (STATE_DIM,),
            "human_trajectory": (8, 3),
            "has_human": (),
            "origin": (3,),
        }
        bools = {
            "area_vertex_mask", "area_valid", "lane_vertex_mask", "lane_valid", "lane_on_route",
            "lane_is_connector", "lane_red", "centerline_mask", "agent_valid", "agent_is_agent",
            "agent_exists", "agent_overlaps_ego_at_start", "has_human",
        }
        for name, shape in expect.items():
            value = getattr(self, name)
            got = tuple(np.shape(value))
            if got[len(got) - len(shape):] != shape:
                raise SceneError(f"ScoringScene.{name}: expected trailing shape {shape}, got {got}")
            dt = np.asarray(value).dtype if not isinstance(value, jax.Array) else value.dtype
            if name in bools and dt != np.bool_:
                raise SceneError(f"ScoringScene.{name}: expected bool, got {dt}")
            if name in ("area_kind", "agent_type", "area_block_owner", "lane_block_owner", "grid_cells",
                        "grid_slot_bit", "grid_map", "grid_shape", "grid_max_count") and not np.issubdtype(dt, np.integer):
                raise SceneError(f"ScoringScene.{name}: expected an integer dtype, got {dt}")
        if T != NUM_OBS_STEPS:
            raise SceneError(f"ScoringScene.agent_boxes: expected {NUM_OBS_STEPS} time steps, got {T}")
        if self.pdm_closed is not None:
            if not isinstance(self.pdm_closed, dict) or not set(self.pdm_closed) <= {"v1", "v2"}:
                raise SceneError("ScoringScene.pdm_closed: expected None or a dict {'v1' / 'v2': [41, 3] poses}")
            for v, poses in self.pdm_closed.items():
                got = tuple(np.shape(poses))
                if got[-2:] != (NUM_REFERENCE_POSES, 3):
                    raise SceneError(f"ScoringScene.pdm_closed[{v!r}]: expected trailing shape "
                                     f"({NUM_REFERENCE_POSES}, 3), got {got}")
        cm = np.asarray(self.centerline_mask)
        if cm.ndim == 1:
            if cm.sum() < 2:
                raise SceneError("ScoringScene.centerline_mask: the centerline needs at least 2 points")
            if not np.all(cm[: int(cm.sum())]):
                raise SceneError("ScoringScene.centerline_mask: valid points must come first")
        for prefix in ("area", "lane"):
            vm = np.asarray(getattr(self, f"{prefix}_vertex_mask"))
            valid = np.asarray(getattr(self, f"{prefix}_valid"))
            counts = vm.sum(-1)
            if np.any(valid & (counts < 3)):
                raise SceneError(f"ScoringScene.{prefix}_vertex_mask: a valid polygon has fewer than 3 vertices")
            first = np.arange(vm.shape[-1]) < counts[..., None]
            if np.any(first != vm):
                raise SceneError(f"ScoringScene.{prefix}_vertex_mask: valid vertices must come first")
        for name in ("agent_boxes", "ego_state", "centerline"):
            if not np.all(np.isfinite(np.asarray(getattr(self, name)))):
                raise SceneError(f"ScoringScene.{name}: contains non-finite values")
        return self


# The array fields (every field but the optional `pdm_closed` dict): what the builders fill, padding
# changes and the disk cache stores per scene.
ARRAY_FIELDS = tuple(f.name for f in dataclasses.fields(ScoringScene) if f.name != "pdm_closed")

# The padding sizes of a ScoringScene, by their ScoringConfig names (`grid_cells` is the layout's cell
# count and is taken from the config as is).
SIZE_FIELDS = ("max_polygons", "max_polygon_vertices", "max_lanes", "max_agents", "max_centerline_points",
               "max_area_edge_blocks", "max_lane_edge_blocks", "grid_cell_capacity", "grid_local_words")


def scene_sizes(scene) -> dict:
    """The padding sizes of a (possibly batched) `ScoringScene`, by ScoringConfig name (plus
    `grid_cells`), read from its array shapes."""
    sh = lambda name: np.shape(getattr(scene, name))
    wl = sh("grid_map")[-1] // 32
    return dict(max_polygons=sh("area_polygons")[-3], max_polygon_vertices=sh("area_polygons")[-2],
                max_lanes=sh("lane_polygons")[-3], max_agents=sh("agent_boxes")[-2],
                max_centerline_points=sh("centerline")[-2], max_area_edge_blocks=sh("area_edge_blocks")[-3],
                max_lane_edge_blocks=sh("lane_edge_blocks")[-3], grid_cell_capacity=sh("grid_cells")[-1],
                grid_local_words=wl, grid_cells=sh("grid_cells")[-2])


def grid_index_dtype(num_edges: int):
    """The dtype of `grid_cells` for a scene of `num_edges` edges E = (BA + BL) * EDGE_BLOCK (E
    itself marks an unused slot): int16, int32 when E does not fit."""
    return np.int16 if num_edges < np.iinfo(np.int16).max else np.int32


# name -> (module, name there): the names that moved out of this module (#15), forwarded for one release
_MOVED = {
    **{n: ("resad_jax.pdm.build", n) for n in (
        "BASE_SIZES", "bucket_size", "scene_from_json", "candidate_arrays", "synthesize_history")},
    **{n: ("resad_jax.pdm.route", n) for n in ("correct_route", "ego_corners_np")},
    **{n: ("resad_jax.pdm.edge_grid", n) for n in ("edge_grid", "GRID_MARGIN", "GRID_PAD")},
    **{n: ("resad_jax.pdm.batch", n) for n in (
        "pad_scene", "common_sizes", "stack_scenes", "with_pdm_closed", "align_pdm_closed")},
    "TOUCH_EPS": ("resad_jax.geometry", "TOUCH_EPS"),
    "BOX_MARGIN": ("resad_jax.geometry", "BOX_MARGIN"),
    "_PolySet": ("resad_jax.geometry", "PolygonSet"),
    "_point_in_set": ("resad_jax.geometry", "point_in_polygon_set"),
    "_point_set_distance": ("resad_jax.geometry", "point_polygon_set_distance"),
    "_set_polygon_distance": ("resad_jax.geometry", "polygon_set_distance"),
    "_set_touches_polygon": ("resad_jax.geometry", "polygon_set_touches"),
    **{n: ("resad_jax.pdm.constants", n) for n in (
        "AGENT_TYPES", "ALL_TYPES", "AREA_CARPARK", "AREA_INTERSECTION", "AREA_ROADBLOCK", "DEFAULT_SPEED_LIMIT",
        "EGO_FRONT_LENGTH", "EGO_LENGTH", "EGO_REAR_AXLE_TO_CENTER", "EGO_REAR_LENGTH", "EGO_WHEEL_BASE", "EGO_WIDTH",
        "MAP_RADIUS", "STATIC_TYPES")},
}


__getattr__ = deprecation.forwarder(__name__, _MOVED)
