"""NAVSIM v1 PDM sub-metrics in jnp, each its own function, plus shared helpers for v2.

All functions take simulated states `[K, T, 11]` (T = 41 at 10 Hz, NAVSIM `StateIndex`
layout, scene frame) and a `ScoringScene`, and return per-proposal `[K]` arrays (float32 for
scores, bool for masks). They follow NAVSIM v1.1 `pdm_scorer.py` / `pdm_comfort_metrics.py`:

* :func:`ego_coords` / :func:`ego_boxes`: Pacifica footprint per state (corners FL, RL, RR, FR
  and centre, as `state_array_to_coords_array`).
* :func:`ego_areas`: `multiple_lanes`, `non_drivable`, `oncoming`, `in_intersection` per step.
* :func:`no_at_fault_collision` (NC, {0, 0.5, 1}), :func:`drivable_area_compliance` (DAC),
  :func:`driving_direction_compliance` (DDC, weight 0 in v1), :func:`raw_progress`,
  :func:`ego_progress_v1` (EP), :func:`time_to_collision` (TTC), :func:`comfort_v1` (C).
* :func:`savgol_matrix` / :func:`savgol`: scipy.signal.savgol_filter (mode "interp") as a
  precomputed [n, n] matrix.

Deviations: float32; boundary cases (a corner exactly on a polygon edge) may fall on either
side where shapely's `contains` / `intersects` would decide; NAVSIM's 8-decimal rounding of the
comfort signals is not applied (it is below float32 resolution).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from resad_jax import geometry as geo
from resad_jax.pdm.scene import (
    AREA_INTERSECTION,
    EGO_LENGTH,
    EGO_REAR_AXLE_TO_CENTER,
    EGO_WIDTH,
)
from resad_jax.pdm.simulate import AX, AY, HEADING, VX, VY, X, Y

DT = 0.1
STOPPED_SPEED_COLLISION = 5e-2  # nuPlan get_collision_type
STOPPED_SPEED_TTC = 5e-3  # PDMScorerConfig.stopped_speed_threshold
PROGRESS_DISTANCE_THRESHOLD = 5.0
TTC_FUTURE_STEPS = (0, 3, 6, 9)
AHEAD_ANGLE = np.deg2rad(30.0)
BEHIND_ANGLE = np.deg2rad(150.0)
DDC_HORIZON = 10
DDC_COMPLIANCE, DDC_VIOLATION = 2.0, 6.0
WEIGHT_EP, WEIGHT_TTC, WEIGHT_C = 5.0, 5.0, 2.0
# comfort bounds (pdm_comfort_metrics.py)
MAX_LON_ACCEL, MIN_LON_ACCEL = 2.40, -4.05
MAX_ABS_LAT_ACCEL = 4.89
MAX_ABS_MAG_JERK = 8.37
MAX_ABS_LON_JERK = 4.13
MAX_ABS_YAW_ACCEL = 1.93
MAX_ABS_YAW_RATE = 0.95

CORNERS = slice(0, 4)
CENTER = 4


# --------------------------------------------------------------------------
# Ego footprint and areas
# --------------------------------------------------------------------------


def ego_coords(states):
    """`[..., T, 11]` -> `[..., T, 5, 2]`: FL, RL, RR, FR corners and the box centre."""
    h = states[..., HEADING]
    c, s = jnp.cos(h), jnp.sin(h)
    cx = states[..., X] + EGO_REAR_AXLE_TO_CENTER * c
    cy = states[..., Y] + EGO_REAR_AXLE_TO_CENTER * s
    hl, hw = EGO_LENGTH / 2.0, EGO_WIDTH / 2.0
    pts = []
    for lon, lat in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw), (0.0, 0.0)):
        pts.append(jnp.stack([cx + lon * c - lat * s, cy + lon * s + lat * c], axis=-1))
    return jnp.stack(pts, axis=-2)


def ego_boxes(states):
    """`[..., T, 11]` -> `[..., T, 5]` boxes (centre x, y, heading, length, width)."""
    h = states[..., HEADING]
    cx = states[..., X] + EGO_REAR_AXLE_TO_CENTER * jnp.cos(h)
    cy = states[..., Y] + EGO_REAR_AXLE_TO_CENTER * jnp.sin(h)
    return jnp.stack([cx, cy, h, jnp.full_like(h, EGO_LENGTH), jnp.full_like(h, EGO_WIDTH)], axis=-1)


def points_in_polygons(points, polygons, vertex_mask, valid):
    """`points [..., N, 2]` vs padded `polygons [P, V, 2]` -> `[..., N, P]` bool (invalid polygons
    False). Even-odd rule; reference implementation (the scorer uses :func:`points_in_edge_blocks`)."""
    lead = points.shape[:-1]
    flat = points.reshape(-1, 2)
    inside = jax.vmap(lambda poly, m: geo.points_in_polygon(flat, poly, m), out_axes=-1)(polygons, vertex_mask)
    inside = inside & valid[None, :]
    return inside.reshape(lead + (polygons.shape[0],))


def points_in_edge_blocks(points, blocks, owner, num_polygons, valid=None):
    """Even-odd point-in-polygon from edge blocks: `points [..., 2]`, `blocks [B, 8, 4]`,
    `owner [B]` (polygon index, -1 = padding) -> `[..., P]` bool. Crossings are counted per block
    and summed per polygon with a one-hot matmul (exact in float32)."""
    lead = points.shape[:-1]
    p = points.reshape(-1, 1, 1, 2)
    x1, y1, x2, y2 = (blocks[None, ..., i] for i in range(4))  # [1, B, 8]
    px, py = p[..., 0], p[..., 1]
    crosses = (y1 > py) != (y2 > py)
    dy = jnp.where(y2 - y1 == 0, 1.0, y2 - y1)
    x_at = x1 + (py - y1) * (x2 - x1) / dy
    hits = jnp.sum((crosses & (px < x_at)).astype(jnp.float32), axis=-1)  # [N, B]
    onehot = (owner[:, None] == jnp.arange(num_polygons)[None, :]).astype(jnp.float32)  # [B, P]
    counts = hits @ onehot
    inside = jnp.mod(counts, 2.0) == 1.0
    if valid is not None:
        inside = inside & valid
    return inside.reshape(lead + (num_polygons,))


PRUNE_MARGIN = 0.05  # m; polygon boxes are widened by this (>> float32 rounding of the crossing abscissa)
PRUNE_CHUNK = 4  # candidate edge blocks gathered per group and loop iteration


def _polygon_boxes_per_block(blocks, owner, num_polygons):
    """Axis-aligned box of each block's owner polygon: lo, hi `[B, 2]` (padding blocks: empty box)."""
    real = blocks[..., 1] < 1e8  # padding edges sit at y = 1e9
    big = jnp.float32(3e38)
    xs = jnp.concatenate([blocks[..., 0], blocks[..., 2]], axis=-1)  # [B, 16]
    ys = jnp.concatenate([blocks[..., 1], blocks[..., 3]], axis=-1)
    r2 = jnp.concatenate([real, real], axis=-1)
    blo = jnp.stack([jnp.min(jnp.where(r2, xs, big), -1), jnp.min(jnp.where(r2, ys, big), -1)], -1)  # [B, 2]
    bhi = jnp.stack([jnp.max(jnp.where(r2, xs, -big), -1), jnp.max(jnp.where(r2, ys, -big), -1)], -1)
    seg = jnp.where(owner >= 0, owner, num_polygons)
    plo = jax.ops.segment_min(blo, seg, num_segments=num_polygons + 1)
    phi = jax.ops.segment_max(bhi, seg, num_segments=num_polygons + 1)
    return plo[seg], phi[seg]


