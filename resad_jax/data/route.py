"""Route centreline and driving command from a log's roadblock ids (numpy, on `NuPlanMap`).

Follows OpenScene's helpers/driving_command.py (which builds on NAVSIM's PDM route utilities):
route roadblocks (duplicates removed, order kept) -> their interior lanes / lane connectors ->
the current lane (the first route lane whose polygon contains the ego position, else the nearest
polygon) -> Dijkstra over route lanes (cost = baseline length) towards the last roadblock of the
30-roadblock window starting at the current lane's roadblock -> concatenated baseline paths ->
project the ego position, take the point `distance` m further along the centreline (clipped to the
path end, as PDMPath does) and express it in the frame of the centreline pose at the ego's
projection; y >= lateral_offset -> left, y <= -lateral_offset -> right, else forward.

Deviation: the route roadblock *correction* (BFS repair of off-route starts and gaps) is not applied
here - the PDM area (resad_jax/pdm) owns it for scoring; the logs' stored `driving_command` is what
NAVSIM feeds to agents, and `SceneLoader` returns that stored value unchanged.
"""

from __future__ import annotations

import numpy as np

from resad_jax import geometry as geo
from resad_jax.data.gpkg import Geometry, geometry_contains_point
from resad_jax.pdm.lane_graph import lane_dijkstra


def _point_polygon_distance(pt, ring) -> float:
    """Distance of a point to a closed ring `[P, 2]` (first vertex repeated last)."""
    return float(np.sqrt(np.min(geo.point_segment_d2(pt, ring[:-1], ring[1:] - ring[:-1], xp=np))))


def route_lanes(map_api, roadblock_ids) -> tuple[list, dict]:
    """(roadblock objects in route order, {lane id: lane / lane-connector object})."""
    blocks, lanes = [], {}
    for rid in dict.fromkeys(str(r) for r in roadblock_ids):
        block = map_api.get_roadblock(rid)
        blocks.append(block)
        layer = "LANE" if block.layer == "ROADBLOCK" else "LANE_CONNECTOR"
        for lid in block.interior_edge_ids:
            lanes[lid] = map_api.get_map_object(lid, layer)
    return blocks, lanes


def current_lane(ego_xy, lanes: dict):
    """First lane whose polygon contains ego_xy, else the one with the nearest polygon."""
    best, best_d = None, np.inf
    for lane in lanes.values():
        if lane.polygon is None:
            continue
        if geometry_contains_point(lane.geometry if lane.layer == "LANE" else _poly(lane), ego_xy):
            return lane
        d = _point_polygon_distance(np.asarray(ego_xy, dtype=np.float64), lane.polygon)
        if d < best_d:
            best, best_d = lane, d
    return best


def _poly(obj):
    return Geometry("Polygon", [obj.polygon])


def _length(path) -> float:
    return float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1))) if path is not None else 0.0


def dijkstra_lanes(start, lanes: dict, target_roadblock_id: str, map_api) -> tuple[list, bool]:
    """NAVSIM's lane Dijkstra (`pdm.lane_graph.lane_dijkstra`, the search OpenScene's command uses):
    cheapest chain of route lanes from `start` to a lane of the target roadblock (cost = baseline
    length); if unreachable, the chain to the cheapest of the deepest lanes reached."""
    by_id = {start.id: start, **lanes}
    ids, found = lane_dijkstra(start.id, lambda lid: by_id[lid].roadblock_id == target_roadblock_id,
                               lambda lid: by_id[lid].outgoing_edge_ids, lambda lid: _length(by_id[lid].baseline_path),
                               lanes)
    return [by_id[lid] for lid in ids], found


def route_centerline(map_api, roadblock_ids, ego_pose, search_depth: int = 30) -> np.ndarray | None:
    """float64 [P, 3] (x, y, heading) global route centreline, or None without a usable route."""
    if len(roadblock_ids) == 0:
        return None
    blocks, lanes = route_lanes(map_api, roadblock_ids)
    if not lanes:
        return None
    start = current_lane(np.asarray(ego_pose[:2], dtype=np.float64), lanes)
    if start is None:
        return None
    ids = [b.id for b in blocks]
    i0 = ids.index(start.roadblock_id) if start.roadblock_id in ids else 0
    window = ids[i0 : i0 + search_depth]
    chain, _ = dijkstra_lanes(start, lanes, window[-1], map_api)
    pts = [lane.baseline_path for lane in chain if lane.baseline_path is not None]
    if not pts:
        return None
    xy = np.concatenate(pts, axis=0)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 0])
    xy = xy[keep]
    if len(xy) < 2:
        return None
    return np.concatenate([xy, geo.polyline_headings(xy)[:, None]], axis=1)


def driving_command_from_path(path, ego_pose, distance: float = 20.0, lateral_offset: float = 2.0) -> np.ndarray:
    """One-hot int64 [4] (left, forward, right, unknown) from a centreline [P, 2] or [P, 3] (global).

    The target point (projection + distance, clipped to the path end) is expressed in the frame of
    the centreline pose at the ego's projection (heading interpolated between vertex headings).
    """
    cmd = np.zeros(4, dtype=np.int64)
    if path is None or len(path) < 2:
        cmd[3] = 1
        return cmd
    path = np.asarray(path, dtype=np.float64)
    xy = path[:, :2]
    keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 0])
    path, xy = path[keep], xy[keep]
    if len(xy) < 2:
        cmd[3] = 1
        return cmd
    head = path[:, 2] if path.shape[1] > 2 else geo.polyline_headings(xy)
    head = np.unwrap(head)
    seg = np.diff(xy, axis=0)
    seglen = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seglen)])
    p = np.asarray(ego_pose[:2], dtype=np.float64)
    t = np.clip(np.sum((p - xy[:-1]) * seg, axis=1) / seglen**2, 0.0, 1.0)
    proj = xy[:-1] + t[:, None] * seg
    k = int(np.argmin(np.sum((proj - p) ** 2, axis=1)))
    s0 = cum[k] + t[k] * seglen[k]
    s1 = min(s0 + distance, cum[-1])
    origin = np.array([np.interp(s0, cum, xy[:, 0]), np.interp(s0, cum, xy[:, 1]), np.interp(s0, cum, head)])
    target = np.array([np.interp(s1, cum, xy[:, 0]), np.interp(s1, cum, xy[:, 1])])
    y = geo.rotate_to_ego_frame(target - origin[:2], origin[2], xp=np)[1]
    cmd[0 if y >= lateral_offset else 2 if y <= -lateral_offset else 1] = 1
    return cmd


def driving_command(map_api, roadblock_ids, ego_pose, distance: float = 20.0, lateral_offset: float = 2.0):
    """Driving command of an ego pose on a route (unknown when there is no route)."""
    return driving_command_from_path(route_centerline(map_api, roadblock_ids, ego_pose), ego_pose,
                                     distance, lateral_offset)
