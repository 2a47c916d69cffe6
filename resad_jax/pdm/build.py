"""Scenario dict -> `ScoringScene`: the host-side scene build of the jnp PDM scorer (numpy, float64).

`scene_from_json` reads the scenario schema of `shared/fixtures/pdm_reference/README.md` sec. 1 and
runs NAVSIM's own preprocessing, one function per stage, in this order:

1. `_Map`: the map read the way NAVSIM reads a nuPlan map (roadblocks, lanes, their graph).
2. `_plan_route`: route correction (`correct_route`: roadblock BFS, gap filling, loop cutting), the
   starting lane and the Dijkstra centerline lanes (`lane_graph.lane_dijkstra`).
3. `_drivable_map`: the area polygons (ROADBLOCK, INTERSECTION, CARPARK) and the lanes / lane
   connectors touching the 200 m square around the ego, in the ego frame at t = 0.
4. `_polygon_fields`, `_grid_fields`, `_lane_fields`, `_red_lights`: their padded arrays, edge
   blocks, the edge grid (`resad_jax.pdm.edge_grid.edge_grid`), lane attributes and red lights.
5. `_centerline_fields`: the centerline polyline, its progress and the speed limit.
6. `_agent_fields`: log-replay agents, 2 Hz -> 10 Hz with NAVSIM v1.1 / v2.2 presence rules.
7. `_ego_fields`, `_human_fields`: the ego state and history, the human trajectory.
8. `_assemble`: float32 / bool arrays -> a validated `ScoringScene`.

Every padding size is measured while building (`_Sizes`: the need, its bucket from `bucket_size`,
the config's cap). The polygon predicates are `resad_jax.geometry`'s polygon sets (vectorized over
all polygons of a layer).
"""

from __future__ import annotations

import json
import math
from collections import deque
from pathlib import Path
from typing import NamedTuple, Optional

import jax
import numpy as np

from resad_jax import geometry as geo
from resad_jax.pdm.config import ScoringConfig
from resad_jax.pdm.constants import (
    AGENT_TYPES,
    ALL_TYPES,
    AREA_CARPARK,
    AREA_INTERSECTION,
    AREA_ROADBLOCK,
    DEFAULT_SPEED_LIMIT,
    EDGE_BLOCK,
    EGO_LENGTH,
    EGO_REAR_AXLE_TO_CENTER,
    EGO_WIDTH,
    MAP_RADIUS,
    NUM_OBS_STEPS,
    STATE_DIM,
)
from resad_jax.pdm.edge_grid import GRID_MARGIN, GRID_PAD, edge_grid, grid_fill, grid_plan  # noqa: F401
from resad_jax.pdm.lane_graph import lane_dijkstra
from resad_jax.pdm.scene import SIZE_FIELDS, SceneError, ScoringScene, grid_index_dtype


# --------------------------------------------------------------------------
# Padding sizes (measured per scene, picked from buckets, capped by the config)
# --------------------------------------------------------------------------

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


class _Sizes:
    """The padding sizes one build chooses. `pick(field, need)` records the measured `need` in
    `needs` and its bucket (:func:`bucket_size` of max(need, `min_sizes[field]`), capped by the
    config's field) in `sizes`, and returns the bucket."""

    def __init__(self, config: ScoringConfig, min_sizes: Optional[dict]):
        min_sizes = dict(min_sizes or {})
        unknown = set(min_sizes) - set(SIZE_FIELDS)
        if unknown:
            raise SceneError(f"min_sizes: unknown size names {sorted(unknown)} (expected some of {', '.join(SIZE_FIELDS)})")
        self.config, self.min_sizes = config, min_sizes
        self.needs, self.sizes = {}, {}

    def pick(self, field: str, need: int, message: Optional[str] = None) -> int:
        """The padding size of `field` for a measured `need`; `message` describes the need (SceneError)."""
        lower = self.min_sizes.get(field, 0)
        self.needs[field] = int(need)
        self.sizes[field] = bucket_size(max(int(need), int(lower)), field, getattr(self.config, field),
                                        message=message if need >= lower else None)
        return self.sizes[field]