def points_in_edge_blocks_grouped(points, blocks, owner, num_polygons, valid=None, chunk=PRUNE_CHUNK):
    """Same result as :func:`points_in_edge_blocks` for `points [..., n, 2]` (groups of n nearby
    points, e.g. the 5 footprint points of one state) -> `[..., n, P]` bool, but each group is
    tested only against the edge blocks of polygons whose bounding box (widened by PRUNE_MARGIN)
    meets the group's bounding box. Exact: a point outside a polygon's box has an even crossing
    count (0 crossings below / above / left of it, every crossing edge to the right - a closed
    ring crosses a horizontal line an even number of times - counted when it is left of the box),
    so pruned polygons are False, as in the dense test. The candidate blocks are gathered
    `chunk` at a time in a loop that runs until the group with the most candidates is done."""
    lead = points.shape[:-2]
    n = points.shape[-2]
    pts = points.reshape(-1, n, 2)
    B = blocks.shape[0]
    plo, phi = _polygon_boxes_per_block(blocks, owner, num_polygons)
    glo, ghi = jnp.min(pts, axis=1), jnp.max(pts, axis=1)  # [G, 2]
    cand = ((owner >= 0)[None, :]
            & jnp.all(glo[:, None, :] <= phi[None] + PRUNE_MARGIN, axis=-1)
            & jnp.all(ghi[:, None, :] >= plo[None] - PRUNE_MARGIN, axis=-1))  # [G, B]
    cum = jnp.cumsum(cand.astype(jnp.int32), axis=-1)  # [G, B] inclusive candidate count
    total = cum[:, -1]
    n_iter = (jnp.max(total) + chunk - 1) // chunk
    px, py = pts[:, :, None, None, 0], pts[:, :, None, None, 1]  # [G, n, 1, 1]
    polys = jnp.arange(num_polygons)
    G = pts.shape[0]
    # order[g, r] = index of group g's r-th candidate block (compacted once by a scatter)
    slot = jnp.where(cand, cum - 1, B)
    order = jnp.zeros((G, B + chunk), jnp.int32).at[jnp.arange(G)[:, None], slot].set(
        jnp.broadcast_to(jnp.arange(B, dtype=jnp.int32), (G, B)), mode="drop")

    def body(c, counts):
        target = c * chunk + jnp.arange(chunk, dtype=jnp.int32)  # [chunk]
        idx = jax.lax.dynamic_slice_in_dim(order, c * chunk, chunk, axis=1)  # [G, chunk]
        has = target[None, :] < total[:, None]
        blk = blocks[idx]  # [G, chunk, 8, 4]
        own = jnp.where(has, owner[idx], -1)
        x1, y1, x2, y2 = (blk[:, None, ..., i] for i in range(4))  # [G, 1, chunk, 8]
        crosses = (y1 > py) != (y2 > py)
        dy = jnp.where(y2 - y1 == 0, 1.0, y2 - y1)
        x_at = x1 + (py - y1) * (x2 - x1) / dy
        hits = jnp.sum((crosses & (px < x_at)).astype(jnp.float32), axis=-1)  # [G, n, chunk]
        onehot = (own[..., None] == polys).astype(jnp.float32)  # [G, chunk, P]
        return counts + jnp.einsum("gnc,gcp->gnp", hits, onehot)

    counts = jax.lax.fori_loop(0, n_iter, body, jnp.zeros((pts.shape[0], n, num_polygons), jnp.float32))
    inside = jnp.mod(counts, 2.0) == 1.0
    if valid is not None:
        inside = inside & valid
    return inside.reshape(lead + (n, num_polygons))


