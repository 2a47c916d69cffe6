"""The map graph and the route of the scene build (stages 1 and 2 of `resad_jax.pdm.build`; host numpy,
float64, global frame).

* `ScenarioMap`: the scenario map read the way NAVSIM reads a nuPlan map (roadblocks, lanes, their
  graph, the polygons of each layer as `geometry.PolygonSet`s).
* `plan_route`: NAVSIM's route preprocessing: route correction (`correct_route`: the starting
  roadblock's candidates, roadblock BFS, gap filling, loop cutting), the starting lane and the Dijkstra
  centerline lanes (`lane_graph.lane_dijkstra`), as a `Route`.
* `ego_box_np` / `ego_corners_np`: the ego's footprint at a rear-axle pose (the starting lane's
  fallbacks test it; the build's drivable map and agents use it too).
"""

from __future__ import annotations

from collections import deque
from typing import NamedTuple

import numpy as np

from resad_jax import geometry as geo
from resad_jax.pdm.constants import EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER, EGO_WIDTH
from resad_jax.pdm.lane_graph import lane_dijkstra
from resad_jax.pdm.scene import SceneError


# --------------------------------------------------------------------------
# The ego footprint (float64)
# --------------------------------------------------------------------------


def ego_box_np(pose):
    """Pacifica footprint box [5] (centre x, y, heading, length, width) of a rear-axle pose [3] (float64)."""
    return geo.rear_axle_box(np.asarray(pose, dtype=np.float64), EGO_REAR_AXLE_TO_CENTER, EGO_LENGTH, EGO_WIDTH, xp=np)


def ego_corners_np(pose):
    """Pacifica footprint corners (FL, RL, RR, FR) of a rear-axle pose [3] (float64 numpy)."""
    box = ego_box_np(pose)
    return geo.box_corners(box, xp=np)


# --------------------------------------------------------------------------
# The map graph
# --------------------------------------------------------------------------


class ScenarioMap:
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


def _bfs_roadblocks(m: ScenarioMap, start: str, targets, max_depth: int, forward: bool):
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


def _roadblock_candidates(m: ScenarioMap, pose, route_ids):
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


def correct_route(m: ScenarioMap, pose, route_ids) -> list[str]:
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


def _starting_lane(m: ScenarioMap, pose, route_lanes: list[str]) -> str:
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
    centre = ego_box_np(pose)[:2]
    lanes = m.lane_set.take([m.lane_index[lid] for lid in route_lanes])
    inside = np.nonzero(geo.point_in_polygon_set(centre, lanes))[0]
    if len(inside):
        return route_lanes[int(inside[0])]
    d = geo.polygon_set_distance(lanes, ego_corners_np(pose))
    return route_lanes[int(np.argmin(d))]


def _dijkstra_centerline(m: ScenarioMap, start_lane: str, route: list[str], route_lanes: list[str], depth=30):
    """NAVSIM Dijkstra on the lane graph (edge cost = baseline length) from `start_lane` over the
    route's lanes to the last roadblock of the `depth`-roadblock route window; returns the chain of
    lane ids."""
    rb = m.lanes[start_lane]["roadblock"]
    start_idx = route.index(rb) if rb in route else 0
    target = route[start_idx:start_idx + depth][-1]
    path, _ = lane_dijkstra(start_lane, lambda lid: m.lanes[lid]["roadblock"] == target,
                            lambda lid: m.lanes[lid]["successors"], m.length, set(route_lanes))
    return path


class Route(NamedTuple):
    """Where the ego drives (global frame): lane and roadblock ids."""

    roadblocks: list  # the corrected route's roadblock ids
    lanes: list  # their lanes / lane connectors, in route order
    start_lane: str  # the lane the ego starts on
    centerline_lanes: list  # the Dijkstra chain from the start lane (PDM-Closed's centerline)


def plan_route(m: ScenarioMap, pose, route_ids) -> Route:
    """NAVSIM's route preprocessing for a rear-axle pose `[3]` (global, float64) and the scenario's
    `route_roadblock_ids`: corrected route, its lanes, the starting lane, the centerline lanes."""
    route = correct_route(m, pose, route_ids)
    route_lanes = [lid for rb in route for lid in m.roadblocks[rb]["lanes"]]
    start_lane = _starting_lane(m, pose, route_lanes)
    return Route(route, route_lanes, start_lane, _dijkstra_centerline(m, start_lane, route, route_lanes))
