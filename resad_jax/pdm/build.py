"""Scenario dict -> `ScoringScene`: the host-side scene build of the jnp PDM scorer (numpy, float64).

`scene_from_json` reads the scenario schema of `shared/fixtures/pdm_reference/README.md` sec. 1 and
runs NAVSIM's own preprocessing, one function per stage, in this order:

1. `ScenarioMap`: the map read the way NAVSIM reads a nuPlan map (roadblocks, lanes, their graph).
2. `plan_route`: route correction (`correct_route`: roadblock BFS, gap filling, loop cutting), the
   starting lane and the Dijkstra centerline lanes (`lane_graph.lane_dijkstra`).
   Both in `resad_jax.pdm.route`.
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
    MAP_RADIUS,
    NUM_OBS_STEPS,
    STATE_DIM,
)
from resad_jax.pdm.edge_grid import GRID_MARGIN, GRID_PAD, edge_grid, grid_fill, grid_plan  # noqa: F401
from resad_jax.pdm.route import Route, ScenarioMap, ego_box_np, ego_corners_np, plan_route
from resad_jax.pdm.route import correct_route  # noqa: F401  (a public name of this module before route.py)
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
# Frames (float64; the ego footprint is in route.py)
# --------------------------------------------------------------------------


def _to_local(points, origin):
    """Global `[..., 2]` -> the ego frame of `origin` (x, y, heading), float64 (`geometry.to_ego_frame`)."""
    p = np.asarray(points, dtype=np.float64)[..., :2]
    return geo.to_ego_frame(p.reshape(-1, 2), np.asarray(origin, dtype=np.float64), xp=np).reshape(p.shape)


def _rotate_to_local(vectors, origin):
    """Global free vectors `[..., 2]` (velocities) -> the ego frame of `origin`, float64."""
    return geo.rotate_to_ego_frame(np.asarray(vectors, dtype=np.float64), origin[2], xp=np)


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


def _drivable_map(m: ScenarioMap, origin) -> _DrivableMap:
    """NAVSIM's drivable-area map query: the objects touching the square of half-size MAP_RADIUS
    around the ego box centre of the rear-axle pose `origin [3]` (global), moved to its frame."""
    cx, cy = (float(v) for v in ego_box_np(origin)[:2])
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


def _lane_fields(m: ScenarioMap, lane_ids: list, route_lanes: list, num_lanes: int) -> dict:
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


def _red_lights(d: dict, m: ScenarioMap, lane_ids: list, lane_is_connector) -> np.ndarray:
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


def _centerline_fields(m: ScenarioMap, route: Route, origin, sizes: _Sizes) -> dict:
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
    m = ScenarioMap(d["map"])
    origin = _ego_vector(d["ego"], "ego")[:3].copy()  # global rear-axle pose at t = 0: the scene's frame
    route = plan_route(m, origin, d["route_roadblock_ids"])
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