def ego_areas(scene, coords):
    """Per-step ego areas (NAVSIM `_calculate_ego_area` + the TTC intersection test).

    Args:
      coords: `[..., T, 5, 2]` from :func:`ego_coords`.
    Returns:
      dict of `[..., T]` bool: `multiple_lanes` (corners in > 1 lane / lane-connector polygon and
      no single one holds all 4), `non_drivable` (some corner in no roadblock / intersection /
      car-park polygon), `oncoming` (centre in no on-route lane or lane connector). The rear-axle
      intersection test of TTC is :func:`rear_axle_in_intersection`.
    """
    L, P = scene.lane_polygons.shape[0], scene.area_polygons.shape[0]
    in_lane = points_in_edge_blocks_grouped(coords, scene.lane_edge_blocks, scene.lane_block_owner, L, scene.lane_valid)  # [..., T, 5, L]
    in_area = points_in_edge_blocks_grouped(coords, scene.area_edge_blocks, scene.area_block_owner, P, scene.area_valid)  # [..., T, 5, P]
    corners_lane = in_lane[..., CORNERS, :]
    n_lanes_touched = jnp.sum(jnp.any(corners_lane, axis=-2), axis=-1)
    any_lane_all4 = jnp.any(jnp.all(corners_lane, axis=-2), axis=-1)
    multiple = (n_lanes_touched > 1) & ~any_lane_all4
    non_drivable = ~jnp.all(jnp.any(in_area[..., CORNERS, :], axis=-1), axis=-1)
    oncoming = ~jnp.any(in_lane[..., CENTER, :] & scene.lane_on_route, axis=-1)
    return dict(multiple_lanes=multiple, non_drivable=non_drivable, oncoming=oncoming)


