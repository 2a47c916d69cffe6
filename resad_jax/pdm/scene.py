"""`ScoringScene`: one scene for the jnp PDM scorer, as fixed-size padded arrays.

Built on the host (numpy, float64) from the scenario schema of
`shared/fixtures/pdm_reference/README.md` sec. 1 by :func:`scene_from_json`, which runs NAVSIM's
own preprocessing: route correction (roadblock BFS, gap filling, loop cutting), the starting lane
and the Dijkstra centerline, the drivable-area map and the 2 Hz -> 10 Hz interpolation of the
log-replay agents (NAVSIM v1.1 / v2.2 presence rules).

Frame: every coordinate of a `ScoringScene` is in the **ego frame at t = 0** (origin at the ego's
rear axle, x along its heading), in float32. The scene's global pose is kept in `origin` (for
plotting only). All PDM metrics are invariant to this rigid transform; working locally keeps
float32 exact to ~1e-6 m even when the map frame is 2 km away.

Time: agents and red lights are sampled at 10 Hz, t = 0.0 ... 5.0 s (`NUM_OBS_STEPS` = 51).
Ego state vectors follow NAVSIM's `StateIndex` layout (`STATE_DIM` = 11):
x, y, heading, vx, vy, ax, ay, steering angle, steering rate, angular velocity, angular
acceleration (velocities / accelerations at the rear axle, in the ego's own frame).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections import deque
from pathlib import Path
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

from resad_jax import geometry as geo
from resad_jax.pdm.config import ScoringConfig
from resad_jax.pdm.lane_graph import lane_dijkstra
from resad_jax.pdm.constants import (  # noqa: F401  (re-exported: the names callers import from here)
    AGENT_TYPES,
    ALL_TYPES,
    AREA_CARPARK,
    AREA_INTERSECTION,
    AREA_ROADBLOCK,
    DEFAULT_SPEED_LIMIT,
    EDGE_BLOCK,
    EGO_FRONT_LENGTH,
    EGO_LENGTH,
    EGO_REAR_AXLE_TO_CENTER,
    EGO_REAR_LENGTH,
    EGO_WHEEL_BASE,
    EGO_WIDTH,
    MAP_RADIUS,
    NUM_HISTORY_10HZ,
    NUM_OBS_STEPS,
    NUM_POSES,
    STATE_DIM,
    STATIC_TYPES,
)


NUM_REFERENCE_POSES = NUM_POSES + 1  # PDM-Closed's poses at 10 Hz, t = 0 ... 4 s


class SceneError(ValueError):
    """A scenario is malformed or does not fit the padding sizes; the message names the field."""


# --------------------------------------------------------------------------
# The pytree
# --------------------------------------------------------------------------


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
    Edge grid (exact acceleration structure for the point-in-polygon tests, built by `edge_grid`;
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


def with_pdm_closed(scene: ScoringScene, poses: dict | None) -> ScoringScene:
    """`scene` carrying PDM-Closed's reference poses {version: [..., 41, 3]} (None: without)."""
    return dataclasses.replace(scene, pdm_closed=None if poses is None else dict(poses))


def align_pdm_closed(scenes) -> list:
    """`scenes` as they stack: their cached PDM-Closed references kept when every scene has the same
    versions, else dropped from all (the scorer then computes every one)."""
    scenes = list(scenes)
    refs = {None if s.pdm_closed is None else tuple(sorted(s.pdm_closed)) for s in scenes}
    return scenes if len(refs) <= 1 else [with_pdm_closed(s, None) for s in scenes]


# --------------------------------------------------------------------------
# Host-side geometry (float64 numpy, vectorized over sets of polygons)
# --------------------------------------------------------------------------

TOUCH_EPS = 1e-9  # [m] shapely `intersects` of two polygons / a point and a polygon: distance <= this


class _PolySet:
    """Simple polygons (open rings `[n_i, 2]`, float64) concatenated for vectorized tests.

    `v [N, 2]` are the vertices, `w [N, 2]` each vertex's successor on its ring (edge k runs from
    v[k] to w[k]), `owner [N]` the polygon of each vertex, `start [n]` / `count [n]` each polygon's
    first vertex and vertex count. Every per-polygon quantity is a segmented reduction
    (`np.*.reduceat` over `start`), so no test loops over polygons in Python."""

    def __init__(self, v, count):
        self.v = np.asarray(v, dtype=np.float64).reshape(-1, 2)
        self.count = np.asarray(count, dtype=np.int64)
        self.n = len(self.count)
        self.start = np.cumsum(self.count) - self.count
        nxt = np.arange(len(self.v)) + 1
        if self.n:
            nxt[self.start + self.count - 1] = self.start
        self.w = self.v[nxt]
        self.owner = np.repeat(np.arange(self.n), self.count)

    @classmethod
    def of(cls, polys) -> "_PolySet":
        polys = list(polys)
        count = np.fromiter(map(len, polys), np.int64, len(polys))
        return cls(np.concatenate(polys, axis=0) if polys else np.zeros((0, 2)), count)

    def take(self, idx) -> "_PolySet":
        """The polygons `idx` (in that order)."""
        idx = np.asarray(idx, dtype=np.int64)
        cnt = self.count[idx]
        new_start = np.cumsum(cnt) - cnt
        vi = np.arange(int(cnt.sum())) + np.repeat(self.start[idx] - new_start, cnt)
        return _PolySet(self.v[vi], cnt)

    def with_vertices(self, v) -> "_PolySet":
        """Same rings, vertices replaced (e.g. moved to another frame)."""
        return _PolySet(v, self.count)

    def bounds(self):
        """Per-polygon axis-aligned boxes lo, hi `[n, 2]`."""
        return np.minimum.reduceat(self.v, self.start, axis=0), np.maximum.reduceat(self.v, self.start, axis=0)

    def split(self):
        """The polygons as a list of `[n_i, 2]` arrays (views)."""
        return np.split(self.v, self.start[1:]) if self.n else []