# --------------------------------------------------------------------------
# Frames and the ego footprint (float64)
# --------------------------------------------------------------------------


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

    Besides the id-keyed dicts, the polygons of each layer are held as one `geo.PolygonSet` (in dict /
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
        self.rb_set = geo.PolygonSet.of(rb["polygon"] for rb in self.roadblocks.values())
        self.lane_ids = list(self.lanes)
        self.lane_index = {lid: i for i, lid in enumerate(self.lane_ids)}
        self.lane_set = geo.PolygonSet.of(ln["polygon"] for ln in self.lanes.values())
        self.isec_set = geo.PolygonSet.of(p for _, p in self.intersections)
        self.carpark_set = geo.PolygonSet.of(p for _, p in self.carparks)
        self._headings, self._lengths = {}, {}

    def heading(self, lid: str) -> np.ndarray:
        """The lane's discrete-path headings `[n]` (nuPlan: direction to the next point)."""
        h = self._headings.get(lid)
        if h is None:
            h = self._headings[lid] = geo.polyline_headings(self.lanes[lid]["centerline"])
        return h

    def length(self, lid: str) -> float:
        """The lane's baseline-path length [m]."""
        n = self._lengths.get(lid)
        if n is None:
            n = self._lengths[lid] = geo.polyline_length(self.lanes[lid]["centerline"])
        return n


def _poly(value, field) -> np.ndarray:
    """A scenario polygon (a list of [x, y, ...] points) as an open ring `[n, 2]` float64 (a closed
    ring's repeated last point dropped); SceneError naming `field` when it has < 3 points."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[0] < 3 or arr.shape[1] < 2:
        raise SceneError(f"{field}: expected a list of at least 3 [x, y] points")
    arr = arr[:, :2]
    # closed ring -> open (np.allclose(first, last) with its default tolerances, on two scalars)
    (x0, y0), (x1, y1) = arr[0].tolist(), arr[-1].tolist()
    if len(arr) > 3 and abs(x0 - x1) <= 1e-8 + 1e-5 * abs(x1) and abs(y0 - y1) <= 1e-8 + 1e-5 * abs(y1):
        arr = arr[:-1]
    return arr


# --------------------------------------------------------------------------
# Route: correction, starting lane, centerline lanes (global frame)
# --------------------------------------------------------------------------


def _bfs_roadblocks(m: _Map, start: str, targets, max_depth: int, forward: bool):
    """NAVSIM's BreadthFirstSearchRoadBlock (level by level, parents keyed by id and depth) from
    roadblock `start` along successors (`forward`) or predecessors, to one of `targets` (an id or
    ids) within `max_depth` levels.

    Returns:
      (roadblock ids in driving order: start ... target (forward) or target ... start (backward);
      without a target, the path to the last roadblock queued), whether a target was reached.
    """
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
    """NAVSIM get_current_roadblock_candidates (radius 1 m square query around the rear axle of
    `pose [3]`, global; `route_ids` the set of route roadblock ids).

    The square query tests every roadblock at once (`geometry.polygon_set_touches`); candidates are
    listed roadblocks first, then connectors, each in map order.

    Returns:
      (the starting roadblock id, the candidate ids it was chosen from).
    """
    x, y, h = pose
    square = np.array([[x - 1, y - 1], [x + 1, y - 1], [x + 1, y + 1], [x - 1, y + 1]])
    order = np.concatenate([np.nonzero(~m.rb_is_connector)[0], np.nonzero(m.rb_is_connector)[0]])
    touch = geo.polygon_set_touches(m.rb_set, square)
    cands = [m.rb_ids[i] for i in order if touch[i]]
    if not cands:
        dist = geo.point_polygon_set_distance((x, y), m.rb_set)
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
    """NAVSIM route_roadblock_correction (fixes 1-3) of the scenario's `route_ids` for the ego's
    rear-axle pose `pose [3]` (global): the off-route start repaired by BFS, gaps filled, loops cut.

    Returns:
      the corrected roadblock ids, deduplicated, in driving order.
    """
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
        if any(geo.polygon_intersection_area(p, rb["polygon"]) > 1.0 for p in seen):
            loop_idx = idx
            break
        seen.append(rb["polygon"])
    if loop_idx:
        route = route[:loop_idx]
    return list(dict.fromkeys(route))


def _starting_lane(m: _Map, pose, route_lanes: list[str]) -> str:
    """NAVSIM AbstractPDMPlanner._get_starting_lane for the rear-axle pose `pose [3]` (global):
    the id of the on-route lane under the rear axle with the smallest heading error, else the route
    lane containing the ego centre, else the nearest to the ego box (all lanes tested at once)."""
    x, y, h = pose
    route_set = set(route_lanes)
    on_route = np.array([lid in route_set for lid in m.lane_ids], dtype=bool)
    touch = on_route & (geo.point_polygon_set_distance((x, y), m.lane_set) <= geo.TOUCH_EPS)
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
    inside = np.nonzero(geo.point_in_polygon_set(centre, lanes))[0]
    if len(inside):
        return route_lanes[int(inside[0])]
    d = geo.polygon_set_distance(lanes, ego_corners_np(pose))
    return route_lanes[int(np.argmin(d))]


def _dijkstra_centerline(m: _Map, start_lane: str, route: list[str], route_lanes: list[str], depth=30):
    """NAVSIM Dijkstra on the lane graph (edge cost = baseline length) from `start_lane` over the
    route's lanes to the last roadblock of the `depth`-roadblock route window; returns the chain of
    lane ids."""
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
    """An ego dict (x, y, heading, optional vx, vy, ax, ay) -> state vector `[11]` (StateIndex layout,
    float64; the rest 0), its pose moved to the frame of `origin [3]` when given; SceneError naming
    `field`."""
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
# Polygons as padded arrays and edge blocks
# --------------------------------------------------------------------------


def _pad_set(ps: geo.PolygonSet, max_n, max_v):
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


def _num_edge_blocks(ps: geo.PolygonSet) -> int:
    """The edge blocks the polygons of `ps` fill (ceil(n_i / EDGE_BLOCK) each)."""
    return int(np.sum(-(-ps.count // EDGE_BLOCK)))


def _edge_blocks_of(ps: geo.PolygonSet, max_blocks):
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


# --------------------------------------------------------------------------
# scene_from_json, stage by stage
# --------------------------------------------------------------------------


def _load(path_or_dict) -> dict:
    """The scenario dict: `path_or_dict` itself, or the JSON file it names (SceneError if unreadable)."""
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


def _check_scenario(d: dict) -> str:
    """The scenario's name; SceneError if a key every scene needs (map, route, ego) is missing."""
    name = d.get("name", "<scenario>")
    for key in ("map", "route_roadblock_ids", "ego"):
        if key not in d:
            raise SceneError(f"{name}: missing key {key!r}")
    return name


class _Route(NamedTuple):
    """Where the ego drives (global frame): lane and roadblock ids."""

    roadblocks: list  # the corrected route's roadblock ids
    lanes: list  # their lanes / lane connectors, in route order
    start_lane: str  # the lane the ego starts on
    centerline_lanes: list  # the Dijkstra chain from the start lane (PDM-Closed's centerline)


def _plan_route(m: _Map, pose, route_ids) -> _Route:
    """NAVSIM's route preprocessing for a rear-axle pose `[3]` (global, float64) and the scenario's
    `route_roadblock_ids`: corrected route, its lanes, the starting lane, the centerline lanes."""
    route = correct_route(m, pose, route_ids)
    route_lanes = [lid for rb in route for lid in m.roadblocks[rb]["lanes"]]
    start_lane = _starting_lane(m, pose, route_lanes)
    return _Route(route, route_lanes, start_lane, _dijkstra_centerline(m, start_lane, route, route_lanes))


class _DrivableMap(NamedTuple):
    """The map objects that touch the 200 m square around the ego (ego frame at t = 0, float64)."""

    areas: geo.PolygonSet  # roadblocks (not connectors), then intersections, then car parks
    kinds: list  # AREA_ROADBLOCK / AREA_INTERSECTION / AREA_CARPARK per area polygon
    lanes: geo.PolygonSet  # the lanes and lane connectors of the touching roadblocks / connectors
    lane_ids: list  # their ids, in the order of `lanes`


def _touches_square(ps: geo.PolygonSet, square) -> np.ndarray:
    """`[n]` bool: polygon touches the axis-aligned `square [4, 2]` (corners lo, (hi, lo), hi, (lo,
    hi)); bounding boxes first, the exact test only for boxes that cross the square's boundary."""
    out = np.zeros(ps.n, dtype=bool)
    if ps.n == 0:
        return out
    lo, hi = ps.bounds()
    box = ~(np.any(hi < square[0], axis=1) | np.any(lo > square[2], axis=1))
    # a box strictly inside the square: its first vertex is inside, so it touches
    inside = np.all(lo > square[0], axis=1) & np.all(hi < square[2], axis=1)
    out[inside] = True
    cand = np.nonzero(box & ~inside)[0]
    out[cand] = geo.polygon_set_distance(ps.take(cand), square) <= geo.TOUCH_EPS
    return out


def _drivable_map(m: _Map, origin) -> _DrivableMap:
    """NAVSIM's drivable-area map query: the objects touching the square of half-size MAP_RADIUS
    around the ego box centre of the rear-axle pose `origin [3]` (global), moved to its frame."""
    cx, cy = (float(v) for v in _ego_box_np(origin)[:2])
    square = np.array([[cx - MAP_RADIUS, cy - MAP_RADIUS], [cx + MAP_RADIUS, cy - MAP_RADIUS],
                       [cx + MAP_RADIUS, cy + MAP_RADIUS], [cx - MAP_RADIUS, cy + MAP_RADIUS]])
    rb_near = _touches_square(m.rb_set, square)
    area_idx, kinds, lane_ids = [], [], []
    for i in np.nonzero(rb_near)[0]:
        rb = m.roadblocks[m.rb_ids[i]]
        if not rb["is_connector"]:
            area_idx.append(i)
            kinds.append(AREA_ROADBLOCK)
        lane_ids.extend(rb["lanes"])
    isec_idx = np.nonzero(_touches_square(m.isec_set, square))[0]
    park_idx = np.nonzero(_touches_square(m.carpark_set, square))[0]
    kinds += [AREA_INTERSECTION] * len(isec_idx) + [AREA_CARPARK] * len(park_idx)
    area_set = geo.PolygonSet(np.concatenate([m.rb_set.take(area_idx).v, m.isec_set.take(isec_idx).v,
                                              m.carpark_set.take(park_idx).v]),
                              np.concatenate([m.rb_set.count[area_idx], m.isec_set.count[isec_idx],
                                              m.carpark_set.count[park_idx]]).astype(np.int64))
    lane_set = m.lane_set.take([m.lane_index[lid] for lid in lane_ids])
    return _DrivableMap(areas=area_set.with_vertices(_to_local(area_set.v, origin)), kinds=kinds,
                        lanes=lane_set.with_vertices(_to_local(lane_set.v, origin)), lane_ids=lane_ids)


def _polygon_fields(dm: _DrivableMap, sizes: _Sizes) -> dict:
    """The area and lane polygons padded (P areas, L lanes, V vertices: sizes picked here), their
    kinds, and their edges in blocks (BA / BL blocks picked here). Float64 / bool / int32 numpy,
    by ScoringScene field name."""
    areas, lanes = dm.areas, dm.lanes
    P = sizes.pick("max_polygons", areas.n, f"the scene has {areas.n} polygons")
    L = sizes.pick("max_lanes", lanes.n, f"the scene has {lanes.n} polygons")
    v_need = int(max(areas.count.max(initial=3), lanes.count.max(initial=3)))
    V = sizes.pick("max_polygon_vertices", v_need, f"a polygon has {v_need} vertices")
    BA = sizes.pick("max_area_edge_blocks", _num_edge_blocks(areas),
                    f"the scene's polygons need {_num_edge_blocks(areas)} edge blocks")
    BL = sizes.pick("max_lane_edge_blocks", _num_edge_blocks(lanes),
                    f"the scene's polygons need {_num_edge_blocks(lanes)} edge blocks")
    if P + L >= np.iinfo(np.int16).max:
        raise SceneError(f"max_polygons + max_lanes: {P + L} polygons do not fit the int16 grid map")
    f = {}
    f["area_polygons"], f["area_vertex_mask"], f["area_valid"] = _pad_set(areas, P, V)
    f["lane_polygons"], f["lane_vertex_mask"], f["lane_valid"] = _pad_set(lanes, L, V)
    f["area_edge_blocks"], f["area_block_owner"] = _edge_blocks_of(areas, BA)
    f["lane_edge_blocks"], f["lane_block_owner"] = _edge_blocks_of(lanes, BL)
    area_kind = np.full(P, -1, dtype=np.int32)
    area_kind[: len(dm.kinds)] = dm.kinds
    f["area_kind"] = area_kind
    return f


def _grid_fields(polygons: dict, sizes: _Sizes, num_cells: int) -> dict:
    """The edge grid (`resad_jax.pdm.edge_grid`) of the edge blocks in `polygons` (:func:`_polygon_fields`),
    with its local words and cell capacity picked here from what the fullest cell needs."""
    plan = grid_plan(polygons["area_edge_blocks"], polygons["lane_edge_blocks"], polygons["area_block_owner"],
                           polygons["lane_block_owner"], polygons["area_polygons"].shape[0], num_cells)
    WL = sizes.pick("grid_local_words", plan["need_local_words"], f"a grid cell meets {plan.get('max_polys', 0)} polygons")
    cap_need = plan["need_region"] * WL
    CAP = sizes.pick("grid_cell_capacity", cap_need, f"a grid cell needs {cap_need} edge slots")
    if CAP % WL:  # a cap that is not a multiple of the words: the largest multiple below it
        CAP = CAP // WL * WL
        if CAP < cap_need:
            raise SceneError(f"grid_cell_capacity: {sizes.config.grid_cell_capacity} must be a multiple of "
                             f"grid_local_words ({WL}) and hold {cap_need} edge slots")
        sizes.sizes["grid_cell_capacity"] = CAP
    return grid_fill(plan, CAP, WL)


def _lane_fields(m: _Map, lane_ids: list, route_lanes: list, num_lanes: int) -> dict:
    """Per lane of `lane_ids` (padded to `num_lanes`): on the corrected route (`route_lanes`), lane
    connector, speed limit [m/s] (DEFAULT_SPEED_LIMIT when unknown)."""
    lane_on_route = np.zeros(num_lanes, dtype=bool)
    lane_is_connector = np.zeros(num_lanes, dtype=bool)
    lane_speed_limit = np.full(num_lanes, DEFAULT_SPEED_LIMIT)
    route_lane_set = set(route_lanes)
    for i, lid in enumerate(lane_ids):
        ln = m.lanes[lid]
        lane_on_route[i] = lid in route_lane_set
        lane_is_connector[i] = m.roadblocks[ln["roadblock"]]["is_connector"]
        if ln["speed_limit"] is not None:
            lane_speed_limit[i] = ln["speed_limit"]
    return dict(lane_on_route=lane_on_route, lane_is_connector=lane_is_connector, lane_speed_limit=lane_speed_limit)


def _red_lights(d: dict, m: _Map, lane_ids: list, lane_is_connector) -> np.ndarray:
    """`lane_red [L, NUM_OBS_STEPS]` bool: the scenario's `traffic_lights` on the lane connectors
    of `lane_ids` (`lane_is_connector [L]`); only connectors of the GIVEN route count (README 1.5).
    A light's `red` is one bool or a list at 2 Hz (each entry held for 5 steps, the last repeated)."""
    given_route_lanes = set()
    for rb in dict.fromkeys(str(r) for r in d["route_roadblock_ids"]):
        given_route_lanes.update(m.roadblocks[rb]["lanes"])
    lane_red = np.zeros((len(lane_is_connector), NUM_OBS_STEPS), dtype=bool)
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
    return lane_red


def _centerline_fields(m: _Map, route: _Route, origin, sizes: _Sizes) -> dict:
    """The centerline: the baseline paths of `route.centerline_lanes` concatenated, in the frame of
    `origin`, padded to C points (picked here; padding repeats the last point): `centerline [C, 3]`
    (x, y, unwrapped heading), `centerline_mask [C]`, `centerline_progress [C]` (m), and the
    starting lane's `speed_limit` (m/s, DEFAULT_SPEED_LIMIT when null)."""
    cl_pts = np.concatenate([m.lanes[l]["centerline"] for l in route.centerline_lanes], axis=0)
    cl_head = np.concatenate([m.heading(l) for l in route.centerline_lanes], axis=0)
    n_cl = len(cl_pts)
    C = sizes.pick("max_centerline_points", n_cl, f"the centerline has {n_cl} points")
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
    sl = m.lanes[route.start_lane]["speed_limit"]
    return dict(centerline=centerline, centerline_mask=centerline_mask, centerline_progress=centerline_progress,
                speed_limit=DEFAULT_SPEED_LIMIT if sl is None else sl)


def _check_agent(ag: dict, i: int) -> None:
    """SceneError naming the field when agent `i` lacks a key, has an unknown type or bad states."""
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


def _agent_fields(agents: list, origin, version: str, sizes: _Sizes):
    """The log-replay agents padded to A (picked here), 10 Hz at t = 0 ... 5 s in the frame of
    `origin`: v1 reads 11 2 Hz entries, v2 9 and drops the agents that overlap the ego at t = 0.

    Returns:
      (dict by ScoringScene field name: agent_boxes [T, A, 5], agent_velocity [T, A, 2] (zero for
      static objects), agent_valid [T, A], agent_type [A] int32, agent_is_agent [A],
      agent_first_velocity [A, 2], agent_first_heading [A], agent_exists [A],
      agent_overlaps_ego_at_start [A]; the agents' tokens, in input order).
    """
    A = sizes.pick("max_agents", len(agents), f"the scene has {len(agents)} agents")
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
        _check_agent(ag, i)
        tokens.append(str(ag.get("token", i)))
        vals, valid = _interpolate_agent(ag["states"], n_entries)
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
        corners = geo.box_corners(agent_boxes[0, idx], xp=np)  # [k, 4, 2]: FL, RL, RR, FR
        boxes = geo.PolygonSet(corners.reshape(-1, 2), np.full(len(idx), 4))
        agent_overlap[idx] = geo.polygon_set_touches(boxes, ego_corners_np(np.zeros(3)))
    if version == "v2":
        agent_valid[:, agent_overlap] = False
        agent_exists &= ~agent_overlap
    fields = dict(agent_boxes=agent_boxes, agent_velocity=agent_velocity, agent_valid=agent_valid,
                  agent_type=agent_type, agent_is_agent=agent_is_agent, agent_first_velocity=agent_first_velocity,
                  agent_first_heading=agent_first_heading, agent_exists=agent_exists,
                  agent_overlaps_ego_at_start=agent_overlap)
    return fields, tokens


def _ego_fields(d: dict, origin) -> dict:
    """The ego in the frame of `origin`: `ego_state [11]` (t = 0), `ego_history [4, 11]` (t = -1.5,
    -1.0, -0.5, 0 s; `synthesize_history` when the scenario has none), `ego_history_10hz [16, 11]`
    and `previous_ego [11]` (t = -0.5 s unless the scenario gives it)."""
    ego = _ego_vector(d["ego"], "ego", origin)
    if d.get("ego_history") is not None:
        hist = d["ego_history"]
        if not isinstance(hist, list) or len(hist) != 3:
            raise SceneError("ego_history: expected 3 states at t = -1.5, -1.0, -0.5 s")
        hist = np.stack([_ego_vector(e, f"ego_history[{k}]", origin) for k, e in enumerate(hist)])
    else:
        hist = synthesize_history(ego)
    ego_history = np.concatenate([hist, ego[None]], axis=0)
    if d.get("previous_ego") is not None:
        previous_ego = _ego_vector(d["previous_ego"], "previous_ego", origin)
    else:
        previous_ego = hist[-1].copy()
    return dict(ego_state=ego, ego_history=ego_history, ego_history_10hz=_history_10hz(ego_history),
                previous_ego=previous_ego)


def _human_fields(d: dict) -> dict:
    """`human_trajectory [8, 3]` (ego frame, t = 0.5 ... 4.0 s; zeros when absent) and `has_human`."""
    human = np.zeros((8, 3))
    has_human = d.get("human_trajectory") is not None
    if has_human:
        human = np.asarray(d["human_trajectory"], dtype=np.float64)
        if human.shape != (8, 3):
            raise SceneError(f"human_trajectory: expected 8 poses [x, y, heading], got shape {human.shape}")
    return dict(human_trajectory=human, has_human=has_human)


def _assemble(fields: dict, as_numpy: bool) -> ScoringScene:
    """The validated `ScoringScene` of `fields` (every array field by name, host numpy or Python
    scalars): floating values cast to float32, the rest kept (bool, the integer dtypes chosen by the
    stages); moved to the device in one transfer unless `as_numpy`."""
    arrays = {}
    for k, v in fields.items():
        a = np.asarray(v)
        arrays[k] = a.astype(np.float32) if np.issubdtype(a.dtype, np.floating) else a
    scene = ScoringScene(**arrays).validate()
    return scene if as_numpy else jax.device_put(scene)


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
    name = _check_scenario(d)
    sizes = _Sizes(config, min_sizes)
    m = _Map(d["map"])
    origin = _ego_vector(d["ego"], "ego")[:3].copy()  # global rear-axle pose at t = 0: the scene's frame
    route = _plan_route(m, origin, d["route_roadblock_ids"])
    dm = _drivable_map(m, origin)
    fields = _polygon_fields(dm, sizes)
    fields.update(_grid_fields(fields, sizes, config.grid_cells))
    fields.update(_lane_fields(m, dm.lane_ids, route.lanes, len(fields["lane_valid"])))
    fields["lane_red"] = _red_lights(d, m, dm.lane_ids, fields["lane_is_connector"])
    fields.update(_centerline_fields(m, route, origin, sizes))
    agents, tokens = _agent_fields(d.get("agents", []) or [], origin, version, sizes)
    fields.update(agents)
    fields.update(_ego_fields(d, origin))
    fields.update(_human_fields(d))
    scene = _assemble(dict(fields, origin=origin), as_numpy)
    if not return_info:
        return scene
    info = dict(
        name=name, version=version, route=route.roadblocks, route_lanes=route.lanes, starting_lane=route.start_lane,
        centerline_lanes=route.centerline_lanes, lane_ids=dm.lane_ids, agent_tokens=tokens, origin=origin.tolist(),
        candidates=[t.get("name", str(k)) for k, t in enumerate(d.get("trajectories", []) or [])],
        needs=sizes.needs, sizes=dict(sizes.sizes, grid_cells=int(config.grid_cells)),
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