def rear_axle_in_intersection(scene, states):
    """`[..., T]` bool: rear axle inside an INTERSECTION polygon (TTC's `is_in_layer`)."""
    inside = points_in_edge_blocks_grouped(states[..., None, :2], scene.area_edge_blocks, scene.area_block_owner,
                                           scene.area_polygons.shape[0], scene.area_valid & (scene.area_kind == AREA_INTERSECTION))
    return jnp.any(inside[..., 0, :], axis=-1)


# --------------------------------------------------------------------------
# Collision helpers
# --------------------------------------------------------------------------


def _relative_cos(ego_xy, ego_heading, agent_xy):
    """cos of nuPlan's get_agent_relative_angle (the angle between the ego heading and the
    ego -> agent vector); NaN when the points coincide, where every angle test is False (as nuPlan)."""
    d = agent_xy - ego_xy
    n = jnp.sqrt(jnp.sum(d * d, axis=-1))
    return (jnp.cos(ego_heading) * d[..., 0] + jnp.sin(ego_heading) * d[..., 1]) / n


COS_AHEAD = float(np.cos(AHEAD_ANGLE))  # angle < 30 deg  <=>  cos > cos(30 deg)
COS_BEHIND = float(np.cos(BEHIND_ANGLE))  # angle > 150 deg <=>  cos < cos(150 deg)


def _box_frame(boxes):
    """Corners `[..., 4, 2]` and unit axes `[..., 2, 2]` of boxes `[..., 5]`."""
    c, s = jnp.cos(boxes[..., 2]), jnp.sin(boxes[..., 2])
    axes = jnp.stack([jnp.stack([c, s], -1), jnp.stack([-s, c], -1)], -2)
    hl, hw = boxes[..., 3] / 2, boxes[..., 4] / 2
    sx = jnp.array([1.0, -1.0, -1.0, 1.0])
    sy = jnp.array([1.0, 1.0, -1.0, -1.0])
    corners = (boxes[..., None, :2] + (sx * hl[..., None])[..., None] * axes[..., None, 0, :]
               + (sy * hw[..., None])[..., None] * axes[..., None, 1, :])
    return corners, axes


def sat_overlap(ca, axa, cb, axb):
    """Separating-axis test from precomputed corners `[..., 4, 2]` / axes `[..., 2, 2]` (broadcast);
    touching counts as overlapping (shapely `intersects`)."""
    sep = None
    for axes in (axa, axb):
        for i in range(2):
            ax = axes[..., i, :]
            pa = jnp.sum(ca * ax[..., None, :], -1)
            pb = jnp.sum(cb * ax[..., None, :], -1)
            s_ = (jnp.max(pa, -1) < jnp.min(pb, -1)) | (jnp.max(pb, -1) < jnp.min(pa, -1))
            sep = s_ if sep is None else sep | s_
    return ~sep


def _segment_hits_box(p1, p2, box):
    """Segment p1-p2 `[..., 2]` intersects (touches) oriented box `[..., 5]`."""
    corners = geo.box_corners(box)  # [..., 4, 2]
    nxt = jnp.roll(corners, -1, axis=-2)
    edges = geo.segments_intersect(p1[..., None, :], p2[..., None, :], corners, nxt)
    c, s = jnp.cos(box[..., 2]), jnp.sin(box[..., 2])
    d = p1 - box[..., :2]
    lx = c * d[..., 0] + s * d[..., 1]
    ly = -s * d[..., 0] + c * d[..., 1]
    inside = (jnp.abs(lx) <= box[..., 3] / 2) & (jnp.abs(ly) <= box[..., 4] / 2)
    return jnp.any(edges, axis=-1) | inside


