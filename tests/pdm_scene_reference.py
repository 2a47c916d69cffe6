"""Reference copy of resad_jax/pdm/scene.py as of commit 940e235 (before the vectorized build and the
padded-size buckets), kept for the tests only: tests/test_pdm_scene_build.py compares its outputs with the
package's (route correction, starting lane, centerline, edge blocks, edge grid, whole scenes). Not
imported by the package. Original module docstring follows.

`ScoringScene`: one scene for the jnp PDM scorer, as fixed-size padded arrays.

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
import heapq
import json
import math
from collections import deque
from pathlib import Path
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

from resad_jax.config import ScoringConfig

# --------------------------------------------------------------------------
# Constants (nuPlan / NAVSIM)
# --------------------------------------------------------------------------

STATE_DIM = 11
NUM_OBS_STEPS = 51  # 10 Hz, t = 0..5 s (v1 observation); v2 uses the first 41
NUM_HISTORY_10HZ = 16  # t = -1.5 ... 0.0 s
AGENT_TYPES = ("vehicle", "pedestrian", "bicycle")  # nuPlan AGENT_TYPES (ego excluded)
STATIC_TYPES = ("traffic_cone", "barrier", "czone_sign", "generic_object")
ALL_TYPES = AGENT_TYPES + STATIC_TYPES
AREA_ROADBLOCK, AREA_INTERSECTION, AREA_CARPARK = 0, 1, 2
DEFAULT_SPEED_LIMIT = 15.0  # [m/s] PDM-Closed fallback
EDGE_BLOCK = 8  # polygon edges are also stored in blocks of this many (fast point-in-polygon)
MAP_RADIUS = 100.0  # [m] drivable-area map: objects touching the 200 m square around the ego centre

# nuPlan Chrysler Pacifica
EGO_WIDTH = 2.297
EGO_FRONT_LENGTH = 4.049
EGO_REAR_LENGTH = 1.127
EGO_LENGTH = EGO_FRONT_LENGTH + EGO_REAR_LENGTH
EGO_WHEEL_BASE = 3.089
EGO_REAR_AXLE_TO_CENTER = 1.461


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


# --------------------------------------------------------------------------
# Host-side geometry (float64 numpy)
# --------------------------------------------------------------------------


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _point_in_polygon(pt, poly) -> bool:
    """Even-odd test for one point (boundary: either side)."""
    x, y = pt
    xs, ys = poly[:, 0], poly[:, 1]
    xs2, ys2 = np.roll(xs, -1), np.roll(ys, -1)
    crosses = (ys > y) != (ys2 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = xs + (y - ys) * (xs2 - xs) / np.where(ys2 - ys == 0, 1.0, ys2 - ys)
    return bool(np.sum(crosses & (x < x_at)) % 2 == 1)


def _point_segment_distance(p, a, b):
    ab = b - a
    denom = float(ab @ ab)
    t = 0.0 if denom == 0 else float(np.clip((p - a) @ ab / denom, 0.0, 1.0))
    return float(np.hypot(*(a + t * ab - p)))


def _point_polygon_distance(pt, poly) -> float:
    """0 inside or on the boundary, else the distance to the boundary (shapely `distance`)."""
    pt = np.asarray(pt, dtype=np.float64)
    if _point_in_polygon(pt, poly):
        return 0.0
    nxt = np.roll(poly, -1, axis=0)
    return min(_point_segment_distance(pt, a, b) for a, b in zip(poly, nxt))


def _point_touches_polygon(pt, poly, eps=1e-9) -> bool:
    """shapely `intersects` of a point with a polygon: inside or on the boundary."""
    return _point_polygon_distance(pt, poly) <= eps


def _segments_cross(p1, p2, q1, q2) -> bool:
    def orient(a, b, c):
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])

    d1, d2, d3, d4 = orient(q1, q2, p1), orient(q1, q2, p2), orient(p1, p2, q1), orient(p1, p2, q2)
    if ((d1 > 0) != (d2 > 0)) and ((d3 > 0) != (d4 > 0)) and d1 * d2 <= 0 and d3 * d4 <= 0:
        return True
    return False


def _polygon_polygon_distance(a, b) -> float:
    """shapely `distance` between two simple polygons (0 when they touch / overlap)."""
    if _point_in_polygon(a[0], b) or _point_in_polygon(b[0], a):
        return 0.0
    an, bn = np.roll(a, -1, axis=0), np.roll(b, -1, axis=0)
    best = np.inf
    for p1, p2 in zip(a, an):
        for q1, q2 in zip(b, bn):
            if _segments_cross(p1, p2, q1, q2):
                return 0.0
            best = min(best, _point_segment_distance(p1, q1, q2), _point_segment_distance(q1, p1, p2))
    return float(best)


def _polygons_touch(a, b) -> bool:
    return _polygon_polygon_distance(a, b) <= 1e-9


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

    def inside(poly):
        x, y = pts[:, 0:1], pts[:, 1:2]
        x1, y1 = poly[None, :, 0], poly[None, :, 1]
        x2, y2 = np.roll(poly[:, 0], -1)[None], np.roll(poly[:, 1], -1)[None]
        crosses = (y1 > y) != (y2 > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            xa = x1 + (y - y1) * (x2 - x1) / np.where(y2 - y1 == 0, 1.0, y2 - y1)
        return (np.sum(crosses & (x < xa), -1) % 2) == 1

    return float(np.sum(inside(a) & inside(b)) * resolution**2)


def _path_headings(points):
    """nuPlan discrete-path headings: direction to the next point; the last repeats."""
    d = np.diff(points, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([h, h[-1:]])


def _path_length(points) -> float:
    return float(np.sum(np.hypot(*np.diff(points, axis=0).T)))


def _to_local(points, origin):
    """Global [..., 2] -> ego frame of origin (x, y, heading)."""
    c, s = math.cos(origin[2]), math.sin(origin[2])
    d = np.asarray(points, dtype=np.float64)[..., :2] - origin[:2]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def _rotate_to_local(vectors, origin):
    c, s = math.cos(origin[2]), math.sin(origin[2])
    v = np.asarray(vectors, dtype=np.float64)
    return np.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], axis=-1)


def ego_corners_np(pose):
    """Pacifica footprint corners (FL, RL, RR, FR) of a rear-axle pose [3] (float64 numpy)."""
    x, y, h = pose
    c, s = math.cos(h), math.sin(h)
    cx, cy = x + EGO_REAR_AXLE_TO_CENTER * c, y + EGO_REAR_AXLE_TO_CENTER * s
    hl, hw = EGO_LENGTH / 2, EGO_WIDTH / 2
    out = []
    for lon, lat in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw)):
        out.append((cx + lon * c - lat * s, cy + lon * s + lat * c))
    return np.array(out)


# --------------------------------------------------------------------------
# The map graph
# --------------------------------------------------------------------------


class _Map:
    """The scenario map read the way NAVSIM reads a nuPlan map (host side)."""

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
                centerline=cl, headings=_path_headings(cl), length=_path_length(cl),
                successors=[str(s) for s in ln.get("successors", []) or []],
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


def _poly(value, field) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[0] < 3 or arr.shape[1] < 2:
        raise SceneError(f"{field}: expected a list of at least 3 [x, y] points")
    arr = arr[:, :2]
    if np.allclose(arr[0], arr[-1]) and len(arr) > 3:
        arr = arr[:-1]  # closed ring -> open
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
    """NAVSIM get_current_roadblock_candidates (radius 1 m square query around the rear axle)."""
    x, y, h = pose
    square = np.array([[x - 1, y - 1], [x + 1, y - 1], [x + 1, y + 1], [x - 1, y + 1]])
    ordered = [k for k, v in m.roadblocks.items() if not v["is_connector"]] + [
        k for k, v in m.roadblocks.items() if v["is_connector"]
    ]
    cands = [k for k in ordered if _polygons_touch(m.roadblocks[k]["polygon"], square)]
    if not cands:
        for want_conn in (False, True):
            best, best_d = None, np.inf
            for k in ordered:
                if m.roadblocks[k]["is_connector"] != want_conn:
                    continue
                d = _point_polygon_distance((x, y), m.roadblocks[k]["polygon"])
                if d < best_d:
                    best, best_d = k, d
            if best is not None:
                cands.append(best)
    on_route, on_route_err, other, other_err = [], [], [], []
    rb_disp = []
    for k in cands:
        lane_disp = np.inf
        for lid in m.roadblocks[k]["lanes"]:
            ln = m.lanes[lid]
            dists = np.hypot(ln["centerline"][:, 0] - x, ln["centerline"][:, 1] - y)
            i = int(np.argmin(dists))
            herr = abs(float(_wrap(ln["headings"][i] - h)))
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
    """NAVSIM AbstractPDMPlanner._get_starting_lane."""
    x, y, h = pose
    cands, herrs = [], []
    for lid in m.lanes:  # drivable-map order is irrelevant: ties broken by argmin below
        if lid not in route_lanes:
            continue
        ln = m.lanes[lid]
        if not _point_touches_polygon((x, y), ln["polygon"]):
            continue
        d = np.hypot(ln["centerline"][:, 0] - x, ln["centerline"][:, 1] - y)
        cands.append(lid)
        herrs.append(abs(float(_wrap(ln["headings"][int(np.argmin(d))] - h))))
    if cands:
        return cands[int(np.argmin(herrs))]
    centre = (x + EGO_REAR_AXLE_TO_CENTER * math.cos(h), y + EGO_REAR_AXLE_TO_CENTER * math.sin(h))
    footprint = ego_corners_np(pose)
    best, best_d = None, np.inf
    for lid in route_lanes:
        poly = m.lanes[lid]["polygon"]
        if _point_in_polygon(centre, poly):
            return lid
        d = _polygon_polygon_distance(poly, footprint)
        if d < best_d:
            best, best_d = lid, d
    if best is None:
        raise SceneError("route_roadblock_ids: the corrected route has no lanes")
    return best


def _dijkstra_centerline(m: _Map, start_lane: str, route: list[str], route_lanes: list[str], depth=30):
    """NAVSIM Dijkstra on the lane graph (edge cost = baseline length) to the last roadblock of
    the route window; returns the list of lane ids."""
    rb = m.lanes[start_lane]["roadblock"]
    start_idx = route.index(rb) if rb in route else 0
    target = route[start_idx:start_idx + depth][-1]
    allowed = set(route_lanes)
    queue, frontier, dist, dep = [start_lane], [start_lane], [1.0], [1]
    parent = {start_lane: None}
    expanded, expanded_dist, expanded_depth = [], [], []
    end, found = start_lane, False
    while queue:
        d, idx = min((v, i) for i, v in enumerate(dist))
        cur, cur_depth = queue[idx], dep[idx]
        del dist[idx], queue[idx], frontier[idx], dep[idx]
        if m.lanes[cur]["roadblock"] == target:
            end, found = cur, True
            break
        expanded.append(cur)
        expanded_dist.append(d)
        expanded_depth.append(cur_depth)
        for nxt in m.lanes[cur]["successors"]:
            if nxt not in allowed:
                continue
            alt = d + m.lanes[nxt]["length"]
            if nxt not in expanded and nxt not in frontier:
                parent[nxt] = cur
                queue.append(nxt)
                frontier.append(nxt)
                dist.append(alt)
                dep.append(cur_depth + 1)
                end = nxt
            elif nxt in frontier:
                j = frontier.index(nxt)
                if alt < dist[j]:
                    parent[nxt] = cur
                    dist[j] = alt
                    dep[j] = cur_depth + 1
    if not found:
        max_depth = max(expanded_depth)
        idxs = [i for i, v in enumerate(expanded_depth) if v == max_depth]
        _, k = min((expanded_dist[i], j) for j, i in enumerate(idxs))
        end = expanded[idxs[k]]
    path = [end]
    while parent[path[-1]] is not None:
        path.append(parent[path[-1]])
    return path[::-1]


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
    out[:, 2] = _wrap(out[:, 2])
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
        s[2] = float(_wrap(h - origin[2]))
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
    out[:, 2] = _wrap(out[:, 2])
    return out


# --------------------------------------------------------------------------
# scene_from_json
# --------------------------------------------------------------------------


def _pad_polys(polys, max_n, max_v, field_n, field_v):
    n = len(polys)
    if n > max_n:
        raise SceneError(f"{field_n}: the scene has {n} polygons; raise scoring.{field_n} to at least {n}")
    arr = np.zeros((max_n, max_v, 2))
    mask = np.zeros((max_n, max_v), dtype=bool)
    for i, p in enumerate(polys):
        if len(p) > max_v:
            raise SceneError(
                f"{field_v}: a polygon has {len(p)} vertices; raise scoring.{field_v} to at least {len(p)}"
            )
        arr[i, : len(p)] = p
        arr[i, len(p):] = p[0]
        mask[i, : len(p)] = True
    valid = np.arange(max_n) < n
    return arr, mask, valid


def _edge_blocks(polys, max_blocks, field):
    """Polygon edges in blocks of EDGE_BLOCK: ([B, EDGE_BLOCK, 4], owner [B])."""
    blocks, owner = [], []
    for i, p in enumerate(polys):
        nxt = np.roll(p, -1, axis=0)
        edges = np.concatenate([p, nxt], axis=1)  # [n, 4]
        n_blocks = -(-len(edges) // EDGE_BLOCK)
        pad = np.tile([0.0, 1e9, 0.0, 1e9], (n_blocks * EDGE_BLOCK - len(edges), 1))
        edges = np.concatenate([edges, pad], axis=0).reshape(n_blocks, EDGE_BLOCK, 4)
        blocks.extend(edges)
        owner.extend([i] * n_blocks)
    if len(blocks) > max_blocks:
        raise SceneError(
            f"{field}: the scene's polygons need {len(blocks)} edge blocks; raise scoring.{field} to at least {len(blocks)}"
        )
    out = np.tile(np.array([0.0, 1e9, 0.0, 1e9]), (max_blocks, EDGE_BLOCK, 1))
    own = np.full(max_blocks, -1, dtype=np.int32)
    if blocks:
        out[: len(blocks)] = np.stack(blocks)
        own[: len(blocks)] = owner
    return out, own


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
      dict of numpy arrays: grid_cells [NC, CAP] int16 (edge index; E = BA*8 + BL*8 marks unused
      slots), grid_slot_bit [NC, CAP] int8 (local bit of the slot's polygon within its word),
      grid_map [NC, 32 * W_l] int16 (global polygon id of each local index, -1 unused),
      grid_lo [2] float32, grid_cell_size [2] float32, grid_shape [2] int32, grid_max_count [W_l]
      int32 (largest slot count of each local word over the cells).
    Raises:
      SceneError (`grid_cell_capacity` / `grid_local_words`) when a cell does not fit.
    """
    blk = np.asarray(area_edge_blocks).shape[-2]
    e32 = np.concatenate([np.asarray(area_edge_blocks, np.float32).reshape(-1, 4),
                          np.asarray(lane_edge_blocks, np.float32).reshape(-1, 4)])
    return _edge_grid(e32, np.repeat(np.asarray(area_block_owner), blk), np.repeat(np.asarray(lane_block_owner), blk),
                      num_cells, capacity, local_words, num_area_polygons=num_area_polygons)