def _ray_hits(px, py, x1, y1, x2, y2):
    """Does the +x ray from (px, py) cross the edge (x1, y1)-(x2, y2)? (even-odd rule, boundary
    either side; arguments broadcast)."""
    crosses = (y1 > py) != (y2 > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = x1 + (py - y1) * (x2 - x1) / np.where(y2 - y1 == 0, 1.0, y2 - y1)
    return crosses & (px < x_at)


def _segment_distance(px, py, ax, ay, bx, by):
    """Distance of points (px, py) to segments (ax, ay)-(bx, by) (arguments broadcast)."""
    abx, aby = bx - ax, by - ay
    denom = abx * abx + aby * aby
    degenerate = denom == 0
    t = np.clip(((px - ax) * abx + (py - ay) * aby) / np.where(degenerate, 1.0, denom), 0.0, 1.0)
    t = np.where(degenerate, 0.0, t)
    return np.hypot(ax + t * abx - px, ay + t * aby - py)


def _segments_cross(p1x, p1y, p2x, p2y, q1x, q1y, q2x, q2y):
    """Do segments p1-p2 and q1-q2 cross (proper or touching orientation test; arguments broadcast)."""
    def orient(ax, ay, bx, by, cx, cy):
        return (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)

    d1, d2 = orient(q1x, q1y, q2x, q2y, p1x, p1y), orient(q1x, q1y, q2x, q2y, p2x, p2y)
    d3, d4 = orient(p1x, p1y, p2x, p2y, q1x, q1y), orient(p1x, p1y, p2x, p2y, q2x, q2y)
    return ((d1 > 0) != (d2 > 0)) & ((d3 > 0) != (d4 > 0)) & (d1 * d2 <= 0) & (d3 * d4 <= 0)


def _points_in_polygon(pts, poly):
    """Even-odd test of points `[M, 2]` against one polygon `[Q, 2]` -> `[M]` bool."""
    q, qn = poly, np.roll(poly, -1, axis=0)
    hits = _ray_hits(pts[:, None, 0], pts[:, None, 1], q[None, :, 0], q[None, :, 1], qn[None, :, 0], qn[None, :, 1])
    return np.sum(hits, axis=1) % 2 == 1


def _point_in_set(pt, ps: _PolySet):
    """Even-odd test of one point against every polygon of `ps` -> `[n]` bool."""
    if ps.n == 0:
        return np.zeros(0, bool)
    hits = _ray_hits(pt[0], pt[1], ps.v[:, 0], ps.v[:, 1], ps.w[:, 0], ps.w[:, 1])
    return np.add.reduceat(hits.astype(np.int64), ps.start) % 2 == 1


def _point_set_distance(pt, ps: _PolySet):
    """shapely `distance` of one point to every polygon of `ps` (0 inside or on the boundary) -> `[n]`."""
    pt = np.asarray(pt, dtype=np.float64)
    if ps.n == 0:
        return np.zeros(0)
    d = _segment_distance(pt[0], pt[1], ps.v[:, 0], ps.v[:, 1], ps.w[:, 0], ps.w[:, 1])
    return np.where(_point_in_set(pt, ps), 0.0, np.minimum.reduceat(d, ps.start))


def _set_polygon_distance(ps: _PolySet, poly):
    """shapely `distance` between every polygon of `ps` and the simple polygon `poly [Q, 2]` (0
    when they touch or overlap) -> `[n]`. Same decisions as the per-pair version (first vertex of
    either inside the other, any pair of edges crossing, else the smallest vertex-to-edge
    distance), evaluated for all edge pairs at once."""
    if ps.n == 0:
        return np.zeros(0)
    q = np.asarray(poly, dtype=np.float64)
    qn = np.roll(q, -1, axis=0)
    first_in_q = _points_in_polygon(ps.v[ps.start], q)  # [n]
    q_in = _point_in_set(q[0], ps)  # [n]
    v, w = ps.v[:, None, :], ps.w[:, None, :]  # [N, 1, 2]
    a, b = q[None], qn[None]  # [1, Q, 2]
    cross = _segments_cross(v[..., 0], v[..., 1], w[..., 0], w[..., 1], a[..., 0], a[..., 1], b[..., 0], b[..., 1])
    d = np.minimum(_segment_distance(v[..., 0], v[..., 1], a[..., 0], a[..., 1], b[..., 0], b[..., 1]),
                   _segment_distance(a[..., 0], a[..., 1], v[..., 0], v[..., 1], w[..., 0], w[..., 1]))  # [N, Q]
    any_cross = np.add.reduceat(np.any(cross, axis=1).astype(np.int64), ps.start) > 0
    best = np.minimum.reduceat(np.min(d, axis=1), ps.start)
    return np.where(first_in_q | q_in | any_cross, 0.0, best)


BOX_MARGIN = 1e-6  # [m] bounding boxes further apart than this cannot touch (>> TOUCH_EPS + rounding)


def _set_touches_polygon(ps: _PolySet, poly):
    """`[n]` bool: `_set_polygon_distance(ps, poly) <= TOUCH_EPS`, computed exactly only for the
    polygons whose bounding box comes within BOX_MARGIN of `poly`'s (the others are > BOX_MARGIN
    away, so cannot touch)."""
    out = np.zeros(ps.n, dtype=bool)
    if ps.n == 0:
        return out
    q = np.asarray(poly, dtype=np.float64)
    lo, hi = ps.bounds()
    cand = np.nonzero(np.all(hi >= q.min(0) - BOX_MARGIN, axis=1) & np.all(lo <= q.max(0) + BOX_MARGIN, axis=1))[0]
    if len(cand):
        out[cand] = _set_polygon_distance(ps.take(cand), q) <= TOUCH_EPS
    return out


def _point_in_polygon(pt, poly) -> bool:
    """Even-odd test for one point (boundary: either side)."""
    return bool(_points_in_polygon(np.asarray(pt, dtype=np.float64)[None], np.asarray(poly, dtype=np.float64))[0])


def _polygon_polygon_distance(a, b) -> float:
    """shapely `distance` between two simple polygons (0 when they touch / overlap)."""
    return float(_set_polygon_distance(_PolySet.of([np.asarray(a, dtype=np.float64)]), b)[0])


def _polygons_touch(a, b) -> bool:
    return _polygon_polygon_distance(a, b) <= TOUCH_EPS


def _intersection_area(a, b, resolution=0.1) -> float:
    """Approximate intersection area of two simple polygons by grid sampling (host only; used
    for NAVSIM's route-loop cut, whose threshold is 1 m^2)."""
    lo = np.maximum(a.min(0), b.min(0))
    hi = np.minimum(a.max(0), b.max(0))
    if np.any(hi <= lo):
        return 0.0
    xs = np.arange(lo[0] + resolution / 2, hi[0], resolution)
    ys = np.arange(lo[1] + resolution / 2, hi[1], resolution)
    if len(xs) == 0 or len(ys) == 0:
        return 0.0
    gx, gy = np.meshgrid(xs, ys)
    pts = np.stack([gx.ravel(), gy.ravel()], -1)
    return float(np.sum(_points_in_polygon(pts, a) & _points_in_polygon(pts, b)) * resolution**2)


def _path_headings(points):
    """nuPlan discrete-path headings: direction to the next point; the last repeats."""
    d = np.diff(points, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([h, h[-1:]])


def _path_length(points) -> float:
    return float(np.sum(np.hypot(*np.diff(points, axis=0).T)))


def _to_local(points, origin):
    """Global `[..., 2]` -> the ego frame of `origin` (x, y, heading), float64 (`geometry.to_ego_frame`)."""
    p = np.asarray(points, dtype=np.float64)[..., :2]
    return geo.to_ego_frame(p.reshape(-1, 2), np.asarray(origin, dtype=np.float64), xp=np).reshape(p.shape)


def _rotate_to_local(vectors, origin):
    """Global free vectors `[..., 2]` (velocities) -> the ego frame of `origin`, float64."""
    return geo.rotate_to_ego_frame(np.asarray(vectors, dtype=np.float64), origin[2], xp=np)


def _ego_box_np(pose):
    """Pacifica footprint box [5] (centre x, y, heading, length, width) of a rear-axle pose [3] (float64)."""
    return geo.rear_axle_box(np.asarray(pose, dtype=np.float64), EGO_REAR_AXLE_TO_CENTER, EGO_LENGTH, EGO_WIDTH, xp=np)


def ego_corners_np(pose):
    """Pacifica footprint corners (FL, RL, RR, FR) of a rear-axle pose [3] (float64 numpy)."""
    box = _ego_box_np(pose)
    return geo.box_corners(box, xp=np)


# --------------------------------------------------------------------------
# The map graph
# --------------------------------------------------------------------------


class _Map:
    """The scenario map read the way NAVSIM reads a nuPlan map (host side).

    Besides the id-keyed dicts, the polygons of each layer are held as one `_PolySet` (in dict /
    file order: `rb_set` for roadblocks and connectors, `lane_set`, `isec_set`, `carpark_set`) for
    the vectorized queries. Lane headings and lengths are computed on first use (`heading`,
    `length`): only the lanes near the route are ever asked."""

    def __init__(self, data: dict):
        if not isinstance(data, dict):
            raise SceneError("map: expected an object with 'roadblocks' and 'lanes'")
        for key in ("roadblocks", "lanes"):
            if key not in data or not isinstance(data[key], list):
                raise SceneError(f"map.{key}: missing or not a list")
        self.roadblocks = {}
        for i, rb in enumerate(data["roadblocks"]):
            for key in ("id", "polygon"):
                if key not in rb:
                    raise SceneError(f"map.roadblocks[{i}].{key}: missing")
            self.roadblocks[str(rb["id"])] = dict(
                id=str(rb["id"]), polygon=_poly(rb["polygon"], f"map.roadblocks[{i}].polygon"),
                is_connector=bool(rb.get("is_connector", False)), lanes=[],
            )
        self.lanes = {}
        for i, ln in enumerate(data["lanes"]):
            for key in ("id", "roadblock", "polygon", "centerline"):
                if key not in ln:
                    raise SceneError(f"map.lanes[{i}].{key}: missing")
            rb = str(ln["roadblock"])
            if rb not in self.roadblocks:
                raise SceneError(f"map.lanes[{i}].roadblock: unknown roadblock id {rb!r}")
            cl = np.asarray(ln["centerline"], dtype=np.float64)
            if cl.ndim != 2 or cl.shape[0] < 2 or cl.shape[1] < 2:
                raise SceneError(f"map.lanes[{i}].centerline: expected at least 2 points [x, y]")
            cl = cl[:, :2]
            sl = ln.get("speed_limit_mps")
            self.lanes[str(ln["id"])] = dict(
                id=str(ln["id"]), roadblock=rb, polygon=_poly(ln["polygon"], f"map.lanes[{i}].polygon"),
                centerline=cl, successors=[str(s) for s in ln.get("successors", []) or []],
                speed_limit=None if sl is None else float(sl),
            )
            self.roadblocks[rb]["lanes"].append(str(ln["id"]))
        for lid, ln in self.lanes.items():
            for s in ln["successors"]:
                if s not in self.lanes:
                    raise SceneError(f"map.lanes[id={lid}].successors: unknown lane id {s!r}")
        self.rb_out = {k: [] for k in self.roadblocks}
        self.rb_in = {k: [] for k in self.roadblocks}
        for lid, ln in self.lanes.items():
            for s in ln["successors"]:
                a, b = ln["roadblock"], self.lanes[s]["roadblock"]
                if b not in self.rb_out[a]:
                    self.rb_out[a].append(b)
                if a not in self.rb_in[b]:
                    self.rb_in[b].append(a)
        self.intersections = [
            (str(o.get("id", i)), _poly(o["polygon"], f"map.intersections[{i}].polygon"))
            for i, o in enumerate(data.get("intersections", []) or [])
        ]
        self.carparks = [
            (str(o.get("id", i)), _poly(o["polygon"], f"map.carparks[{i}].polygon"))
            for i, o in enumerate(data.get("carparks", []) or [])
        ]
        self.rb_ids = list(self.roadblocks)
        self.rb_is_connector = np.array([rb["is_connector"] for rb in self.roadblocks.values()], dtype=bool)
        self.rb_set = _PolySet.of(rb["polygon"] for rb in self.roadblocks.values())
        self.lane_ids = list(self.lanes)
        self.lane_index = {lid: i for i, lid in enumerate(self.lane_ids)}
        self.lane_set = _PolySet.of(ln["polygon"] for ln in self.lanes.values())
        self.isec_set = _PolySet.of(p for _, p in self.intersections)
        self.carpark_set = _PolySet.of(p for _, p in self.carparks)
        self._headings, self._lengths = {}, {}

    def heading(self, lid: str) -> np.ndarray:
        """The lane's discrete-path headings `[n]` (nuPlan: direction to the next point)."""
        h = self._headings.get(lid)
        if h is None:
            h = self._headings[lid] = _path_headings(self.lanes[lid]["centerline"])
        return h

    def length(self, lid: str) -> float:
        """The lane's baseline-path length [m]."""
        n = self._lengths.get(lid)
        if n is None:
            n = self._lengths[lid] = _path_length(self.lanes[lid]["centerline"])
        return n


def _poly(value, field) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[0] < 3 or arr.shape[1] < 2:
        raise SceneError(f"{field}: expected a list of at least 3 [x, y] points")
    arr = arr[:, :2]
    # closed ring -> open (np.allclose(first, last) with its default tolerances, on two scalars)
    (x0, y0), (x1, y1) = arr[0].tolist(), arr[-1].tolist()
    if len(arr) > 3 and abs(x0 - x1) <= 1e-8 + 1e-5 * abs(x1) and abs(y0 - y1) <= 1e-8 + 1e-5 * abs(y1):
        arr = arr[:-1]
    return arr


def _bfs_roadblocks(m: _Map, start: str, targets, max_depth: int, forward: bool):
    """NAVSIM's BreadthFirstSearchRoadBlock (level by level, parents keyed by id and depth)."""
    targets = [targets] if isinstance(targets, str) else list(targets)
    queue = deque([start, None])
    parent = {(start, 1): None}
    end_edge, end_depth, depth, found = start, 1, 1, False
    while queue:
        cur = queue.popleft()
        if depth > max_depth:
            break
        if cur is None:
            depth += 1
            queue.append(None)
            if queue[0] is None:
                break
            continue
        if cur in targets and depth <= max_depth:
            end_edge, end_depth, found = cur, depth, True
            break
        for nxt in (m.rb_out[cur] if forward else m.rb_in[cur]):
            queue.append(nxt)
            parent[(nxt, depth + 1)] = cur
            end_edge, end_depth = nxt, depth + 1
    path = [end_edge]
    d = end_depth
    while parent.get((path[-1], d)) is not None:
        path.append(parent[(path[-1], d)])
        d -= 1
    if forward:
        path.reverse()
    return path, found


def _roadblock_candidates(m: _Map, pose, route_ids):
    """NAVSIM get_current_roadblock_candidates (radius 1 m square query around the rear axle).

    The square query tests every roadblock at once (`_set_polygon_distance`); candidates are
    listed roadblocks first, then connectors, each in map order (as before)."""
    x, y, h = pose
    square = np.array([[x - 1, y - 1], [x + 1, y - 1], [x + 1, y + 1], [x - 1, y + 1]])
    order = np.concatenate([np.nonzero(~m.rb_is_connector)[0], np.nonzero(m.rb_is_connector)[0]])
    touch = _set_touches_polygon(m.rb_set, square)
    cands = [m.rb_ids[i] for i in order if touch[i]]
    if not cands:
        dist = _point_set_distance((x, y), m.rb_set)
        for want_conn in (False, True):
            idx = order[m.rb_is_connector[order] == want_conn]
            if len(idx):
                cands.append(m.rb_ids[int(idx[np.argmin(dist[idx])])])  # first of the nearest
    on_route, on_route_err, other, other_err = [], [], [], []
    rb_disp = []
    for k in cands:
        lane_disp = np.inf
        for lid in m.roadblocks[k]["lanes"]:
            cl = m.lanes[lid]["centerline"]
            dists = np.hypot(cl[:, 0] - x, cl[:, 1] - y)
            i = int(np.argmin(dists))
            herr = abs(float(geo.wrap_angle(m.heading(lid)[i] - h)))
            derr = float(dists[i])
            lane_disp = min(lane_disp, derr)
            if herr < np.pi / 4 and derr < 3.0:
                if k in route_ids:
                    on_route.append(k)
                    on_route_err.append(derr)
                else:
                    other.append(k)
                    other_err.append(derr)
        rb_disp.append(lane_disp)
    if on_route:
        return on_route[int(np.argmin(on_route_err))], on_route
    if other:
        return other[int(np.argmin(other_err))], other
    if not cands:
        raise SceneError("map.roadblocks: no roadblock near the ego")
    return cands[int(np.argmin(rb_disp))], cands


def correct_route(m: _Map, pose, route_ids) -> list[str]:
    """NAVSIM route_roadblock_correction (fixes 1-3) on a deduplicated route."""
    route = list(dict.fromkeys(str(r) for r in route_ids))
    for r in route:
        if r not in m.roadblocks:
            raise SceneError(f"route_roadblock_ids: unknown roadblock id {r!r}")
    if not route:
        raise SceneError("route_roadblock_ids: empty")
    start, start_cands = _roadblock_candidates(m, pose, set(route))
    if start not in route:
        path, found = _bfs_roadblocks(m, route[0], start_cands, 15, forward=False)
        if found:
            route[:0] = path[:-1]
        else:
            path, found = _bfs_roadblocks(m, start, route[:3], 30, forward=True)
            if found:
                end_idx = int(np.argmax(np.array(route) == path[-1]))
                route = route[end_idx + 1:]
                route[:0] = path
    to_insert = {}
    for i in range(len(route) - 1):
        if route[i] in m.rb_in[route[i + 1]]:
            continue
        path, found = _bfs_roadblocks(m, route[i], route[i + 1], 30, forward=True)
        if found and len(path) >= 3:
            to_insert[i] = path[1:-1]
    offset = 1
    for i, path in to_insert.items():
        route[i + offset:i + offset] = path
        offset += len(path)
    # Fix 3: cut loops (a roadblock connector overlapping an earlier one by > 1 m^2)
    seen, loop_idx = [], None
    for idx, rid in enumerate(route):
        rb = m.roadblocks[rid]
        if not rb["is_connector"]:
            continue
        if not seen:
            seen.append(rb["polygon"])
            continue
        if any(_intersection_area(p, rb["polygon"]) > 1.0 for p in seen):
            loop_idx = idx
            break
        seen.append(rb["polygon"])
    if loop_idx:
        route = route[:loop_idx]
    return list(dict.fromkeys(route))


def _starting_lane(m: _Map, pose, route_lanes: list[str]) -> str:
    """NAVSIM AbstractPDMPlanner._get_starting_lane (all lanes tested at once)."""
    x, y, h = pose
    route_set = set(route_lanes)
    on_route = np.array([lid in route_set for lid in m.lane_ids], dtype=bool)
    touch = on_route & (_point_set_distance((x, y), m.lane_set) <= TOUCH_EPS)
    cands, herrs = [], []
    for i in np.nonzero(touch)[0]:  # drivable-map order is irrelevant: ties broken by argmin below
        lid = m.lane_ids[i]
        cl = m.lanes[lid]["centerline"]
        d = np.hypot(cl[:, 0] - x, cl[:, 1] - y)
        cands.append(lid)
        herrs.append(abs(float(geo.wrap_angle(m.heading(lid)[int(np.argmin(d))] - h))))
    if cands:
        return cands[int(np.argmin(herrs))]
    if not route_lanes:
        raise SceneError("route_roadblock_ids: the corrected route has no lanes")
    centre = _ego_box_np(pose)[:2]
    lanes = m.lane_set.take([m.lane_index[lid] for lid in route_lanes])
    inside = np.nonzero(_point_in_set(centre, lanes))[0]
    if len(inside):
        return route_lanes[int(inside[0])]
    d = _set_polygon_distance(lanes, ego_corners_np(pose))
    return route_lanes[int(np.argmin(d))]


def _dijkstra_centerline(m: _Map, start_lane: str, route: list[str], route_lanes: list[str], depth=30):
    """NAVSIM Dijkstra on the lane graph (edge cost = baseline length) to the last roadblock of
    the route window; returns the list of lane ids."""
    rb = m.lanes[start_lane]["roadblock"]
    start_idx = route.index(rb) if rb in route else 0
    target = route[start_idx:start_idx + depth][-1]
    path, _ = lane_dijkstra(start_lane, lambda lid: m.lanes[lid]["roadblock"] == target,
                            lambda lid: m.lanes[lid]["successors"], m.length, set(route_lanes))
    return path


# --------------------------------------------------------------------------
# Agents and ego
# --------------------------------------------------------------------------


def _interpolate_agent(states, n_entries: int):
    """2 Hz entries (list with None) -> (values [51, 5] = x, y, heading, vx, vy; valid [51]).

    NAVSIM presence rules: present between the first and last non-null entry within the window
    (the first `n_entries` entries), gaps interpolated straight across; exactly one non-null entry
    -> static at every step. Heading is unwrapped before interpolating.
    """
    entries = list(states)[:n_entries]
    idx = [j for j, s in enumerate(entries) if s is not None]
    out = np.zeros((NUM_OBS_STEPS, 5))
    valid = np.zeros(NUM_OBS_STEPS, dtype=bool)
    if not idx:
        return out, valid
    vals = np.array([np.asarray(entries[j], dtype=np.float64)[:5] for j in idx])
    if len(idx) == 1:
        out[:] = vals[0]
        valid[:] = True
        return out, valid
    vals[:, 2] = np.unwrap(vals[:, 2])
    t_entries = np.array(idx, dtype=np.float64) * 0.5
    t = np.arange(NUM_OBS_STEPS) * 0.1
    present = (t >= t_entries[0] - 1e-9) & (t <= t_entries[-1] + 1e-9)
    for c in range(5):
        out[:, c] = np.interp(t, t_entries, vals[:, c])
    out[:, 2] = geo.wrap_angle(out[:, 2])
    valid[:] = present
    return out, valid


def _ego_vector(e, field, origin=None) -> np.ndarray:
    try:
        x, y, h = float(e["x"]), float(e["y"]), float(e["heading"])
        vx, vy = float(e.get("vx", 0.0)), float(e.get("vy", 0.0))
        ax, ay = float(e.get("ax", 0.0)), float(e.get("ay", 0.0))
    except (KeyError, TypeError, ValueError):
        raise SceneError(f"{field}: expected an object with numeric x, y, heading, vx, vy, ax, ay") from None
    s = np.zeros(STATE_DIM)
    s[:7] = (x, y, h, vx, vy, ax, ay)
    if origin is not None:
        s[:2] = _to_local(s[:2], origin)
        s[2] = float(geo.wrap_angle(h - origin[2]))
    return s


def synthesize_history(ego: np.ndarray) -> np.ndarray:
    """README 1.2: constant-acceleration straight back-extrapolation at t = -1.5, -1.0, -0.5 s;
    a state whose speed would be negative stands still where the speed reached 0."""
    x, y, h, vx, _, ax = ego[0], ego[1], ego[2], ego[3], ego[4], ego[5]
    out = np.zeros((3, STATE_DIM))
    for i, t in enumerate((-1.5, -1.0, -0.5)):
        v = vx + ax * t
        if v < 0:
            t0 = -vx / ax if ax != 0 else 0.0  # time (<0) where the speed reached 0
            ds, v, a = vx * t0 + 0.5 * ax * t0 * t0, 0.0, 0.0
        else:
            ds, a = vx * t + 0.5 * ax * t * t, ax
        out[i, :7] = (x + ds * math.cos(h), y + ds * math.sin(h), h, v, 0.0, a, 0.0)
    return out


def _history_10hz(hist4: np.ndarray) -> np.ndarray:
    """[4, 11] at t = -1.5, -1.0, -0.5, 0.0 -> [16, 11] at t = -1.5 ... 0.0 (linear, heading unwrapped)."""
    t4 = np.array([-1.5, -1.0, -0.5, 0.0])
    t = np.round(np.arange(-15, 1) * 0.1, 10)
    h = hist4.copy()
    h[:, 2] = np.unwrap(h[:, 2])
    out = np.stack([np.interp(t, t4, h[:, c]) for c in range(STATE_DIM)], axis=-1)
    out[:, 2] = geo.wrap_angle(out[:, 2])
    return out


# --------------------------------------------------------------------------
# Padding sizes (measured per scene, picked from buckets, capped by the config)
# --------------------------------------------------------------------------

# The padding sizes of a ScoringScene, by their ScoringConfig names (`grid_cells` is the layout's cell
# count and is taken from the config as is).
SIZE_FIELDS = ("max_polygons", "max_polygon_vertices", "max_lanes", "max_agents", "max_centerline_points",
               "max_area_edge_blocks", "max_lane_edge_blocks", "grid_cell_capacity", "grid_local_words")
# The smallest padding of each size: the first bucket. These are the fixed sizes the scorer used before
# sizes were measured (every scene of the synthetic default fits them), so such scenes keep their shapes
# and compiled programs. Larger scenes take the next bucket: base * 1.5, 2, 3, 4, 6, ... (local words:
# powers of two), never above the config's cap.
BASE_SIZES = dict(max_polygons=64, max_polygon_vertices=128, max_lanes=64, max_agents=64,
                  max_centerline_points=256, max_area_edge_blocks=128, max_lane_edge_blocks=256,
                  grid_cell_capacity=256, grid_local_words=2)


def bucket_size(need: int, field: str, cap: int, base: Optional[int] = None, message: Optional[str] = None) -> int:
    """The padding size for a measured `need`: the smallest bucket >= need (base, 1.5 base, 2 base,
    3 base, 4 base, ... ; powers of two times base for `grid_local_words`), clipped to `cap`.

    Raises:
      SceneError naming `field` (scoring.<field>) when `need > cap`; `message` describes the need.
    """
    need, cap = int(need), int(cap)
    if need > cap:
        what = message or f"the scene needs {need}"
        raise SceneError(f"{field}: {what}; raise scoring.{field} to at least {need}")
    v = min(int(BASE_SIZES.get(field, 1) if base is None else base), cap)
    steps = (2.0,) if field == "grid_local_words" else (1.5, 4.0 / 3.0)
    k = 0
    while v < need:
        v = int(math.ceil(v * steps[k % len(steps)]))
        k += 1
    return min(v, cap)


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


def _pad_set(ps: _PolySet, max_n, max_v):
    """Polygons -> padded `[max_n, max_v, 2]` (padding vertices repeat vertex 0), vertex mask, valid."""
    arr = np.zeros((max_n, max_v, 2))
    mask = np.zeros((max_n, max_v), dtype=bool)
    if ps.n:
        j = np.arange(max_v)
        mask[: ps.n] = j[None, :] < ps.count[:, None]
        idx = ps.start[:, None] + np.where(mask[: ps.n], j[None, :], 0)  # padding -> the polygon's vertex 0
        arr[: ps.n] = ps.v[idx]
    valid = np.arange(max_n) < ps.n
    return arr, mask, valid


def _num_edge_blocks(ps: _PolySet) -> int:
    return int(np.sum(-(-ps.count // EDGE_BLOCK)))


def _edge_blocks_of(ps: _PolySet, max_blocks):
    """Polygon edges in blocks of EDGE_BLOCK: ([max_blocks, EDGE_BLOCK, 4], owner [max_blocks]).
    Polygon i's edges fill ceil(n_i / 8) consecutive blocks; padding edges lie at y = 1e9."""
    out = np.tile(np.array([0.0, 1e9, 0.0, 1e9]), (max_blocks, EDGE_BLOCK, 1))
    own = np.full(max_blocks, -1, dtype=np.int32)
    if ps.n:
        nb = -(-ps.count // EDGE_BLOCK)
        first_block = np.cumsum(nb) - nb
        j = np.arange(len(ps.v)) - np.repeat(ps.start, ps.count)  # edge index within its polygon
        block = np.repeat(first_block, ps.count) + j // EDGE_BLOCK
        out[block, j % EDGE_BLOCK] = np.concatenate([ps.v, ps.w], axis=1)
        own[: int(nb.sum())] = np.repeat(np.arange(ps.n), nb)
    return out, own


def _edge_blocks(polys, max_blocks, field):
    """Polygon edges in blocks of EDGE_BLOCK: ([B, EDGE_BLOCK, 4], owner [B])."""
    ps = _PolySet.of([np.asarray(p, dtype=np.float64) for p in polys])
    need = _num_edge_blocks(ps)
    if need > max_blocks:
        raise SceneError(
            f"{field}: the scene's polygons need {need} edge blocks; raise scoring.{field} to at least {need}"
        )
    return _edge_blocks_of(ps, max_blocks)


GRID_MARGIN = 0.05  # [m] cell extents are widened by this (>> float32 rounding of cell index / crossing abscissa)
GRID_PAD = 1.0  # [m] the grid covers the edges' bounding box grown by this


def edge_grid(area_edge_blocks, lane_edge_blocks, area_block_owner, lane_block_owner, num_area_polygons: int,
              num_cells: int, capacity: int, local_words: int = 1):
    """Uniform-grid index of the polygon edges for :func:`resad_jax.pdm.metrics.polygon_local_bits`.

    Polygons are numbered globally: area polygon p -> p, lane polygon l -> P + l (P =
    `num_area_polygons`, the area padding size). Each cell numbers the distinct polygons of its
    listed edges locally (0 ... 32 * local_words - 1, in increasing global id) and stores its edges
    grouped by local word: slots [j * CAP / local_words, (j + 1) * CAP / local_words) hold the edges
    of the polygons of local word j. A cell lists every non-horizontal edge whose y-range meets the
    cell's y-range and whose x-max is right of the cell's left side (both widened by GRID_MARGIN):
    every edge that can cross the +x ray of a point in the cell.

    Args:
      area_edge_blocks / lane_edge_blocks: `[BA, 8, 4]` / `[BL, 8, 4]` (x1, y1, x2, y2), as stored
        in the scene (converted to float32 here, as the scene holds them).
      area_block_owner / lane_block_owner: `[BA]` / `[BL]` polygon index per block (-1 padding).
      num_cells: cells NC; the layout (nx, ny) with nx * ny = NC, nx in 1, 2, 4, ..., is chosen
        per scene to minimise the largest cell list.
      capacity: CAP, slots per cell (all local words together).
      local_words: W_l, uint32 words of the per-cell polygon bit sets (32 polygons per cell each).
    Returns:
      dict of numpy arrays: grid_cells [NC, CAP] (edge index; E = BA*8 + BL*8 marks unused slots;
      int16, int32 when E does not fit), grid_slot_bit [NC, CAP] int8 (local bit of the slot's
      polygon within its word), grid_map [NC, 32 * W_l] int16 (global polygon id of each local
      index, -1 unused), grid_lo [2] float32, grid_cell_size [2] float32, grid_shape [2] int32,
      grid_max_count [W_l] int32 (largest slot count of each local word over the cells).
    Raises:
      SceneError (`grid_cell_capacity` / `grid_local_words`) when a cell does not fit.
    """
    plan = _edge_grid_plan(area_edge_blocks, lane_edge_blocks, area_block_owner, lane_block_owner,
                           num_area_polygons, num_cells)
    return _edge_grid_fill(plan, capacity, local_words)


def _count_below(bounds, v, side: str):
    """`np.searchsorted(bounds, v, side)` for the evenly spaced, increasing cell bounds of the grid:
    a guess from the spacing, then exact corrections against `bounds` itself (a few vectorized
    passes; same result as the binary search, several times faster for unsorted `v`)."""
    n = len(bounds)
    if n == 1:
        return (bounds[0] <= v if side == "right" else bounds[0] < v).astype(np.int64)
    step = (bounds[-1] - bounds[0]) / (n - 1)
    g = np.clip(np.floor((v - bounds[0]) / step).astype(np.int64) + 1, 0, n)
    before = (lambda a: a <= v) if side == "right" else (lambda a: a < v)  # bounds counted below v
    while True:  # g = count of bounds before v: bounds[g - 1] before v, bounds[g] not
        up = (g < n) & before(bounds[np.minimum(g, n - 1)])
        down = (g > 0) & ~before(bounds[np.maximum(g - 1, 0)])
        if not (up.any() or down.any()):
            return g
        g = g + up - down


def _edge_grid_plan(area_edge_blocks, lane_edge_blocks, area_block_owner, lane_block_owner, num_area_polygons,
                    num_cells):
    """Everything of :func:`edge_grid` that does not depend on the cell capacity / local words:
    the layout, every (cell, edge) listing with the edge's local polygon number, and the sizes the
    grid needs (`need_local_words`, `need_region`: the most slots any cell uses in one local word).

    Vectorized: an edge's cells form a rectangle of the layout (a contiguous row range, found with
    `searchsorted` on the same float64 cell bounds as the per-cell comparisons, times the columns
    left of its x-max), so cell counts come from a 2-D prefix sum and the listings are generated
    edge by edge with `np.repeat`, in increasing edge order within each cell."""
    blk = np.asarray(area_edge_blocks).shape[-2]
    e32 = np.concatenate([np.asarray(area_edge_blocks, np.float32).reshape(-1, 4),
                          np.asarray(lane_edge_blocks, np.float32).reshape(-1, 4)])
    oa = np.repeat(np.asarray(area_block_owner), blk)
    ol = np.repeat(np.asarray(lane_block_owner), blk)
    E = len(e32)
    P = int(num_area_polygons)
    owner = np.concatenate([oa, np.where(ol >= 0, ol + P, -1)]).astype(np.int64)
    e = e32.astype(np.float64)
    # padding edges (y = 1e9) and horizontal edges never cross a horizontal ray
    real = np.nonzero((e[:, 1] < 1e8) & (e[:, 3] < 1e8) & (e32[:, 1] != e32[:, 3]) & (owner >= 0))[0]
    plan = dict(E=E, num_cells=num_cells, real=real)
    if len(real) == 0:
        plan.update(need_local_words=1, need_region=0)
        return plan
    er = e[real]
    xmax = np.maximum(er[:, 0], er[:, 2])
    ymin, ymax = np.minimum(er[:, 1], er[:, 3]), np.maximum(er[:, 1], er[:, 3])
    lo = np.array([np.minimum(er[:, 0], er[:, 2]).min(), ymin.min()]) - GRID_PAD
    hi = np.array([xmax.max(), ymax.max()]) + GRID_PAD
    lo32 = lo.astype(np.float32)
    best = None
    nx = 1
    while nx <= num_cells and num_cells % nx == 0:
        ny = num_cells // nx
        size32 = ((hi - lo32) / np.array([nx, ny])).astype(np.float32) * np.float32(1.0 + 1e-6)
        size = size32.astype(np.float64)
        y0 = lo32[1] + np.arange(ny) * size[1]
        # cell (iy, ix) lists edge r iff ymax >= y0[iy] - m, ymin <= y0[iy] + size_y + m, xmax >= x0[ix] - m:
        # rows [row_lo, row_hi) (the bounds increase with the index); its first column holds every
        # edge of the row that any column does, so the fullest cell is a row's first
        row_hi = _count_below(y0 - GRID_MARGIN, ymax, "right")
        row_lo = _count_below(y0 + size[1] + GRID_MARGIN, ymin, "left")
        in_col0 = xmax >= lo32[0] - GRID_MARGIN  # x0[0] = lo32[0]
        ok = (row_hi > row_lo) & in_col0
        per_row = np.cumsum(np.bincount(row_lo[ok], minlength=ny + 1) - np.bincount(row_hi[ok], minlength=ny + 1))
        top = int(per_row.max())
        if best is None or top < best[0]:
            best = (top, nx, ny, size32, row_lo, row_hi)
        nx *= 2
    _, nx, ny, size32, row_lo, row_hi = best
    size = size32.astype(np.float64)
    x0 = lo32[0] + np.arange(nx) * size[0]
    col_hi = _count_below(x0 - GRID_MARGIN, xmax, "right")  # columns [0, col_hi)
    # every (cell, edge) listing: edge by edge, then sorted by (cell, edge)
    n_rows = np.maximum(row_hi - row_lo, 0)
    rr = np.repeat(np.arange(len(real)), n_rows)  # (edge, row) pairs
    row = row_lo[rr] + np.arange(len(rr)) - np.repeat(np.cumsum(n_rows) - n_rows, n_rows)
    per = col_hi[rr]
    pair = np.repeat(np.arange(len(rr)), per)  # (edge, row, column) listings
    col = np.arange(len(pair)) - np.repeat(np.cumsum(per) - per, per)
    cell = row[pair] * nx + col
    shift = max(int(E).bit_length(), 1)
    key = np.sort((cell << shift) | real[rr[pair]])
    cell, edge = key >> shift, key & ((1 << shift) - 1)
    poly = owner[edge]
    idx = np.arange(len(key))
    start = np.ones(len(key), dtype=bool)  # first listing of its cell
    start[1:] = cell[1:] != cell[:-1]
    if np.all(owner[real][1:] >= owner[real][:-1]):
        # polygons own contiguous edge ranges in increasing id (as scene_from_json lays them out): in
        # (cell, edge) order a cell's polygons come in increasing id, so a polygon's local number is
        # the count of polygon changes since the cell's first listing, and each (cell, local word)
        # group of listings is contiguous, in edge order
        new_entry = start.copy()  # first listing of each (cell, polygon)
        new_entry[1:] |= poly[1:] != poly[:-1]
        count = np.cumsum(new_entry)
        local = count - count[np.maximum.accumulate(np.where(start, idx, 0))]
        word = local // 32
        n_words = int(word.max()) + 1
        gstart = start.copy()
        gstart[1:] |= word[1:] != word[:-1]
        pos = idx - np.maximum.accumulate(np.where(gstart, idx, 0))
    else:  # any other edge order: rank among the cell's distinct polygons, then sort by (cell, word)
        n_poly = int(owner.max()) + 1
        ukey, first_at, inverse = np.unique(cell * n_poly + poly, return_index=True, return_inverse=True)
        ucell = ukey // n_poly
        local = (np.arange(len(ukey)) - np.searchsorted(ucell, ucell, side="left"))[inverse]
        new_entry = np.zeros(len(key), dtype=bool)
        new_entry[first_at] = True
        word = local // 32
        n_words = int(word.max()) + 1
        group = cell * n_words + word
        order = np.argsort(group, kind="stable")
        gs = group[order]
        gstart = np.ones(len(gs), dtype=bool)
        gstart[1:] = gs[1:] != gs[:-1]
        pos = np.empty(len(group), dtype=np.int64)
        pos[order] = idx - np.maximum.accumulate(np.where(gstart, idx, 0))
    counts = np.bincount(cell * n_words + word, minlength=num_cells * n_words).reshape(num_cells, n_words)
    polys_per_cell = np.bincount(cell[new_entry], minlength=num_cells)
    plan.update(lo32=lo32, size32=size32, nx=nx, ny=ny, cell=cell, edge=edge, local=local, word=word, pos=pos,
                ucell=cell[new_entry], upoly=poly[new_entry], rank=local[new_entry], counts=counts,
                need_local_words=max(1, -(-int(polys_per_cell.max()) // 32)), max_polys=int(polys_per_cell.max()),
                need_region=int(counts.max()))
    return plan


def _grid_index_dtype(E: int):
    return np.int16 if E < np.iinfo(np.int16).max else np.int32


def _edge_grid_fill(plan, capacity, local_words):
    """The grid arrays of a plan for `capacity` slots per cell and `local_words` words (see :func:`edge_grid`)."""
    E, num_cells = plan["E"], plan["num_cells"]
    nl = 32 * local_words
    region = capacity // local_words
    if region * local_words != capacity:
        raise SceneError(f"grid_cell_capacity: {capacity} must be a multiple of grid_local_words ({local_words})")
    table = np.full((num_cells, capacity), E, dtype=_grid_index_dtype(E))
    slot_bit = np.zeros((num_cells, capacity), dtype=np.int8)
    gmap = np.full((num_cells, nl), -1, dtype=np.int16)
    if len(plan["real"]) == 0:
        return dict(grid_cells=table, grid_slot_bit=slot_bit, grid_map=gmap, grid_lo=np.zeros(2, np.float32),
                    grid_cell_size=np.ones(2, np.float32), grid_shape=np.array([1, num_cells], np.int32),
                    grid_max_count=np.zeros(local_words, np.int32))
    if plan["max_polys"] > nl:
        raise SceneError(f"grid_local_words: a grid cell meets {plan['max_polys']} polygons; raise "
                         f"scoring.grid_local_words to at least {plan['need_local_words']}")
    if plan["need_region"] > region:
        need = plan["need_region"] * local_words
        raise SceneError(f"grid_cell_capacity: a grid cell needs {need} edge slots; "
                         f"raise scoring.grid_cell_capacity to at least {need} (or scoring.grid_cells)")
    gmap[plan["ucell"], plan["rank"]] = plan["upoly"]
    col = plan["word"] * region + plan["pos"]
    table[plan["cell"], col] = plan["edge"]
    slot_bit[plan["cell"], col] = plan["local"] % 32
    max_count = np.zeros(local_words, np.int32)
    nw = plan["counts"].shape[1]
    max_count[:nw] = plan["counts"].max(axis=0)
    return dict(grid_cells=table, grid_slot_bit=slot_bit, grid_map=gmap, grid_lo=plan["lo32"],
                grid_cell_size=plan["size32"], grid_shape=np.array([plan["nx"], plan["ny"]], np.int32),
                grid_max_count=max_count)


# --------------------------------------------------------------------------
# scene_from_json
# --------------------------------------------------------------------------


def _load(path_or_dict) -> dict:
    if isinstance(path_or_dict, dict):
        return path_or_dict
    p = Path(path_or_dict)
    try:
        with open(p) as f:
            return json.load(f)
    except FileNotFoundError:
        raise SceneError(f"{p}: no such scenario file") from None
    except json.JSONDecodeError as e:
        raise SceneError(f"{p}: not valid JSON ({e})") from None


def scene_from_json(path_or_dict, config: Optional[ScoringConfig] = None, version: Optional[str] = None,
                    return_info: bool = False, min_sizes: Optional[dict] = None, as_numpy: bool = False):
    """Builds a `ScoringScene` from a scenario (file path or dict in the fixture schema).

    Padding sizes are measured: the build counts what the scene needs (area polygons, lanes,
    vertices of the largest polygon, agents, centerline points, edge blocks, the fullest grid cell,
    the most polygons in one grid cell) and pads each to its bucket (:func:`bucket_size`: the
    `BASE_SIZES`, then 1.5x / 2x / 3x / ... steps), so that scenes of one map family share shapes
    and a denser map needs no config change. `config`'s size fields are the caps.

    Args:
      path_or_dict: the scenario JSON (README sec. 1 of the pdm_reference fixtures).
      config: `ScoringConfig`: the caps of the padding sizes (`SIZE_FIELDS`), `grid_cells` (the grid
        layout's cell count, used as is) and `version`; default `ScoringConfig()`.
      version: "v1" (agents read from 11 2 Hz entries, t <= 5 s) or "v2" (9 entries, t <= 4 s,
        agents overlapping the ego at t = 0 removed); default `config.version`.
      return_info: also return a dict of host-side details (ids of the corrected route, the
        centerline lanes, the starting lane, agent tokens and candidate names / poses, and
        `needs` / `sizes`: the measured minimum and the chosen padding of each size).
      min_sizes: optional dict (SIZE_FIELDS names) of sizes to pad to at least (e.g. a split's
        common sizes), still capped by `config`.
      as_numpy: return numpy arrays instead of jnp (host-side caches, worker processes).
    Returns:
      `ScoringScene` (jnp arrays, or numpy with `as_numpy`), or `(scene, info)`.
    Raises:
      SceneError naming the field when the input is malformed or a size needed exceeds its cap.
    """
    config = config or ScoringConfig()
    version = version or config.version
    if version not in ("v1", "v2"):
        raise SceneError(f"version: expected 'v1' or 'v2', got {version!r}")
    d = _load(path_or_dict)
    name = d.get("name", "<scenario>")
    for key in ("map", "route_roadblock_ids", "ego"):
        if key not in d:
            raise SceneError(f"{name}: missing key {key!r}")
    min_sizes = dict(min_sizes or {})
    unknown = set(min_sizes) - set(SIZE_FIELDS)
    if unknown:
        raise SceneError(f"min_sizes: unknown size names {sorted(unknown)} (expected some of {', '.join(SIZE_FIELDS)})")
    needs, sizes = {}, {}

    def pick(field, need, message=None):
        needs[field] = int(need)
        sizes[field] = bucket_size(max(int(need), int(min_sizes.get(field, 0))), field, getattr(config, field),
                                   message=message if need >= min_sizes.get(field, 0) else None)
        return sizes[field]

    m = _Map(d["map"])
    ego_g = _ego_vector(d["ego"], "ego")
    pose_g = ego_g[:3].copy()
    origin = pose_g.copy()

    # --- route, starting lane, centerline (global frame, float64) ---
    route = correct_route(m, pose_g, d["route_roadblock_ids"])
    route_lanes = [lid for rb in route for lid in m.roadblocks[rb]["lanes"]]
    start_lane = _starting_lane(m, pose_g, route_lanes)
    cl_lanes = _dijkstra_centerline(m, start_lane, route, route_lanes)
    cl_pts = np.concatenate([m.lanes[l]["centerline"] for l in cl_lanes], axis=0)
    cl_head = np.concatenate([m.heading(l) for l in cl_lanes], axis=0)

    # --- drivable-area map: objects touching the 200 m square around the ego box centre ---
    cx, cy = (float(v) for v in _ego_box_np(pose_g)[:2])
    square = np.array([[cx - MAP_RADIUS, cy - MAP_RADIUS], [cx + MAP_RADIUS, cy - MAP_RADIUS],
                       [cx + MAP_RADIUS, cy + MAP_RADIUS], [cx - MAP_RADIUS, cy + MAP_RADIUS]])

    def near(ps: _PolySet):
        """`[n]` bool: the polygon touches the square (bounding boxes first, then the exact test)."""
        out = np.zeros(ps.n, dtype=bool)
        if ps.n == 0:
            return out
        lo, hi = ps.bounds()
        box = ~(np.any(hi < square[0], axis=1) | np.any(lo > square[2], axis=1))
        # a box strictly inside the square: its first vertex is inside, so it touches
        inside = np.all(lo > square[0], axis=1) & np.all(hi < square[2], axis=1)
        out[inside] = True
        cand = np.nonzero(box & ~inside)[0]
        out[cand] = _set_polygon_distance(ps.take(cand), square) <= TOUCH_EPS
        return out

    rb_near = near(m.rb_set)
    area_idx, kinds, lane_ids = [], [], []
    for i in np.nonzero(rb_near)[0]:
        rb = m.roadblocks[m.rb_ids[i]]
        if not rb["is_connector"]:
            area_idx.append(i)
            kinds.append(AREA_ROADBLOCK)
        lane_ids.extend(rb["lanes"])
    isec_idx = np.nonzero(near(m.isec_set))[0]
    park_idx = np.nonzero(near(m.carpark_set))[0]
    kinds += [AREA_INTERSECTION] * len(isec_idx) + [AREA_CARPARK] * len(park_idx)
    area_set = _PolySet(np.concatenate([m.rb_set.take(area_idx).v, m.isec_set.take(isec_idx).v,
                                        m.carpark_set.take(park_idx).v]),
                        np.concatenate([m.rb_set.count[area_idx], m.isec_set.count[isec_idx],
                                        m.carpark_set.count[park_idx]]).astype(np.int64))
    lane_set = m.lane_set.take([m.lane_index[lid] for lid in lane_ids])
    areas_l = area_set.with_vertices(_to_local(area_set.v, origin))
    lanes_l = lane_set.with_vertices(_to_local(lane_set.v, origin))

    P = pick("max_polygons", areas_l.n, f"the scene has {areas_l.n} polygons")
    L = pick("max_lanes", lanes_l.n, f"the scene has {lanes_l.n} polygons")
    v_need = int(max(areas_l.count.max(initial=3), lanes_l.count.max(initial=3)))
    V = pick("max_polygon_vertices", v_need, f"a polygon has {v_need} vertices")
    BA = pick("max_area_edge_blocks", _num_edge_blocks(areas_l),
              f"the scene's polygons need {_num_edge_blocks(areas_l)} edge blocks")
    BL = pick("max_lane_edge_blocks", _num_edge_blocks(lanes_l),
              f"the scene's polygons need {_num_edge_blocks(lanes_l)} edge blocks")
    if P + L >= np.iinfo(np.int16).max:
        raise SceneError(f"max_polygons + max_lanes: {P + L} polygons do not fit the int16 grid map")
    area_polygons, area_vertex_mask, area_valid = _pad_set(areas_l, P, V)
    lane_polygons, lane_vertex_mask, lane_valid = _pad_set(lanes_l, L, V)
    area_edge_blocks, area_block_owner = _edge_blocks_of(areas_l, BA)
    lane_edge_blocks, lane_block_owner = _edge_blocks_of(lanes_l, BL)
    plan = _edge_grid_plan(area_edge_blocks, lane_edge_blocks, area_block_owner, lane_block_owner, P,
                           config.grid_cells)
    n_words = plan["need_local_words"]
    WL = pick("grid_local_words", n_words, f"a grid cell meets {plan.get('max_polys', 0)} polygons")
    cap_need = plan["need_region"] * WL
    CAP = pick("grid_cell_capacity", cap_need, f"a grid cell needs {cap_need} edge slots")
    if CAP % WL:  # a cap that is not a multiple of the words: the largest multiple below it
        CAP = CAP // WL * WL
        if CAP < cap_need:
            raise SceneError(f"grid_cell_capacity: {config.grid_cell_capacity} must be a multiple of "
                             f"grid_local_words ({WL}) and hold {cap_need} edge slots")
        sizes["grid_cell_capacity"] = CAP
    grid = _edge_grid_fill(plan, CAP, WL)
    area_kind = np.full(P, -1, dtype=np.int32)
    area_kind[: len(kinds)] = kinds
    lane_on_route = np.zeros(L, dtype=bool)
    lane_is_connector = np.zeros(L, dtype=bool)
    lane_speed_limit = np.full(L, DEFAULT_SPEED_LIMIT)
    route_lane_set = set(route_lanes)
    for i, lid in enumerate(lane_ids):
        ln = m.lanes[lid]
        lane_on_route[i] = lid in route_lane_set
        lane_is_connector[i] = m.roadblocks[ln["roadblock"]]["is_connector"]
        if ln["speed_limit"] is not None:
            lane_speed_limit[i] = ln["speed_limit"]

    # --- traffic lights: only connectors of the GIVEN route count (README 1.5) ---
    given_route_lanes = set()
    for rb in dict.fromkeys(str(r) for r in d["route_roadblock_ids"]):
        given_route_lanes.update(m.roadblocks[rb]["lanes"])
    lane_red = np.zeros((L, NUM_OBS_STEPS), dtype=bool)
    lane_index = {lid: i for i, lid in enumerate(lane_ids)}
    for j, tl in enumerate(d.get("traffic_lights", []) or []):
        if "lane_connector_id" not in tl or "red" not in tl:
            raise SceneError(f"traffic_lights[{j}]: expected lane_connector_id and red")
        lid = str(tl["lane_connector_id"])
        if lid not in lane_index or lid not in given_route_lanes:
            continue
        if not lane_is_connector[lane_index[lid]]:
            continue
        red = tl["red"]
        if isinstance(red, bool):
            per_step = np.full(NUM_OBS_STEPS, red)
        else:
            red = list(red)
            if len(red) == 0:
                raise SceneError(f"traffic_lights[{j}].red: expected a bool or a list of 9 bools")
            per_step = np.array([bool(red[min(k // 5, len(red) - 1)]) for k in range(NUM_OBS_STEPS)])
        lane_red[lane_index[lid]] = per_step

    # --- centerline (local) ---
    n_cl = len(cl_pts)
    C = pick("max_centerline_points", n_cl, f"the centerline has {n_cl} points")
    cl_local = _to_local(cl_pts, origin)
    cl_h = np.unwrap(cl_head - origin[2])
    centerline = np.zeros((C, 3))
    centerline[:n_cl, :2] = cl_local
    centerline[:n_cl, 2] = cl_h
    centerline[n_cl:] = centerline[n_cl - 1]
    centerline_mask = np.arange(C) < n_cl
    seg = np.hypot(*np.diff(cl_local, axis=0).T)
    progress = np.concatenate([[0.0], np.cumsum(seg)])
    centerline_progress = np.full(C, progress[-1])
    centerline_progress[:n_cl] = progress
    sl = m.lanes[start_lane]["speed_limit"]
    speed_limit = DEFAULT_SPEED_LIMIT if sl is None else sl

    # --- agents ---
    agents = d.get("agents", []) or []
    A = pick("max_agents", len(agents), f"the scene has {len(agents)} agents")
    n_entries = 11 if version == "v1" else 9
    agent_boxes = np.zeros((NUM_OBS_STEPS, A, 5))
    agent_boxes[..., 3:] = 1.0
    agent_velocity = np.zeros((NUM_OBS_STEPS, A, 2))
    agent_valid = np.zeros((NUM_OBS_STEPS, A), dtype=bool)
    agent_type = np.zeros(A, dtype=np.int32)
    agent_is_agent = np.zeros(A, dtype=bool)
    agent_first_velocity = np.zeros((A, 2))
    agent_first_heading = np.zeros(A)
    agent_exists = np.zeros(A, dtype=bool)
    agent_overlap = np.zeros(A, dtype=bool)
    at_start = []  # agents observed at t = 0: their box is tested against the ego's
    tokens = []
    for i, ag in enumerate(agents):
        field = f"agents[{i}]"
        for key in ("type", "length", "width", "states"):
            if key not in ag:
                raise SceneError(f"{field}.{key}: missing")
        if ag["type"] not in ALL_TYPES:
            raise SceneError(f"{field}.type: {ag['type']!r} is not one of {', '.join(ALL_TYPES)}")
        states = ag["states"]
        if not isinstance(states, list) or len(states) == 0:
            raise SceneError(f"{field}.states: expected a non-empty list of [x, y, heading, vx, vy] or null")
        for j, s in enumerate(states):
            if s is not None and (not isinstance(s, (list, tuple)) or len(s) < 5):
                raise SceneError(f"{field}.states[{j}]: expected [x, y, heading, vx, vy] or null")
        tokens.append(str(ag.get("token", i)))
        vals, valid = _interpolate_agent(states, n_entries)
        if not valid.any():
            continue
        is_agent = ag["type"] in AGENT_TYPES
        loc = _to_local(vals[:, :2], origin)
        head = geo.wrap_angle(vals[:, 2] - origin[2])
        vel = _rotate_to_local(vals[:, 3:5], origin) if is_agent else np.zeros((NUM_OBS_STEPS, 2))
        agent_boxes[:, i, 0:2] = loc
        agent_boxes[:, i, 2] = head
        agent_boxes[:, i, 3] = float(ag["length"])
        agent_boxes[:, i, 4] = float(ag["width"])
        agent_velocity[:, i] = vel
        agent_valid[:, i] = valid
        agent_type[i] = ALL_TYPES.index(ag["type"])
        agent_is_agent[i] = is_agent
        first = int(np.argmax(valid))
        agent_first_velocity[i] = vel[first]
        agent_first_heading[i] = head[first]
        agent_exists[i] = True
        if valid[0]:
            at_start.append(i)
    if at_start:
        idx = np.asarray(at_start)
        box = agent_boxes[0, idx]  # [k, 5]
        corners = geo.box_corners(box, xp=np)  # [k, 4, 2]: FL, RL, RR, FR
        boxes = _PolySet(corners.reshape(-1, 2), np.full(len(idx), 4))
        agent_overlap[idx] = _set_touches_polygon(boxes, ego_corners_np(np.zeros(3)))
    if version == "v2":
        agent_valid[:, agent_overlap] = False
        agent_exists &= ~agent_overlap

    # --- ego ---
    ego = _ego_vector(d["ego"], "ego", origin)
    if d.get("ego_history") is not None:
        hist = d["ego_history"]
        if not isinstance(hist, list) or len(hist) != 3:
            raise SceneError("ego_history: expected 3 states at t = -1.5, -1.0, -0.5 s")
        hist = np.stack([_ego_vector(e, f"ego_history[{k}]", origin) for k, e in enumerate(hist)])
    else:
        hist = synthesize_history(ego)
    ego_history = np.concatenate([hist, ego[None]], axis=0)
    ego_history_10hz = _history_10hz(ego_history)
    if d.get("previous_ego") is not None:
        previous_ego = _ego_vector(d["previous_ego"], "previous_ego", origin)
    else:
        previous_ego = hist[-1].copy()

    human = np.zeros((8, 3))
    has_human = d.get("human_trajectory") is not None
    if has_human:
        human = np.asarray(d["human_trajectory"], dtype=np.float64)
        if human.shape != (8, 3):
            raise SceneError(f"human_trajectory: expected 8 poses [x, y, heading], got shape {human.shape}")

    # built on the host; moved to the device in one transfer below
    f32 = lambda a: np.asarray(a, dtype=np.float32)
    b = lambda a: np.asarray(a, dtype=bool)
    scene = ScoringScene(
        area_polygons=f32(area_polygons), area_vertex_mask=b(area_vertex_mask), area_valid=b(area_valid),
        area_kind=np.asarray(area_kind),
        lane_polygons=f32(lane_polygons), lane_vertex_mask=b(lane_vertex_mask), lane_valid=b(lane_valid),
        lane_on_route=b(lane_on_route), lane_is_connector=b(lane_is_connector),
        lane_speed_limit=f32(lane_speed_limit), lane_red=b(lane_red),
        area_edge_blocks=f32(area_edge_blocks), area_block_owner=np.asarray(area_block_owner),
        lane_edge_blocks=f32(lane_edge_blocks), lane_block_owner=np.asarray(lane_block_owner),
        **{k: np.asarray(v) for k, v in grid.items()},
        centerline=f32(centerline), centerline_mask=b(centerline_mask),
        centerline_progress=f32(centerline_progress), speed_limit=f32(speed_limit),
        agent_boxes=f32(agent_boxes), agent_velocity=f32(agent_velocity), agent_valid=b(agent_valid),
        agent_type=np.asarray(agent_type), agent_is_agent=b(agent_is_agent),
        agent_first_velocity=f32(agent_first_velocity), agent_first_heading=f32(agent_first_heading),
        agent_exists=b(agent_exists), agent_overlaps_ego_at_start=b(agent_overlap),
        ego_state=f32(ego), ego_history=f32(ego_history), ego_history_10hz=f32(ego_history_10hz),
        previous_ego=f32(previous_ego), human_trajectory=f32(human), has_human=b(has_human),
        origin=f32(origin),
    )
    scene.validate()
    if not as_numpy:
        scene = jax.device_put(scene)
    if not return_info:
        return scene
    info = dict(
        name=name, version=version, route=route, route_lanes=route_lanes, starting_lane=start_lane,
        centerline_lanes=cl_lanes, lane_ids=lane_ids, agent_tokens=tokens, origin=origin.tolist(),
        candidates=[t.get("name", str(k)) for k, t in enumerate(d.get("trajectories", []) or [])],
        needs=needs, sizes=dict(sizes, grid_cells=int(config.grid_cells)),
    )
    return scene, info


def candidate_arrays(path_or_dict):
    """The scenario's candidates: (names, poses [K, 8, 3], previous_poses [K, 8, 3] or None per
    candidate as a mask [K]) as float32 numpy, ego frame."""
    d = _load(path_or_dict)
    trajs = d.get("trajectories", []) or []
    names, poses, prev, has_prev = [], [], [], []
    for k, t in enumerate(trajs):
        p = np.asarray(t.get("poses"), dtype=np.float64)
        if p.shape != (8, 3):
            raise SceneError(f"trajectories[{k}].poses: expected 8 poses [x, y, heading], got shape {p.shape}")
        names.append(t.get("name", str(k)))
        poses.append(p)
        pp = t.get("previous_poses")
        has_prev.append(pp is not None)
        prev.append(np.asarray(pp, dtype=np.float64) if pp is not None else np.zeros((8, 3)))
    if not poses:
        return names, np.zeros((0, 8, 3), np.float32), np.zeros((0, 8, 3), np.float32), np.zeros(0, bool)
    return (names, np.stack(poses).astype(np.float32), np.stack(prev).astype(np.float32),
            np.array(has_prev, dtype=bool))


def _pad_to(x, axis, new, fill):
    """Pads axis `axis` (negative: from the end) of numpy `x` to `new` with `fill` (a scalar, or
    "first" / "last": copies of the first / last entry along that axis)."""
    extra = new - x.shape[axis]
    if extra < 0:
        raise SceneError(f"pad_scene: cannot shrink an axis of size {x.shape[axis]} to {new}")
    if extra == 0:
        return x
    if isinstance(fill, str):
        src = np.take(x, [0 if fill == "first" else -1], axis=axis)
        pad = np.repeat(src, extra, axis=axis)
    else:
        shape = list(x.shape)
        shape[axis] = extra
        pad = np.full(shape, fill, dtype=x.dtype)
    return np.concatenate([x, pad], axis=axis)


def pad_scene(scene: ScoringScene, sizes: dict) -> ScoringScene:
    """The same scene padded to larger `sizes` (SIZE_FIELDS names; missing ones stay): every
    metric scores it identically. Padding polygons / lanes / agents / centerline points / edge
    blocks are invalid (as `scene_from_json` pads); the edge grid is re-indexed (lane edges and the
    empty-slot sentinel move with the area edge count, lane polygon ids with the area polygon
    count) and its per-word slot regions grow. Works on numpy or jnp scenes (returns the same
    kind), unbatched or batched (leading axes)."""
    cur = scene_sizes(scene)
    unknown = set(sizes) - set(SIZE_FIELDS) - {"grid_cells"}
    if unknown:
        raise SceneError(f"pad_scene: unknown size names {sorted(unknown)}")
    if sizes.get("grid_cells", cur["grid_cells"]) != cur["grid_cells"]:
        raise SceneError(f"pad_scene: grid_cells {cur['grid_cells']} cannot change (it sets the grid layout)")
    new = {k: int(sizes.get(k, cur[k])) for k in SIZE_FIELDS}
    if all(new[k] == cur[k] for k in SIZE_FIELDS):
        return scene
    is_jax = isinstance(scene.area_polygons, jax.Array)
    f = {k: np.asarray(getattr(scene, k)) for k in ARRAY_FIELDS}
    P0, P1 = cur["max_polygons"], new["max_polygons"]
    V1, L1, A1, C1 = new["max_polygon_vertices"], new["max_lanes"], new["max_agents"], new["max_centerline_points"]
    BA0, BA1, BL0, BL1 = cur["max_area_edge_blocks"], new["max_area_edge_blocks"], cur["max_lane_edge_blocks"], new["max_lane_edge_blocks"]
    W0, W1 = cur["grid_local_words"], new["grid_local_words"]
    R0 = cur["grid_cell_capacity"] // W0
    if new["grid_cell_capacity"] % W1 or new["grid_cell_capacity"] // W1 < R0:
        raise SceneError(f"pad_scene: grid_cell_capacity {new['grid_cell_capacity']} must be a multiple of "
                         f"grid_local_words ({W1}) with at least {R0} slots per word")
    R1 = new["grid_cell_capacity"] // W1
    for k, axis, fill in (("area_polygons", -2, "first"), ("area_vertex_mask", -1, False),
                          ("lane_polygons", -2, "first"), ("lane_vertex_mask", -1, False)):
        f[k] = _pad_to(f[k], axis, V1, fill)
    for k, axis, fill in (("area_polygons", -3, 0.0), ("area_vertex_mask", -2, False), ("area_valid", -1, False),
                          ("area_kind", -1, -1)):
        f[k] = _pad_to(f[k], axis, P1, fill)
    for k, axis, fill in (("lane_polygons", -3, 0.0), ("lane_vertex_mask", -2, False), ("lane_valid", -1, False),
                          ("lane_on_route", -1, False), ("lane_is_connector", -1, False),
                          ("lane_speed_limit", -1, DEFAULT_SPEED_LIMIT), ("lane_red", -2, False)):
        f[k] = _pad_to(f[k], axis, L1, fill)
    pad_block = np.array([0.0, 1e9, 0.0, 1e9], np.float32)
    for k, own, n in (("area_edge_blocks", "area_block_owner", BA1), ("lane_edge_blocks", "lane_block_owner", BL1)):
        blocks = f[k]
        extra = n - blocks.shape[-3]
        if extra:
            shape = blocks.shape[:-3] + (extra,) + blocks.shape[-2:]
            f[k] = np.concatenate([blocks, np.broadcast_to(pad_block, shape).astype(blocks.dtype)], axis=-3)
        f[own] = _pad_to(f[own], -1, n, -1)
    # edge grid: edge indices [area edges | lane edges | sentinel], polygon ids [area | lane]
    E_a0, E0 = BA0 * EDGE_BLOCK, (BA0 + BL0) * EDGE_BLOCK
    E_a1, E1 = BA1 * EDGE_BLOCK, (BA1 + BL1) * EDGE_BLOCK
    cells = f["grid_cells"].astype(np.int64)
    cells = np.where(cells >= E0, E1, np.where(cells >= E_a0, cells + (E_a1 - E_a0), cells))
    lead = cells.shape[:-1]
    cells = cells.reshape(lead + (W0, R0))
    bits = f["grid_slot_bit"].reshape(lead + (W0, R0))
    cells = _pad_to(_pad_to(cells, -1, R1, E1), -2, W1, E1)
    bits = _pad_to(_pad_to(bits, -1, R1, 0), -2, W1, 0)
    f["grid_cells"] = cells.reshape(lead + (W1 * R1,)).astype(_grid_index_dtype(E1))
    f["grid_slot_bit"] = bits.reshape(lead + (W1 * R1,))
    gmap = f["grid_map"].astype(np.int64)
    gmap = np.where(gmap >= P0, gmap + (P1 - P0), gmap)
    f["grid_map"] = _pad_to(gmap, -1, 32 * W1, -1).astype(np.int16)
    f["grid_max_count"] = _pad_to(f["grid_max_count"], -1, W1, 0)
    for k, axis, fill in (("centerline", -2, "last"), ("centerline_mask", -1, False),
                          ("centerline_progress", -1, "last")):
        f[k] = _pad_to(f[k], axis, C1, fill)
    box_pad = np.array([0.0, 0.0, 0.0, 1.0, 1.0], f["agent_boxes"].dtype)
    extra = A1 - f["agent_boxes"].shape[-2]
    if extra:
        shape = f["agent_boxes"].shape[:-2] + (extra, 5)
        f["agent_boxes"] = np.concatenate([f["agent_boxes"], np.broadcast_to(box_pad, shape)], axis=-2)
    for k, axis, fill in (("agent_velocity", -2, 0.0), ("agent_valid", -1, False), ("agent_type", -1, 0),
                          ("agent_is_agent", -1, False), ("agent_first_velocity", -2, 0.0),
                          ("agent_first_heading", -1, 0.0), ("agent_exists", -1, False),
                          ("agent_overlaps_ego_at_start", -1, False)):
        f[k] = _pad_to(f[k], axis, A1, fill)
    if is_jax:
        f = {k: jnp.asarray(v) for k, v in f.items()}
    return ScoringScene(**f, pdm_closed=scene.pdm_closed)  # poses do not depend on the padding


def common_sizes(scenes) -> dict:
    """The elementwise largest padding sizes of `scenes` (what :func:`stack_scenes` pads to)."""
    sizes = [scene_sizes(s) for s in scenes]
    out = {k: max(s[k] for s in sizes) for k in SIZE_FIELDS}
    cells = {s["grid_cells"] for s in sizes}
    if len(cells) > 1:
        raise SceneError(f"stack_scenes: scenes built with different grid_cells {sorted(cells)}")
    words = out["grid_local_words"]
    region = max(s["grid_cell_capacity"] // s["grid_local_words"] for s in sizes)
    out["grid_cell_capacity"] = words * region
    return out


def stack_scenes(scenes, sizes: Optional[dict] = None) -> ScoringScene:
    """Stacks scenes along a new leading axis (for vmap), first padding them (:func:`pad_scene`)
    to their common sizes (or to `sizes`, at least as large): scenes of different buckets stack,
    and each scores as it would alone. numpy scenes give a numpy batch, otherwise jnp. The cached
    PDM-Closed references (`pdm_closed`) stack when every scene has the same versions, else none is
    kept."""
    scenes = list(scenes)
    if not scenes:
        raise SceneError("stack_scenes: no scenes")
    target = common_sizes(scenes)
    if sizes:
        for k, v in sizes.items():
            if k in target:
                target[k] = max(target[k], int(v))
        if target["grid_cell_capacity"] % target["grid_local_words"]:
            raise SceneError("stack_scenes: grid_cell_capacity must be a multiple of grid_local_words")
    scenes = align_pdm_closed([pad_scene(s, target) for s in scenes])
    numpy_only = all(isinstance(x, np.ndarray) for s in scenes for x in jax.tree_util.tree_leaves(s))
    xp = np if numpy_only else jnp
    return jax.tree_util.tree_map(lambda *xs: xp.stack(xs), *scenes)