def collision_classes(scene, states_t, coords_t, multi_t, nondrive_t, t):
    """Classify ego-agent overlaps at one step (nuPlan/NAVSIM `get_collision_type`).

    Args:
      states_t: `[K, 11]`, coords_t `[K, 5, 2]`, multi_t / nondrive_t `[K]`, t: step index.
    Returns:
      overlap `[K, A]` (ego box touches a valid agent box), at_fault `[K, A]`.
    """
    ego_box = ego_boxes(states_t)  # [K, 5]
    agents = scene.agent_boxes[t]  # [A, 5]
    ce, ae = _box_frame(ego_box)
    ca, aa = _box_frame(agents)
    overlap = sat_overlap(ce[:, None], ae[:, None], ca[None], aa[None]) & scene.agent_valid[t][None, :]
    speed = jnp.hypot(states_t[:, VX], states_t[:, VY])
    ego_stopped = (speed <= STOPPED_SPEED_COLLISION)[:, None]
    track_speed = jnp.hypot(scene.agent_first_velocity[:, 0], scene.agent_first_velocity[:, 1])
    track_stopped = (~scene.agent_is_agent | (track_speed <= STOPPED_SPEED_COLLISION))[None, :]
    behind = _relative_cos(states_t[:, None, :2], states_t[:, None, HEADING], agents[None, :, :2]) < COS_BEHIND
    front = _segment_hits_box(coords_t[:, None, 0], coords_t[:, None, 3], agents[None])
    lateral_fault = (multi_t | nondrive_t)[:, None]
    at_fault = ~ego_stopped & (track_stopped | (~behind & (front | lateral_fault)))
    return overlap, at_fault


# --------------------------------------------------------------------------
# Multiplicative metrics
# --------------------------------------------------------------------------


def collision_events(scene, states, coords, areas):
    """`collision_classes` at every step: overlap, at_fault `[T, K, A]` bool."""
    T = states.shape[1]
    return jax.vmap(
        lambda st, co, mu, nd, t: collision_classes(scene, st, co, mu, nd, t), in_axes=(1, 1, 1, 1, 0)
    )(states, coords, areas["multiple_lanes"], areas["non_drivable"], jnp.arange(T))


def no_at_fault_collision(scene, states, coords, areas):
    """NC `[K]` in {0, 0.5, 1} (NAVSIM `_calculate_no_at_fault_collision`).

    Steps t = 0..T-1 in order; an overlap with a not-yet-ignored agent is at fault if the
    track is stopped (a static object, or an agent whose first observed speed <= 0.05 m/s) or
    the ego's front bumper touches it, or (lateral) the ego is in multiple lanes / off the
    drivable area; never when the ego is stopped (<= 0.05 m/s) or the agent is > 150 deg behind.
    At fault: 0 for vehicles / pedestrians / bicycles, 0.5 for static objects. A not-at-fault
    collision puts the agent on the ignore list for the rest of the horizon (at-fault ones do
    not), so an agent counts iff its first at-fault overlap comes before its first not-at-fault
    one: evaluated for all steps at once, then reduced in time order.
    """
    T = states.shape[1]
    ts = jnp.arange(T)
    overlap, at_fault = collision_events(scene, states, coords, areas)  # [T, K, A]
    big = jnp.int32(T + 1)
    tt = ts[:, None, None]
    first_fault = jnp.min(jnp.where(overlap & at_fault, tt, big), axis=0)  # [K, A]
    first_clear = jnp.min(jnp.where(overlap & ~at_fault, tt, big), axis=0)
    counts = first_fault < first_clear
    penalty = jnp.where(scene.agent_is_agent, 0.0, 0.5)[None, :]
    return jnp.min(jnp.where(counts, penalty, 1.0), axis=-1)


def drivable_area_compliance(areas):
    """DAC `[K]`: 0 if any step has a corner outside the drivable area."""
    return jnp.where(jnp.any(areas["non_drivable"], axis=-1), 0.0, 1.0)


def driving_direction_compliance(coords, areas, in_intersection=None):
    """DDC `[K]` in {0, 0.5, 1}: max over t of the centre distance travelled while oncoming in the
    window [t-10, t]; < 2 m -> 1, < 6 m -> 0.5, else 0. `in_intersection` `[K, T]` (v2): those
    steps add no distance."""
    c = coords[..., CENTER, :]
    step = jnp.sqrt(jnp.sum((c[:, 1:] - c[:, :-1]) ** 2, axis=-1))
    step = jnp.concatenate([jnp.zeros_like(step[:, :1]), step], axis=1)
    mask = areas["oncoming"]
    if in_intersection is not None:
        mask = mask & ~in_intersection
    step = jnp.where(mask, step, 0.0)
    cs = jnp.cumsum(step, axis=1)
    shifted = jnp.concatenate([jnp.zeros_like(cs[:, : DDC_HORIZON + 1]), cs[:, : -(DDC_HORIZON + 1)]], axis=1)
    window = cs - shifted[:, : cs.shape[1]]
    worst = jnp.max(window, axis=1)
    return jnp.where(worst < DDC_COMPLIANCE, 1.0, jnp.where(worst < DDC_VIOLATION, 0.5, 0.0))