def _edge_grid(e32, oa, ol, num_cells, capacity, local_words, num_area_polygons):
    E = len(e32)
    if E >= np.iinfo(np.int16).max:
        raise SceneError(f"max_area_edge_blocks + max_lane_edge_blocks: {E} edges do not fit the int16 grid index")
    P = num_area_polygons
    owner = np.concatenate([oa, np.where(ol >= 0, ol + P, -1)])
    e = e32.astype(np.float64)
    # padding edges (y = 1e9) and horizontal edges never cross a horizontal ray
    real = np.nonzero((e[:, 1] < 1e8) & (e[:, 3] < 1e8) & (e32[:, 1] != e32[:, 3]) & (owner >= 0))[0]
    nl = 32 * local_words
    region = capacity // local_words
    if region * local_words != capacity:
        raise SceneError(f"grid_cell_capacity: {capacity} must be a multiple of grid_local_words ({local_words})")
    table = np.full((num_cells, capacity), E, dtype=np.int16)
    slot_bit = np.zeros((num_cells, capacity), dtype=np.int8)
    gmap = np.full((num_cells, nl), -1, dtype=np.int16)
    if len(real) == 0:
        return dict(grid_cells=table, grid_slot_bit=slot_bit, grid_map=gmap, grid_lo=np.zeros(2, np.float32),
                    grid_cell_size=np.ones(2, np.float32), grid_shape=np.array([1, num_cells], np.int32),
                    grid_max_count=np.zeros(local_words, np.int32))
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
        x0 = lo32[0] + np.arange(nx) * size[0]
        y0 = lo32[1] + np.arange(ny) * size[1]
        ry = (ymax[None] >= y0[:, None] - GRID_MARGIN) & (ymin[None] <= y0[:, None] + size[1] + GRID_MARGIN)  # [ny, E]
        rx = xmax[None] >= x0[:, None] - GRID_MARGIN  # [nx, E]
        cnt = ry.astype(np.int32) @ rx.T.astype(np.int32)  # [ny, nx]
        if best is None or cnt.max() < best[0]:
            best = (int(cnt.max()), nx, ny, size32, ry, rx)
        nx *= 2
    _, nx, ny, size32, ry, rx = best
    max_count = np.zeros(local_words, np.int32)
    for iy in range(ny):
        for ix in range(nx):
            c = iy * nx + ix
            ids = real[ry[iy] & rx[ix]]
            polys = np.unique(owner[ids])
            if len(polys) > nl:
                raise SceneError(f"grid_local_words: a grid cell meets {len(polys)} polygons; raise "
                                 f"scoring.grid_local_words to at least {-(-len(polys) // 32)}")
            gmap[c, : len(polys)] = polys
            local = np.searchsorted(polys, owner[ids])
            for j in range(local_words):
                sel = ids[local // 32 == j]
                if len(sel) > region:
                    raise SceneError(f"grid_cell_capacity: a grid cell needs {len(sel) * local_words} edge slots; "
                                     f"raise scoring.grid_cell_capacity to at least {len(sel) * local_words} "
                                     f"(or scoring.grid_cells)")
                table[c, j * region: j * region + len(sel)] = sel
                slot_bit[c, j * region: j * region + len(sel)] = local[local // 32 == j] % 32
                max_count[j] = max(max_count[j], len(sel))
    return dict(grid_cells=table, grid_slot_bit=slot_bit, grid_map=gmap, grid_lo=lo32, grid_cell_size=size32,
                grid_shape=np.array([nx, ny], np.int32), grid_max_count=max_count)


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
                    return_info: bool = False):
    """Builds a `ScoringScene` from a scenario (file path or dict in the fixture schema).

    Args:
      path_or_dict: the scenario JSON (README sec. 1 of the pdm_reference fixtures).
      config: padding sizes (`max_polygons`, `max_lanes`, `max_polygon_vertices`,
        `max_agents`, `max_centerline_points`); default `ScoringConfig()`.
      version: "v1" (agents read from 11 2 Hz entries, t <= 5 s) or "v2" (9 entries, t <= 4 s,
        agents overlapping the ego at t = 0 removed); default `config.version`.
      return_info: also return a dict of host-side details (ids of the corrected route, the
        centerline lanes, the starting lane, agent tokens and candidate names / poses).
    Returns:
      `ScoringScene` (jnp arrays), or `(scene, info)`.
    Raises:
      SceneError naming the field when the input is malformed or a padding size is too small.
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
    cl_head = np.concatenate([m.lanes[l]["headings"] for l in cl_lanes], axis=0)

    # --- drivable-area map: objects touching the 200 m square around the ego box centre ---
    cx = pose_g[0] + EGO_REAR_AXLE_TO_CENTER * math.cos(pose_g[2])
    cy = pose_g[1] + EGO_REAR_AXLE_TO_CENTER * math.sin(pose_g[2])
    square = np.array([[cx - MAP_RADIUS, cy - MAP_RADIUS], [cx + MAP_RADIUS, cy - MAP_RADIUS],
                       [cx + MAP_RADIUS, cy + MAP_RADIUS], [cx - MAP_RADIUS, cy + MAP_RADIUS]])

    def near(poly):
        lo, hi = poly.min(0), poly.max(0)
        if np.any(hi < square[0]) or np.any(lo > square[2]):
            return False
        return _polygons_touch(poly, square)

    areas, kinds = [], []
    lanes, lane_ids = [], []
    for rid, rb in m.roadblocks.items():
        if not near(rb["polygon"]):
            continue
        if not rb["is_connector"]:
            areas.append(rb["polygon"])
            kinds.append(AREA_ROADBLOCK)
        for lid in rb["lanes"]:
            lanes.append(m.lanes[lid]["polygon"])
            lane_ids.append(lid)
    for _, poly in m.intersections:
        if near(poly):
            areas.append(poly)
            kinds.append(AREA_INTERSECTION)
    for _, poly in m.carparks:
        if near(poly):
            areas.append(poly)
            kinds.append(AREA_CARPARK)

    P, L, V = config.max_polygons, config.max_lanes, config.max_polygon_vertices
    areas_l = [_to_local(p, origin) for p in areas]
    lanes_l = [_to_local(p, origin) for p in lanes]
    area_polygons, area_vertex_mask, area_valid = _pad_polys(areas_l, P, V, "max_polygons", "max_polygon_vertices")
    lane_polygons, lane_vertex_mask, lane_valid = _pad_polys(lanes_l, L, V, "max_lanes", "max_polygon_vertices")
    area_edge_blocks, area_block_owner = _edge_blocks(areas_l, config.max_area_edge_blocks, "max_area_edge_blocks")
    lane_edge_blocks, lane_block_owner = _edge_blocks(lanes_l, config.max_lane_edge_blocks, "max_lane_edge_blocks")
    grid = edge_grid(area_edge_blocks, lane_edge_blocks, area_block_owner, lane_block_owner, P, config.grid_cells,
                     config.grid_cell_capacity, config.grid_local_words)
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
    C = config.max_centerline_points
    n_cl = len(cl_pts)
    if n_cl > C:
        raise SceneError(
            f"max_centerline_points: the centerline has {n_cl} points; raise scoring.max_centerline_points to at least {n_cl}"
        )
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
    A = config.max_agents
    if len(agents) > A:
        raise SceneError(f"max_agents: the scene has {len(agents)} agents; raise scoring.max_agents to at least {len(agents)}")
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
    ego_fp0 = ego_corners_np(np.zeros(3))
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
        head = _wrap(vals[:, 2] - origin[2])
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
            box = np.array([*loc[0], head[0], float(ag["length"]), float(ag["width"])])
            c, s = math.cos(box[2]), math.sin(box[2])
            corners = np.array([[box[0] + a * c - b * s, box[1] + a * s + b * c]
                                for a, b in ((box[3] / 2, box[4] / 2), (-box[3] / 2, box[4] / 2),
                                             (-box[3] / 2, -box[4] / 2), (box[3] / 2, -box[4] / 2))])
            agent_overlap[i] = _polygons_touch(corners, ego_fp0)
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

    f32 = lambda a: jnp.asarray(np.asarray(a, dtype=np.float32))
    b = lambda a: jnp.asarray(np.asarray(a, dtype=bool))
    scene = ScoringScene(
        area_polygons=f32(area_polygons), area_vertex_mask=b(area_vertex_mask), area_valid=b(area_valid),
        area_kind=jnp.asarray(area_kind),
        lane_polygons=f32(lane_polygons), lane_vertex_mask=b(lane_vertex_mask), lane_valid=b(lane_valid),
        lane_on_route=b(lane_on_route), lane_is_connector=b(lane_is_connector),
        lane_speed_limit=f32(lane_speed_limit), lane_red=b(lane_red),
        area_edge_blocks=f32(area_edge_blocks), area_block_owner=jnp.asarray(area_block_owner),
        lane_edge_blocks=f32(lane_edge_blocks), lane_block_owner=jnp.asarray(lane_block_owner),
        **{k: jnp.asarray(v) for k, v in grid.items()},
        centerline=f32(centerline), centerline_mask=b(centerline_mask),
        centerline_progress=f32(centerline_progress), speed_limit=f32(speed_limit),
        agent_boxes=f32(agent_boxes), agent_velocity=f32(agent_velocity), agent_valid=b(agent_valid),
        agent_type=jnp.asarray(agent_type), agent_is_agent=b(agent_is_agent),
        agent_first_velocity=f32(agent_first_velocity), agent_first_heading=f32(agent_first_heading),
        agent_exists=b(agent_exists), agent_overlaps_ego_at_start=b(agent_overlap),
        ego_state=f32(ego), ego_history=f32(ego_history), ego_history_10hz=f32(ego_history_10hz),
        previous_ego=f32(previous_ego), human_trajectory=f32(human), has_human=b(has_human),
        origin=f32(origin),
    )
    scene.validate()
    if not return_info:
        return scene
    info = dict(
        name=name, version=version, route=route, route_lanes=route_lanes, starting_lane=start_lane,
        centerline_lanes=cl_lanes, lane_ids=lane_ids, agent_tokens=tokens, origin=origin.tolist(),
        candidates=[t.get("name", str(k)) for k, t in enumerate(d.get("trajectories", []) or [])],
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


def stack_scenes(scenes) -> ScoringScene:
    """Stacks scenes built with the same config along a new leading axis (for vmap)."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *scenes)