# --------------------------------------------------------------------------
# Progress
# --------------------------------------------------------------------------


def project_on_centerline(scene, points):
    """shapely `LineString.project` on the centerline: `[..., 2]` -> arc length `[...]`."""
    cl = scene.centerline[:, :2]
    a, b = cl[:-1], cl[1:]
    seg_valid = scene.centerline_mask[1:]
    ab = b - a
    L2 = jnp.sum(ab * ab, axis=-1)
    p = points[..., None, :]
    t = jnp.where(L2 > 0, jnp.sum((p - a) * ab, axis=-1) / jnp.where(L2 > 0, L2, 1.0), 0.0)
    t = jnp.clip(t, 0.0, 1.0)
    closest = a + t[..., None] * ab
    dist = jnp.sum((p - closest) ** 2, axis=-1)
    dist = jnp.where(seg_valid, dist, jnp.inf)
    j = jnp.argmin(dist, axis=-1)
    seg_len = jnp.sqrt(L2)
    prog = scene.centerline_progress[:-1] + t * seg_len
    return jnp.take_along_axis(prog, j[..., None], axis=-1)[..., 0]


def raw_progress(scene, coords):
    """Raw progress `[K]` (m): projection of the end centre minus the start centre, clipped >= 0."""
    start = project_on_centerline(scene, coords[:, 0, CENTER])
    end = project_on_centerline(scene, coords[:, -1, CENTER])
    return jnp.maximum(end - start, 0.0)


def ego_progress_v1(progress, multiplier, ref_progress, ref_multiplier):
    """v1 EP `[K]`: masked progress over max(masked PDM-Closed, masked candidate) if that max
    exceeds 5 m, else 1 (0 when the candidate's multiplier is 0). Each candidate is scored
    jointly with the PDM-Closed reference only (NAVSIM scores the pair [PDM-Closed, agent])."""
    masked = progress * multiplier
    ref = ref_progress * ref_multiplier
    top = jnp.maximum(masked, ref)
    safe = jnp.where(top > 0, top, 1.0)
    return jnp.where(top > PROGRESS_DISTANCE_THRESHOLD, masked / safe, jnp.where(multiplier == 0.0, 0.0, 1.0))


# --------------------------------------------------------------------------
# TTC
# --------------------------------------------------------------------------


def ttc_events(scene, states, areas, in_intersection, num_start_steps=None):
    """TTC events in NAVSIM's loop order (start step t outer, projection s in (0, 3, 6, 9) inner):
    `active` (projected ego box touches a valid agent while the ego moves >= 5e-3 m/s) and
    `counts` (the overlap is an infraction), each `[E, K, A]` bool."""
    K, T = states.shape[0], states.shape[1]
    A = scene.agent_boxes.shape[1]
    n_obs = scene.agent_boxes.shape[0]
    n_start = T if num_start_steps is None else num_start_steps
    boxes = ego_boxes(states)  # [K, T, 5]
    speed = jnp.hypot(states[..., VX], states[..., VY])
    dxy = jnp.stack([jnp.cos(states[..., HEADING]), jnp.sin(states[..., HEADING])], axis=-1) * speed[..., None]
    flag = areas["multiple_lanes"] | areas["non_drivable"] | in_intersection  # [K, T]
    pairs = np.array([(t, s) for t in range(n_start) for s in TTC_FUTURE_STEPS if t + s < n_obs], np.int32)
    pt, ps = pairs[:, 0], pairs[:, 1]  # event order = NAVSIM's loop order (t outer, s inner)

    ego_c, ego_ax = _box_frame(boxes)  # [K, T, 4, 2], [K, T, 2, 2]
    ag_c, ag_ax = _box_frame(scene.agent_boxes)  # [n_obs, A, 4, 2], [n_obs, A, 2, 2]

    def event(t, s):
        obs = t + s
        shift = dxy[:, t] * (s.astype(jnp.float32) * DT)  # [K, 2]
        ce = ego_c[:, t] + shift[:, None, :]
        overlap = sat_overlap(ce[:, None], ego_ax[:, t, None], ag_c[obs][None], ag_ax[obs][None])
        overlap = overlap & scene.agent_valid[obs][None]
        active = overlap & (speed[:, t] >= STOPPED_SPEED_TTC)[:, None]
        cos = _relative_cos(states[:, t, None, :2], states[:, t, None, HEADING], scene.agent_boxes[obs][None, :, :2])
        counts = (cos > COS_AHEAD) | (flag[:, t][:, None] & ~(cos < COS_BEHIND))
        return active, counts

    return jax.lax.map(lambda ts: event(ts[0], ts[1]), jnp.stack([jnp.asarray(pt), jnp.asarray(ps)], -1))  # [E, K, A]


def time_to_collision(scene, states, areas, in_intersection, num_start_steps=None):
    """TTC `[K]` in {0, 1} (NAVSIM `_calculate_ttc`).

    For start steps t (all T in v1) and projections s in (0, 3, 6, 9) steps, in that order, the ego
    box moved by speed * s * 0.1 s along its heading is tested against the agents at step t + s.
    Skipped while the ego speed < 5e-3 m/s or for an agent on the ignore list. An overlap counts
    (TTC = 0) if the agent's centroid is within 30 deg of the ego heading seen from the rear axle,
    or if the ego is in multiple lanes / off the drivable area / with its rear axle in an
    intersection and the agent is not > 150 deg behind; otherwise the agent is ignored from then on.
    """
    active, counts = ttc_events(scene, states, areas, in_intersection, num_start_steps)
    n_events = active.shape[0]
    # An agent whose first active event does not count is ignored from then on; one whose first
    # active event counts sets TTC = 0 (NAVSIM's sequential ignore list, reduced in event order).
    order = jnp.arange(n_events)[:, None, None]
    big = jnp.int32(n_events + 1)
    first_count = jnp.min(jnp.where(active & counts, order, big), axis=0)
    first_skip = jnp.min(jnp.where(active & ~counts, order, big), axis=0)
    violated = jnp.any(first_count < first_skip, axis=-1)
    return jnp.where(violated, 0.0, 1.0)


# --------------------------------------------------------------------------
# Savitzky-Golay (scipy.signal.savgol_filter, mode="interp")
# --------------------------------------------------------------------------


@functools.lru_cache(maxsize=64)
def savgol_matrix(n: int, window_length: int, polyorder: int, deriv: int = 0, delta: float = 1.0) -> np.ndarray:
    """`[n, n]` float64 matrix S with savgol_filter(x, ...) == S @ x (scipy defaults, mode
    'interp': interior by the convolution coefficients, the first and last window//2 samples
    by the polynomial fitted to the first / last `window_length` samples)."""
    w = window_length
    if w > n:
        raise ValueError(f"savgol: window_length {w} > signal length {n}")
    if polyorder >= w:
        raise ValueError(f"savgol: polyorder {polyorder} must be < window_length {w}")
    half, rem = divmod(w, 2)
    pos = half if rem else half - 0.5
    xs = np.arange(-pos, w - pos, dtype=np.float64)[::-1]  # use="conv"
    Avan = xs[None, :] ** np.arange(polyorder + 1)[:, None]
    rhs = np.zeros(polyorder + 1)
    rhs[deriv] = math.factorial(deriv) / delta**deriv
    coeffs = np.linalg.lstsq(Avan, rhs, rcond=None)[0]  # [w]
    S = np.zeros((n, n))
    for i in range(n):  # y[i] = sum_m c[m] x[i + w//2 - m] (ndimage.convolve1d, mode constant)
        for m in range(w):
            j = i + half - m
            if 0 <= j < n:
                S[i, j] += coeffs[m]
    # edges: polyfit over the first / last window, evaluate the deriv-th derivative
    V = np.arange(w, dtype=np.float64)[:, None] ** np.arange(polyorder + 1)[None, :]  # [w, p+1]
    fit = np.linalg.pinv(V)  # coefficients (ascending powers) = fit @ x_window

    def deriv_row(s):
        row = np.zeros(polyorder + 1)
        for q in range(deriv, polyorder + 1):
            row[q] = math.factorial(q) / math.factorial(q - deriv) * s ** (q - deriv)
        return row / delta**deriv

    for i in range(half):
        S[i] = 0.0
        S[i, :w] = deriv_row(float(i)) @ fit
    for i in range(n - half, n):
        S[i] = 0.0
        S[i, n - w:] = deriv_row(float(i - (n - w))) @ fit
    return S


def savgol(x, window_length: int, polyorder: int, deriv: int = 0, delta: float = 1.0):
    """savgol_filter along the last axis of `x` (jnp); window clipped to the length as NAVSIM does."""
    n = x.shape[-1]
    S = jnp.asarray(savgol_matrix(n, min(window_length, n), polyorder, deriv, float(delta)), x.dtype)
    return jnp.einsum("ij,...j->...i", S, x)


def phase_unwrap(headings):
    """NAVSIM `_phase_unwrap`: subtract 2 pi * cumsum(round(diff / 2 pi))."""
    two_pi = 2.0 * np.pi
    adj = jnp.cumsum(jnp.round(jnp.diff(headings, axis=-1) / two_pi), axis=-1)
    adj = jnp.concatenate([jnp.zeros_like(headings[..., :1]), adj], axis=-1)
    return headings - two_pi * adj


def comfort_signals(states, lon_lat_window=None, accel_window=8, jerk_window=None, yaw_window=5,
                    yaw_accel_poly=3, lon_accel=None, lat_accel=None):
    """The six comfort signals `[K, T]` (NAVSIM pdm_comfort_metrics). v1 defaults: lon / lat
    acceleration window T, jerk = derivative (window T) of the window-8-smoothed acceleration,
    yaw rate / accel window 5 (poly 2 / 3). `lon_accel` / `lat_accel` override the raw
    acceleration signals (v2 HC takes them at the box centre)."""
    T = states.shape[-2]
    lon_lat_window = T if lon_lat_window is None else lon_lat_window
    jerk_window = T if jerk_window is None else jerk_window
    ax = states[..., AX] if lon_accel is None else lon_accel
    ay = states[..., AY] if lat_accel is None else lat_accel
    mag = jnp.hypot(states[..., AX], states[..., AY])
    lon = savgol(ax, lon_lat_window, 2)
    lat = savgol(ay, lon_lat_window, 2)
    jerk_mag = savgol(savgol(mag, accel_window, 2), jerk_window, 2, deriv=1, delta=DT)
    jerk_lon = savgol(savgol(states[..., AX], accel_window, 2), jerk_window, 2, deriv=1, delta=DT)
    heading = phase_unwrap(states[..., HEADING])
    yaw_rate = savgol(heading, yaw_window, 2, deriv=1, delta=DT)
    yaw_accel = savgol(heading, yaw_window, yaw_accel_poly, deriv=2, delta=DT)
    return dict(lon_accel=lon, lat_accel=lat, jerk=jerk_mag, lon_jerk=jerk_lon, yaw_rate=yaw_rate, yaw_accel=yaw_accel)


def comfort_checks(sig):
    """Per-signal bool `[K]` (strict bounds at every step)."""
    return dict(
        lon_accel=jnp.all((sig["lon_accel"] > MIN_LON_ACCEL) & (sig["lon_accel"] < MAX_LON_ACCEL), axis=-1),
        lat_accel=jnp.all(jnp.abs(sig["lat_accel"]) < MAX_ABS_LAT_ACCEL, axis=-1),
        jerk=jnp.all(jnp.abs(sig["jerk"]) < MAX_ABS_MAG_JERK, axis=-1),
        lon_jerk=jnp.all(jnp.abs(sig["lon_jerk"]) < MAX_ABS_LON_JERK, axis=-1),
        yaw_accel=jnp.all(jnp.abs(sig["yaw_accel"]) < MAX_ABS_YAW_ACCEL, axis=-1),
        yaw_rate=jnp.all(jnp.abs(sig["yaw_rate"]) < MAX_ABS_YAW_RATE, axis=-1),
    )


def comfort_v1(states):
    """C `[K]` in {0, 1}: all six v1 comfort checks on the 41 simulated states."""
    checks = comfort_checks(comfort_signals(states))
    ok = functools.reduce(jnp.logical_and, checks.values())
    return jnp.where(ok, 1.0, 0.0)


def pdms_v1(nc, dac, ep, ttc, c):
    """PDMS = NC * DAC * (5 EP + 5 TTC + 2 C) / 12."""
    return nc * dac * (WEIGHT_EP * ep + WEIGHT_TTC * ttc + WEIGHT_C * c) / (WEIGHT_EP + WEIGHT_TTC + WEIGHT_C)
