"""PDM-Closed reference planner in jnp (NAVSIM's metric-cache planner), used to normalise EP.

NAVSIM builds the reference trajectory of every metric cache with PDM-Closed
(`metric_caching/metric_cache_processor.py`, `pdm_planner/abstract_pdm_closed_planner.py`,
`proposal/pdm_generator.py`, `proposal/batch_idm_policy.py`, `observation/pdm_observation.py`).
This module re-implements that planner as pure jnp code:

1. Paths: the route centerline (the scene's PDMPath) and two parallel paths at lateral offsets
   -1 m (right) and +1 m (left) (each vertex moved along its heading + pi/2). Proposal order is
   path-major: [centre x 5 speeds, -1 m x 5, +1 m x 5] (NAVSIM's PDMProposalManager order; ties in
   the final argmax go to the lowest index, as `np.argmax`).
2. Longitudinal IDM policies with target speed = [0.2, 0.4, 0.6, 0.8, 1.0] x the speed limit of the
   starting lane (15 m/s fallback), min gap 1 m, headway 1.5 s, a_max 1.5, d_max 3.0, exponent 10,
   Euler steps of 0.1 s over 40 steps (4 s). The initial IDM state is the rear axle projected onto
   the path, with the ego's longitudinal rear-axle speed; poses are read off the path by linear
   interpolation of (x, y, unwrapped heading) at the IDM progress (clipped to [1e-5, length]).
3. Leading agents (NAVSIM's `_update_leading_agents`), refreshed at even steps only (odd steps copy
   the previous step; step 1 therefore sees an all-zero leading state, which makes the first step
   brake at d_max whenever the ego moves - an official quirk reproduced here):
   the objects of the constant-velocity forecast (agents move along +-heading at their speed, static
   objects and red-light areas stay put) whose polygon intersects the driving corridor (the path
   vertices between the ego's initial progress and that + max target speed x 5 s, buffered by half
   the ego width with square caps), not collided at t = 0, and whose centroid projects ahead of the
   proposal's current progress. The nearest by ego-footprint-to-polygon distance gives
   progress = ego progress + distance and, unless it is a red light, the speed projected on the ego
   heading; with nothing ahead, progress = path length and rear length = ego length / 2. As in NAVSIM
   the leading-state buffer is shared by the five proposals of one path within one refresh, so a
   field not written for one proposal keeps the previous proposal's value.
4. The 15 proposals (41 poses at 10 Hz incl. the projected start pose) are simulated with the same
   LQR + bicycle model as candidates and scored with the same metrics against the forecast
   observation (v1: NC*DAC*(5EP+5TTC+2C)/12; v2: NC*DAC*DDC*TLC*(5EP+5TTC+2LK+2HC)/14 with HC = 1,
   as PDM-Closed passes no ego history); EP is normalised among the 15. The best proposal's IDM
   poses (not its simulated states) are the reference trajectory.

Everything is computed in the ego frame at t = 0 (so float32 suffices even for scenes kilometres
from the map origin); the output `poses` are ego-frame rear-axle poses `[41, 3]`.

Performance (see README_pdm_closed.md, "Speed"): whatever does not depend on the IDM state is
computed before the IDM loop for all 20 refreshes at once; distances use closed forms (rectangle vs
rectangle, rectangle vs compacted polygon edges); loops visit only the valid entries (path segments,
corridor segments, red-light edges, objects, agents) `chunk` at a time, with trip counts that stay
unbatched under `vmap` (`_batch_max`); under `vmap` over scenes the scenes run with `lax.map` on
CPU (`BATCH_MODE`).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import numpy as np

import jax
import jax.numpy as jnp

from resad_jax import geometry as geo
from resad_jax.pdm import metrics as M
from resad_jax.pdm import metrics_v2 as M2
from resad_jax.pdm.constants import (  # noqa: F401  (DT, NUM_POSES, MAP_RADIUS, EGO_*: this module's names too)
    DEFAULT_SPEED_LIMIT,
    DT,
    EGO_FRONT_LENGTH,
    EGO_LENGTH,
    EGO_REAR_AXLE_TO_CENTER,
    EGO_REAR_LENGTH,
    EGO_WIDTH,
    MAP_RADIUS,
    NUM_POSES,
)
from resad_jax.pdm.simulate import simulate_poses

# --- NAVSIM PDM-Closed parameters (metric_cache_processor.py) ---------------------------------------
SPEED_LIMIT_FRACTIONS = (0.2, 0.4, 0.6, 0.8, 1.0)
FALLBACK_TARGET_VELOCITY = DEFAULT_SPEED_LIMIT  # [m/s]
MIN_GAP_TO_LEAD_AGENT = 1.0  # [m]
HEADWAY_TIME = 1.5  # [s]
ACCEL_MAX = 1.5  # [m/s^2]
DECEL_MAX = 3.0  # [m/s^2]
ACCELERATION_EXPONENT = 10
LATERAL_OFFSETS = (0.0, -1.0, 1.0)  # centerline first, then lateral_offsets=[-1.0, 1.0]
TRAJECTORY_POSES = 50  # trajectory_sampling (corridor length uses it)
LEADING_AGENT_UPDATE_RATE = 2
MAX_RED_AREAS = 8  # red-light lane connectors considered by the IDM (red at t = 0, on route)
# loop chunk sizes (padding-independent cost: loops run over the valid entries only)
PROJECT_CHUNK = 32  # path segments per iteration in path_project
CORRIDOR_CHUNK = 16  # corridor segments per iteration in corridor_hits
RED_EDGE_CHUNK = 32  # red-light polygon edges per iteration
AGENT_CHUNK = 8  # objects per iteration (IDM refresh tables; NC / TTC of the proposals)
IDM_UNROLL = 1  # lax.scan unroll of the 20 refresh steps

# --- nuPlan Pacifica (short names of the `constants` values) ----------------------------------------
EGO_FRONT = EGO_FRONT_LENGTH  # rear axle -> front bumper
EGO_REAR = EGO_REAR_LENGTH  # rear axle -> rear bumper
REAR_TO_CENTER = EGO_REAR_AXLE_TO_CENTER


class Obstacles(NamedTuple):
    """PDM-Closed's t = 0 observation, in the ego frame at t = 0.

    boxes: `[N, 5]` box centre (x, y, heading, length, width) at t = 0.
    dxy: `[N, 2]` forecast velocity (m/s) of the polygon (zero for static objects).
    speed: `[N]` speed magnitude (m/s, agents; 0 for static objects).
    is_agent: `[N]` bool (vehicle / pedestrian / bicycle).
    valid: `[N]` bool, observed at t = 0 and within 100 m of the ego centre.
    red_polygons: `[R, V, 2]` red-light areas (on-route lane connectors red at t = 0).
    red_vertex_mask: `[R, V]`; red_valid: `[R]`.
    """

    boxes: jnp.ndarray
    dxy: jnp.ndarray
    speed: jnp.ndarray
    is_agent: jnp.ndarray
    valid: jnp.ndarray
    red_polygons: jnp.ndarray
    red_vertex_mask: jnp.ndarray
    red_valid: jnp.ndarray


# =====================================================================================================
# Small geometry helpers (jnp)
# =====================================================================================================


def box_corners(boxes):
    """`[..., 5]` (x, y, heading, length, width) -> `[..., 4, 2]` FL, RL, RR, FR (`geometry.box_corners`)."""
    return geo.box_corners(boxes, xp=jnp)


def ego_corners(rear_pose):
    """Ego footprint corners `[..., 4, 2]` from rear-axle poses `[..., 3]`."""
    return box_corners(ego_rects(rear_pose))


def _edges(poly, mask):
    """Edges (start, end, valid) of a padded closed polygon/polyline `[..., V, 2]`, valid first
    (`geometry.polygon_edges`)."""
    return (*geo.polygon_edges(poly, mask, xp=jnp), mask)


def _point_segment_dist2(p, a, b):
    return geo.point_segment_d2(p, a, b - a, xp=jnp)


def segment_distance(p1, p2, q1, q2):
    """Distance between segments p1-p2 and q1-q2 (broadcast `[..., 2]`)."""
    d2 = jnp.minimum(
        jnp.minimum(_point_segment_dist2(p1, q1, q2), _point_segment_dist2(p2, q1, q2)),
        jnp.minimum(_point_segment_dist2(q1, p1, p2), _point_segment_dist2(q2, p1, p2)),
    )
    return jnp.where(geo.segments_cross(p1, p2, q1, q2, xp=jnp), 0.0, jnp.sqrt(d2))


def points_in_polygon(points, poly, mask):
    """Even-odd test, points `[..., N, 2]`, polygon `[..., V, 2]` + mask -> `[..., N]`
    (`geometry.points_in_polygon`)."""
    return geo.points_in_polygon(points, poly, mask, xp=jnp)


def polygon_distance(a, mask_a, b, mask_b):
    """Shapely-style distance between two padded polygons (0 if they overlap). `[..., V, 2]`."""
    a1, a2, ma = _edges(a, mask_a)
    b1, b2, mb = _edges(b, mask_b)
    d = segment_distance(a1[..., :, None, :], a2[..., :, None, :], b1[..., None, :, :], b2[..., None, :, :])
    d = jnp.where(ma[..., :, None] & mb[..., None, :], d, jnp.inf)
    dmin = jnp.min(d, axis=(-2, -1))
    inside = points_in_polygon(a[..., :1, :], b, mask_b)[..., 0] | points_in_polygon(b[..., :1, :], a, mask_a)[..., 0]
    return jnp.where(inside, 0.0, dmin)


def polygon_centroid(poly, mask):
    """Area centroid of a padded simple polygon `[..., V, 2]` (vertex mean if degenerate)."""
    a, b, m = _edges(poly, mask)
    cr = jnp.where(m, a[..., 0] * b[..., 1] - b[..., 0] * a[..., 1], 0.0)
    area = 0.5 * jnp.sum(cr, -1)
    cx = jnp.sum((a[..., 0] + b[..., 0]) * cr, -1) / jnp.where(area != 0, 6.0 * area, 1.0)
    cy = jnp.sum((a[..., 1] + b[..., 1]) * cr, -1) / jnp.where(area != 0, 6.0 * area, 1.0)
    n = jnp.maximum(jnp.sum(m, -1), 1)
    mean = jnp.sum(jnp.where(m[..., None], poly, 0.0), -2) / n[..., None]
    return jnp.where((area != 0)[..., None], jnp.stack([cx, cy], -1), mean)


# =====================================================================================================
# Paths (PDMPath)
# =====================================================================================================


class Path(NamedTuple):
    """A padded discrete path: `xyh [P, 3]` (heading unwrapped), `mask [P]`, `progress [P]`
    (cumulative arc length; padded entries repeat the length), `length` scalar."""

    xyh: jnp.ndarray
    mask: jnp.ndarray
    progress: jnp.ndarray
    length: jnp.ndarray


def make_path(xyh, mask, offset=0.0):
    """Parallel path at a lateral `offset` (NAVSIM `parallel_discrete_path`) as a `Path`.

    xyh: `[P, 3]` discrete centerline (valid points first), mask `[P]`.
    """
    n = jnp.sum(mask)
    last = jnp.maximum(n - 1, 0)
    xyh = jnp.where(mask[:, None], xyh, xyh[last])  # pad with the last valid point
    th = xyh[:, 2] + np.pi / 2
    x = xyh[:, 0] + jnp.cos(th) * offset
    y = xyh[:, 1] + jnp.sin(th) * offset
    h = jnp.unwrap(xyh[:, 2])
    seg = jnp.hypot(jnp.diff(x), jnp.diff(y))
    progress = jnp.concatenate([jnp.zeros((1,), x.dtype), jnp.cumsum(seg)])
    return Path(jnp.stack([x, y, h], -1), mask, progress, progress[last])


def path_interpolate(path: Path, distances):
    """(x, y, heading) at `distances` along the path (scipy interp1d on progress, clipped to
    [1e-5, length]); heading normalised to [-pi, pi]."""
    d = jnp.clip(distances, 1e-5, path.length)
    n = jnp.sum(path.mask)
    # interp1d: index of the first progress >= d (searchsorted left), interval (lo, hi].
    # (counting progress < d == searchsorted left on the sorted progress, without a while loop)
    first_ge = jnp.sum(path.progress < d[..., None], axis=-1)
    hi = jnp.clip(first_ge, 1, jnp.maximum(n - 1, 1))
    lo = hi - 1
    p_lo, p_hi = path.progress[lo], path.progress[hi]
    w = (d - p_lo) / jnp.where(p_hi > p_lo, p_hi - p_lo, 1.0)
    v = path.xyh[lo] + w[..., None] * (path.xyh[hi] - path.xyh[lo])
    return v.at[..., 2].set(geo.normalize_angle(v[..., 2], xp=jnp))


def _pad_rows(x, n, value=0):
    """Pads axis 0 of `x` to `n` rows with `value`."""
    if x.shape[0] >= n:
        return x
    pad = jnp.full((n - x.shape[0],) + x.shape[1:], value, x.dtype)
    return jnp.concatenate([x, pad], 0)


def _num_chunks(count, chunk):
    return (count + chunk - 1) // chunk


@jax.custom_batching.custom_vmap
def _batch_max(n):
    """Identity on one scene; under `vmap`, the maximum over the batch, unbatched.

    Trip counts of the chunked loops go through this: a loop whose trip count is batched becomes a
    `while` with a batched predicate, whose counter (and every `dynamic_slice` on it) is batched
    too, i.e. gathers and selects on every carry. With the batch maximum the loop stays a plain
    loop over the padded chunks, and the extra chunks of the scenes that need fewer only hold
    invalid (masked) entries."""
    return n


@_batch_max.def_vmap
def _batch_max_rule(axis_size, in_batched, n):
    (batched,) = in_batched
    return (jnp.max(n) if batched else n), False


def _trips(count, chunk):
    """Loop trip count for `count` valid entries in chunks of `chunk` (batch maximum under vmap)."""
    return _batch_max(_num_chunks(count, chunk))


def path_project(path: Path, points, chunk=None):
    """Shapely `LineString.project`: arc length of the nearest point of the path to `points [..., 2]`.

    The valid segments (valid points first) are visited `chunk` at a time in a loop whose trip count
    is the number of valid segments / chunk, so the padding of the path costs nothing; ties go to
    the first segment, as `argmin` over all of them."""
    a_all, b_all = path.xyh[:-1, :2], path.xyh[1:, :2]
    S = a_all.shape[0]
    chunk = min(PROJECT_CHUNK if chunk is None else chunk, max(S, 1))
    Sp = _num_chunks(S, chunk) * chunk
    a_all, b_all = _pad_rows(a_all, Sp), _pad_rows(b_all, Sp)
    prog_all = _pad_rows(path.progress[:-1], Sp)
    valid_all = _pad_rows(path.mask[1:], Sp, False)
    n_seg = jnp.sum(path.mask[1:])
    p = points[..., None, :]

    def body(c, carry):
        best_d2, best_prog = carry
        sl = lambda x: jax.lax.dynamic_slice_in_dim(x, c * chunk, chunk, 0)
        a, b, prog, valid = sl(a_all), sl(b_all), sl(prog_all), sl(valid_all)
        ab = b - a
        denom = jnp.sum(ab * ab, -1)
        t = jnp.clip(jnp.sum((p - a) * ab, -1) / jnp.where(denom > 0, denom, 1.0), 0.0, 1.0)
        q = a + t[..., None] * ab
        d2 = jnp.where(valid, jnp.sum((p - q) ** 2, -1), jnp.inf)
        k = jnp.argmin(d2, axis=-1)
        dk = jnp.take_along_axis(d2, k[..., None], -1)[..., 0]
        along = jnp.take_along_axis(t * jnp.sqrt(denom), k[..., None], -1)[..., 0]
        better = dk < best_d2
        return jnp.where(better, dk, best_d2), jnp.where(better, prog[k] + along, best_prog)

    init = (jnp.full(points.shape[:-1], jnp.inf, points.dtype), jnp.broadcast_to(path.progress[0], points.shape[:-1]))
    return jax.lax.fori_loop(0, _trips(n_seg, chunk), body, init)[1]


def corridor_polyline(path: Path, start, end):
    """NAVSIM `PDMPath.substring(start, end)`: the path vertices with progress in [start, end]
    when there are at least two, else the exact sub-line (start point, inner vertex, end point).

    Returns points `[P + 2, 2]` compacted (valid first) and their mask.
    """
    start = jnp.clip(start, 0.0, path.length)
    end = jnp.clip(end, 0.0, path.length)
    in_iv = path.mask & (path.progress >= start) & (path.progress <= end)
    fast = jnp.sum(in_iv) > 1
    p_start = path_interpolate(path, start)[:2]
    p_end = path_interpolate(path, end)[:2]
    inner = path.mask & (path.progress > start) & (path.progress < end)
    pts = jnp.concatenate([p_start[None], path.xyh[:, :2], p_end[None]], 0)
    mask = jnp.concatenate([~fast[None], jnp.where(fast, in_iv, inner), ~fast[None]], 0)
    order = jnp.argsort(~mask, stable=True)
    return pts[order], mask[order]


def corridor_rectangles(points, mask, half_width):
    """The buffered corridor (square caps, round joins) as rectangles `[S, 4, 2]` + valid `[S]` and
    joint discs (centres `[S+1, 2]`, valid) of radius `half_width`."""
    n = jnp.sum(mask)
    a, b = points[:-1], points[1:]
    seg_valid = jnp.arange(points.shape[0] - 1) < n - 1
    d = b - a
    ln = jnp.hypot(d[:, 0], d[:, 1])
    u = d / jnp.where(ln > 0, ln, 1.0)[:, None]
    u = jnp.where((ln > 0)[:, None], u, jnp.array([1.0, 0.0], points.dtype))
    first = jnp.arange(a.shape[0]) == 0
    lastseg = jnp.arange(a.shape[0]) == n - 2
    a_ext = a - jnp.where(first[:, None], half_width * u, 0.0)
    b_ext = b + jnp.where(lastseg[:, None], half_width * u, 0.0)
    nrm = jnp.stack([-u[:, 1], u[:, 0]], -1) * half_width
    rect = jnp.stack([b_ext + nrm, a_ext + nrm, a_ext - nrm, b_ext - nrm], 1)
    joint_valid = (jnp.arange(points.shape[0]) > 0) & (jnp.arange(points.shape[0]) < n - 1)
    centre = 0.5 * (a_ext + b_ext)
    rect_box = jnp.concatenate(
        [centre, jnp.arctan2(u[:, 1:2], u[:, 0:1]), jnp.hypot(*(b_ext - a_ext).T)[:, None],
         jnp.full((a.shape[0], 1), 2.0 * half_width, points.dtype)], -1)
    return rect, seg_valid, points, joint_valid, rect_box


def _joints_hit(joints, centre, c, s, boxes, jvalid):
    """Whether the corridor's joint discs (radius EGO_WIDTH / 2, centres `joints [..., J, 2]`,
    `jvalid`) touch boxes of centre `centre [..., 1, 2]`, heading cos / sin `c, s [..., 1]` and
    size `boxes[:, None, 3:5]`: `[...]`."""
    lx, ly = _to_local(joints, centre, c, s)
    d2 = _point_rect_d2(lx, ly, boxes[:, None, 3] / 2, boxes[:, None, 4] / 2)
    return jnp.any((d2 <= (EGO_WIDTH / 2.0) ** 2) & jvalid, -1)


def box_intersects_corridor(boxes, corridor):
    """Whether oriented boxes `[N, 5]` intersect the buffered corridor (rectangles by SAT, joint
    discs by point-to-box distance)."""
    _, rvalid, joints, jvalid, rect_box = corridor
    hit_r = jnp.any(geo.boxes_overlap(boxes[:, None, :], rect_box[None], xp=jnp) & rvalid[None], -1)
    c, s = jnp.cos(boxes[:, 2]), jnp.sin(boxes[:, 2])
    hit_j = _joints_hit(joints[None], boxes[:, None, :2], c[:, None], s[:, None], boxes, jvalid[None])  # [N]
    return hit_r | hit_j



def _sat_projections(ha, ca, rect_box, cb, dxy):
    """Separating-axis projections of moving boxes against rectangles.

    Args: `ha` `[N, 1]` box headings, `ca` `[N, 4, 2]` box corners, `rect_box` `[S, 5]` and its
    corners `cb` `[S, 4, 2]`, `dxy` `[N, 2]` box displacement per unit time.
    Returns `amin, amax, bmin, bmax, vel`, each `[N, S, 4]`: the boxes' and rectangles' extents on
    the 4 candidate axes (both boxes' headings and normals) and the boxes' projected velocity.
    """
    hb = rect_box[None, :, 2]
    ang = jnp.stack(jnp.broadcast_arrays(ha, ha + np.pi / 2, hb, hb + np.pi / 2), -1)  # [N, S, 4]
    axes = jnp.stack([jnp.cos(ang), jnp.sin(ang)], -1)  # [N, S, 4, 2]
    pa = jnp.einsum("ncd,nsjd->nsjc", ca, axes)
    pb = jnp.einsum("scd,nsjd->nsjc", cb, axes)
    vel = jnp.einsum("nd,nsjd->nsj", dxy, axes)
    return pa.min(-1), pa.max(-1), pb.min(-1), pb.max(-1), vel

def _moving_boxes_vs_corridor(boxes, dxy, corridor):
    """Precomputes the SAT test of translating boxes `[N, 5]` (velocity `dxy [N, 2]`, heading
    fixed) against the corridor; returns `hits(delta) -> [N]` for a time offset `delta` (s)."""
    _, rvalid, joints, jvalid, rect_box = corridor
    amin, amax, bmin, bmax, vel = _sat_projections(boxes[:, None, 2], box_corners(boxes), rect_box,
                                                   box_corners(rect_box), dxy)  # [N, S, 4] each
    c, s_ = jnp.cos(boxes[:, 2]), jnp.sin(boxes[:, 2])

    def hits(delta):
        sh = vel * delta
        sep = jnp.any((amax + sh < bmin) | (bmax < amin + sh), -1)  # [N, S]
        hit_r = jnp.any(~sep & rvalid[None], -1)
        centre = boxes[:, None, :2] + dxy[:, None, :] * delta  # [N, 1, 2]
        hit_j = _joints_hit(joints[None], centre, c[:, None], s_[:, None], boxes, jvalid[None])
        return hit_r | hit_j

    return hits


def _capped_segments(points, mask, half_width):
    """Segments `a, b [Q - 1, 2]` of the polyline `points [Q, 2]` (valid first, `mask`) with the
    first and last segment extended by `half_width`, and `seg_valid [Q - 1]`."""
    n = jnp.sum(mask)
    a, b = points[:-1], points[1:]
    seg_valid = jnp.arange(a.shape[0]) < n - 1
    d = b - a
    ln = jnp.hypot(d[:, 0], d[:, 1])
    u = d / jnp.where(ln > 0, ln, 1.0)[:, None]
    first = jnp.arange(a.shape[0]) == 0
    last = jnp.arange(a.shape[0]) == n - 2
    a = a - jnp.where(first[:, None], half_width * u, 0.0)
    b = b + jnp.where(last[:, None], half_width * u, 0.0)
    return a, b, seg_valid


def polygons_near_polyline(poly, pmask, points, mask, half_width):
    """Whether padded polygons `[R, V, 2]` intersect the polyline `points [Q, 2]` (valid first)
    buffered by `half_width` (end segments extended by `half_width`, so the square caps become
    slightly larger rounded ones -- a cheaper stand-in for the exact corridor, used for the
    red-light areas)."""
    a, b, seg_valid = _capped_segments(points, mask, half_width)
    e1, e2, em = _edges(poly, pmask)  # [R, V, 2]
    dist = segment_distance(e1[:, :, None], e2[:, :, None], a[None, None], b[None, None])  # [R, V, S]
    dist = jnp.where(em[:, :, None] & seg_valid[None, None], dist, jnp.inf)
    near = jnp.min(dist, axis=(-2, -1)) <= half_width
    inside = points_in_polygon(points[:1], poly, pmask)[..., 0]
    return near | inside


def intersects_corridor(poly, pmask, corridor):
    """Whether polygons `[..., V, 2]` intersect the buffered corridor."""
    rect, rvalid, joints, jvalid, _ = corridor
    rmask = jnp.ones(rect.shape[:2], bool)
    # polygon vs each rectangle
    dist_r = polygon_distance(poly[..., None, :, :], pmask[..., None, :], rect, rmask)  # [..., S]
    hit_r = jnp.any((dist_r <= 0.0) & rvalid, -1)
    # polygon vs joint discs
    a, b, m = _edges(poly, pmask)
    d2 = _point_segment_dist2(joints[:, None, :], a[..., None, :, :], b[..., None, :, :])  # [..., J, V]
    d2 = jnp.where(m[..., None, :], d2, jnp.inf)
    jin = points_in_polygon(joints, poly, pmask)  # [..., J]
    half_w2 = (EGO_WIDTH / 2.0) ** 2
    hit_j = jnp.any(((jnp.min(d2, -1) <= half_w2) | jin) & jvalid, -1)
    return hit_r | hit_j


# =====================================================================================================
# IDM generator
# =====================================================================================================


def _idm_step(state, lead, target_v):
    """BatchIDMPolicy.propagate: state [..., 2] (progress, v), lead [..., 3] (progress, v, rear len)."""
    x, v = state[..., 0], state[..., 1]
    x_lead, v_lead, l_r = lead[..., 0], lead[..., 1], lead[..., 2]
    s_star = MIN_GAP_TO_LEAD_AGENT + v * HEADWAY_TIME + (v * (v - v_lead)) / (2.0 * np.sqrt(ACCEL_MAX * DECEL_MAX))
    s_alpha = jnp.maximum(x_lead - x - l_r, MIN_GAP_TO_LEAD_AGENT)
    a = ACCEL_MAX * (1.0 - (v / target_v) ** ACCELERATION_EXPONENT - (s_star / s_alpha) ** 2)
    a = jnp.clip(a, -DECEL_MAX, ACCEL_MAX)
    return jnp.stack([x + DT * v, v + DT * a], -1)


def corridor_hits(boxes, dxy, corridor, deltas, chunk=None):
    """Whether translating boxes `[N, 5]` (velocity `dxy [N, 2]`, heading fixed) intersect the
    buffered corridor at each time offset `deltas [D]` (s): `[D, N]` bool.

    The same SAT test (rectangles) and point-to-box test (joint discs) as
    :func:`box_intersects_corridor`, evaluated for all offsets at once; the corridor's valid
    segments (valid first) are visited `chunk` at a time, so its padding costs nothing."""
    _, rvalid, joints, jvalid, rect_box = corridor
    S = rect_box.shape[0]
    chunk = min(CORRIDOR_CHUNK if chunk is None else chunk, S)
    Sp = _num_chunks(S, chunk) * chunk
    rect_box_all = _pad_rows(rect_box, Sp)
    rvalid_all = _pad_rows(rvalid, Sp, False)
    joints_all = _pad_rows(joints[:S], Sp)  # joint i (0 < i < n - 1) is visited with segment i
    jvalid_all = _pad_rows(jvalid[:S], Sp, False)
    n_items = jnp.sum(rvalid)
    ha = boxes[:, None, 2]
    ca = box_corners(boxes)  # [N, 4, 2]
    c, s_ = jnp.cos(boxes[:, 2]), jnp.sin(boxes[:, 2])
    dl = deltas[:, None, None]

    def body(k, hit):
        sl = lambda x: jax.lax.dynamic_slice_in_dim(x, k * chunk, chunk, 0)
        rb, rv, jt, jv = sl(rect_box_all), sl(rvalid_all), sl(joints_all), sl(jvalid_all)
        amin, amax, bmin, bmax, vel = _sat_projections(ha, ca, rb, box_corners(rb), dxy)  # [N, C, 4] each
        sh = vel[None] * deltas[:, None, None, None]  # [D, N, C, 4]
        sep = jnp.any((amax + sh < bmin) | (bmax < amin + sh), -1)  # [D, N, C]
        hit_r = jnp.any(~sep & rv, -1)
        centre = boxes[None, :, None, :2] + dxy[None, :, None, :] * dl[..., None]  # [D, N, 1, 2]
        hit_j = _joints_hit(jt[None, None], centre, c[:, None], s_[:, None], boxes, jv)  # [D, N]
        return hit | hit_r | hit_j

    init = jnp.zeros((deltas.shape[0], boxes.shape[0]), bool)
    return jax.lax.fori_loop(0, _trips(n_items, chunk), body, init)


class Edges(NamedTuple):
    """Compacted polygon edges (valid first): start `a [E, 2]`, end `b [E, 2]`, owner polygon
    `owner [E]` int32, `valid [E]`, and `count` (number of valid edges)."""

    a: jnp.ndarray
    b: jnp.ndarray
    owner: jnp.ndarray
    valid: jnp.ndarray
    count: jnp.ndarray


def compact_edges(poly, pmask, keep, chunk=RED_EDGE_CHUNK):
    """The closed-ring edges of the kept padded polygons `[R, V, 2]` (vertex mask `[R, V]`, `keep
    [R]`) as `Edges`, valid first, padded to a multiple of `chunk`."""
    a, b, m = _edges(poly, pmask)
    R, V = pmask.shape
    m = (m & keep[:, None]).reshape(-1)
    order = jnp.argsort(~m, stable=True)
    E = _num_chunks(R * V, chunk) * chunk
    owner = jnp.broadcast_to(jnp.arange(R, dtype=jnp.int32)[:, None], (R, V)).reshape(-1)
    return Edges(_pad_rows(a.reshape(-1, 2)[order], E), _pad_rows(b.reshape(-1, 2)[order], E),
                 _pad_rows(owner[order], E), _pad_rows(m[order], E, False), jnp.sum(m))


def _edges_min_per_owner(edges: Edges, num_owners, chunk, fn, lead_shape):
    """Runs `fn(a [C, 2], b [C, 2], valid [C]) -> (dist [..., C], crossings [..., C] bool)` over the
    valid edges `chunk` at a time; returns (min dist per owner `[..., R]`, crossing count parity
    per owner `[..., R]` bool)."""
    owners = jnp.arange(num_owners)

    def body(k, carry):
        dmin, par = carry
        sl = lambda x: jax.lax.dynamic_slice_in_dim(x, k * chunk, chunk, 0)
        a, b, own, valid = sl(edges.a), sl(edges.b), sl(edges.owner), sl(edges.valid)
        d, cross = fn(a, b, valid)
        onehot = (own[:, None] == owners[None]) & valid[:, None]  # [C, R]
        dmin = jnp.minimum(dmin, jnp.min(jnp.where(onehot, d[..., None], jnp.inf), -2))
        par = par ^ (jnp.sum(onehot & cross[..., None], -2) % 2 == 1)
        return dmin, par

    init = (jnp.full(lead_shape + (num_owners,), jnp.inf, edges.a.dtype), jnp.zeros(lead_shape + (num_owners,), bool))
    return jax.lax.fori_loop(0, _trips(edges.count, chunk), body, init)


def red_near_corridor(edges: Edges, num_owners, points, mask, half_width, chunk=RED_EDGE_CHUNK):
    """:func:`polygons_near_polyline` for compacted polygon edges: `[R]` bool, whether each owner
    polygon comes within `half_width` of the polyline (end segments extended by `half_width`)."""
    a, b, seg_valid = _capped_segments(points, mask, half_width)

    def fn(e1, e2, valid):
        dist = segment_distance(e1[:, None], e2[:, None], a[None], b[None])  # [C, S]
        dist = jnp.min(jnp.where(seg_valid[None], dist, jnp.inf), -1)
        return dist, jnp.zeros(dist.shape, bool)

    dmin, _ = _edges_min_per_owner(edges, num_owners, chunk, fn, ())
    return dmin <= half_width


def _to_local(pts, centre, c, s):
    d = pts - centre
    return c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]


def _point_rect_d2(lx, ly, hl, hw):
    ex = jnp.maximum(jnp.abs(lx) - hl, 0.0)
    ey = jnp.maximum(jnp.abs(ly) - hw, 0.0)
    return ex * ex + ey * ey


def rect_distance(a, b):
    """Shapely distance between oriented rectangles `[..., 5]` (x, y, heading, length, width),
    broadcast: 0 if they overlap or touch (SAT), else the smallest corner-to-rectangle distance
    (for disjoint convex polygons the nearest points include a vertex of one of them), i.e.
    :func:`polygon_distance` of their corners at a fraction of the cost."""
    ca_, sa_ = jnp.cos(a[..., 2]), jnp.sin(a[..., 2])
    cb_, sb_ = jnp.cos(b[..., 2]), jnp.sin(b[..., 2])
    hla, hwa, hlb, hwb = a[..., 3] / 2, a[..., 4] / 2, b[..., 3] / 2, b[..., 4] / 2
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    # SAT on the 4 box axes (projection radii); touching counts as overlapping
    cc = jnp.abs(ca_ * cb_ + sa_ * sb_)  # |ua . ub| = |va . vb|
    cs = jnp.abs(ca_ * sb_ - sa_ * cb_)  # |ua . vb| = |va . ub|
    sep = (jnp.abs(ca_ * dx + sa_ * dy) > hla + hlb * cc + hwb * cs)
    sep |= (jnp.abs(-sa_ * dx + ca_ * dy) > hwa + hlb * cs + hwb * cc)
    sep |= (jnp.abs(cb_ * dx + sb_ * dy) > hlb + hla * cc + hwa * cs)
    sep |= (jnp.abs(-sb_ * dx + cb_ * dy) > hwb + hla * cs + hwa * cc)
    cor_a, cor_b = box_corners(a), box_corners(b)  # [..., 4, 2]
    lx, ly = _to_local(cor_a, b[..., None, :2], cb_[..., None], sb_[..., None])
    d2 = jnp.min(_point_rect_d2(lx, ly, hlb[..., None], hwb[..., None]), -1)
    lx, ly = _to_local(cor_b, a[..., None, :2], ca_[..., None], sa_[..., None])
    d2 = jnp.minimum(d2, jnp.min(_point_rect_d2(lx, ly, hla[..., None], hwa[..., None]), -1))
    return jnp.where(sep, jnp.sqrt(d2), 0.0)


def rect_polygon_distance(rects, first_corner, edges: Edges, num_owners, chunk=RED_EDGE_CHUNK):
    """Shapely distance between oriented rectangles `rects [K, 5]` and the owner polygons of
    `edges` (`[K, R]`): 0 if a polygon edge meets the rectangle (SAT of segment vs box) or the
    rectangle's `first_corner [K, 2]` lies inside the polygon (even-odd), else the smallest of the
    polygon-vertex-to-rectangle and rectangle-corner-to-edge distances (:func:`polygon_distance`
    of the rectangle's corners and the polygon)."""
    c, s = jnp.cos(rects[:, 2])[:, None], jnp.sin(rects[:, 2])[:, None]
    hl, hw = (rects[:, 3] / 2)[:, None], (rects[:, 4] / 2)[:, None]
    centre = rects[:, None, :2]
    px, py = first_corner[:, None, 0], first_corner[:, None, 1]

    def fn(a, b, valid):
        ax, ay = _to_local(a[None], centre, c, s)  # [K, C]
        bx, by = _to_local(b[None], centre, c, s)
        d2 = _point_rect_d2(ax, ay, hl, hw)  # every vertex starts an edge
        p_a, p_b = jnp.stack([ax, ay], -1), jnp.stack([bx, by], -1)
        for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
            corner = jnp.stack([sx * hl, sy * hw], -1)
            d2 = jnp.minimum(d2, _point_segment_dist2(corner, p_a, p_b))
        sep = (jnp.maximum(ax, bx) < -hl) | (jnp.minimum(ax, bx) > hl)
        sep |= (jnp.maximum(ay, by) < -hw) | (jnp.minimum(ay, by) > hw)
        nx, ny = ay - by, bx - ax  # segment normal
        sep |= jnp.abs(nx * ax + ny * ay) > hl * jnp.abs(nx) + hw * jnp.abs(ny)
        dist = jnp.where(sep, jnp.sqrt(d2), 0.0)
        # even-odd crossing of the first corner's +x ray (as points_in_polygon)
        x1, y1, x2, y2 = a[None, :, 0], a[None, :, 1], b[None, :, 0], b[None, :, 1]
        crosses = (y1 > py) != (y2 > py)
        dyy = jnp.where(y2 - y1 == 0, 1.0, y2 - y1)
        x_at = x1 + (py - y1) * (x2 - x1) / dyy
        return dist, crosses & (px < x_at)

    dmin, inside = _edges_min_per_owner(edges, num_owners, chunk, fn, (rects.shape[0],))
    return jnp.where(inside, 0.0, dmin)


def ego_rects(rear_pose):
    """Ego footprint boxes `[..., 5]` (centre x, y, heading, length, width) from rear-axle poses."""
    return M.ego_boxes(rear_pose)


def _shared_leading_buffer(any_ahead, is_red, progress, v_proj, length):
    """NAVSIM's leading-agent buffer shared by the proposals of one path within one refresh, in
    closed form: for proposal l, progress = its own (or the path length with nothing ahead); speed =
    that of the last proposal j <= l with a non-red leading object (0 if none); rear length =
    ego length / 2 once some proposal j <= l had nothing ahead (else 0). Inputs `[L]` -> `[L, 3]`."""
    L = any_ahead.shape[0]
    idx = jnp.arange(L)
    last_v = jax.lax.cummax(jnp.where(any_ahead & ~is_red, idx, -1), axis=0)
    v = jnp.where(last_v >= 0, v_proj[jnp.maximum(last_v, 0)], 0.0)
    free_seen = jax.lax.cummax((~any_ahead).astype(jnp.int32), axis=0) > 0
    rear = jnp.where(free_seen, EGO_LENGTH / 2.0, 0.0).astype(progress.dtype)
    prog = jnp.where(any_ahead, progress, length)
    return jnp.stack([prog, v.astype(progress.dtype), rear], -1)


def _refresh_tables(path, corridor, obstacles: Obstacles, collided, deltas, chunk=None):
    """Corridor hits (`& valid & ~collided`) and path progress of the objects' centroids at every
    refresh offset `deltas [D]`: `[D, N]` bool and `[D, N]`. Only the objects that can be
    candidates (valid, not collided) are evaluated, `chunk` at a time (they are expected first,
    see :func:`generate_proposals`; the others keep False / 0)."""
    N = obstacles.boxes.shape[0]
    chunk = min(AGENT_CHUNK if chunk is None else chunk, N)
    present = obstacles.valid & ~collided
    Np = _num_chunks(N, chunk) * chunk
    boxes_all = _pad_rows(obstacles.boxes, Np)
    dxy_all = _pad_rows(obstacles.dxy, Np)
    present_all = _pad_rows(present, Np, False)
    D = deltas.shape[0]

    def body(c, carry):
        inter, prog = carry
        sl = lambda x: jax.lax.dynamic_slice_in_dim(x, c * chunk, chunk, 0)
        boxes, dxy, pres = sl(boxes_all), sl(dxy_all), sl(present_all)
        hits = corridor_hits(boxes, dxy, corridor, deltas) & pres[None]  # [D, C]
        centroid = boxes[None, :, :2] + dxy[None] * deltas[:, None, None]  # [D, C, 2]
        pr = path_project(path, centroid)
        return (jax.lax.dynamic_update_slice_in_dim(inter, hits, c * chunk, 1),
                jax.lax.dynamic_update_slice_in_dim(prog, pr, c * chunk, 1))

    init = (jnp.zeros((D, Np), bool), jnp.zeros((D, Np), path.progress.dtype))
    inter, prog = jax.lax.fori_loop(0, _trips(jnp.sum(present), chunk), body, init)
    # an object outside the compacted prefix (not present) is never a candidate
    return inter[:, :N] & present[None], prog[:, :N]


def unroll_path(path: Path, ego_pose, ego_speed, target_velocities, max_target_velocity, obstacles: Obstacles,
                collided, red_edges: Edges = None):
    """Unrolls the 5 IDM policies along one path.

    Everything that does not depend on the IDM state is computed before the (sequential) IDM loop,
    for all 20 leading-agent refreshes at once: the corridor hits of the forecast objects, their
    progress along the path, and the red-light areas near the corridor. The loop body then only
    measures ego-footprint-to-object distances (rectangle vs rectangle in closed form, rectangle vs
    the compacted red-light edges).

    Args:
      path: the `Path` (ego frame).
      ego_pose: `[3]` rear-axle pose (ego frame, so ~0).
      ego_speed: scalar, longitudinal rear-axle speed.
      target_velocities: `[L]`; max_target_velocity: scalar.
      obstacles: `Obstacles`; collided: `[N]` bool (objects overlapping the ego at t = 0).
      red_edges: `compact_edges` of the valid red-light areas (computed here if None).
    Returns:
      poses `[L, 41, 3]`, idm states `[L, 41, 2]`.
    """
    L = target_velocities.shape[0]
    N = obstacles.boxes.shape[0]
    R = obstacles.red_polygons.shape[0]
    if red_edges is None:
        red_edges = compact_edges(obstacles.red_polygons, obstacles.red_vertex_mask, obstacles.red_valid)
    progress0 = path_project(path, ego_pose[:2])
    pose0 = path_interpolate(path, progress0)
    corridor_pts, corridor_mask = corridor_polyline(
        path, progress0, progress0 + jnp.abs(max_target_velocity) * TRAJECTORY_POSES * DT
    )
    corridor = corridor_rectangles(corridor_pts, corridor_mask, EGO_WIDTH / 2.0)

    # --- per refresh (t = 2, 4, ..., 40), independent of the IDM state ---
    n_refresh = NUM_POSES // LEADING_AGENT_UPDATE_RATE
    t_refresh = jnp.arange(1, n_refresh + 1, dtype=jnp.int32) * LEADING_AGENT_UPDATE_RATE
    deltas = (t_refresh // LEADING_AGENT_UPDATE_RATE) * LEADING_AGENT_UPDATE_RATE * DT  # [D] s
    if N > 0:
        inter_all, obj_progress_all = _refresh_tables(path, corridor, obstacles, collided, deltas)  # [D, N]
    else:
        inter_all = jnp.zeros((n_refresh, 0), bool)
        obj_progress_all = jnp.zeros((n_refresh, 0), path.progress.dtype)
    if R > 0:
        near = red_near_corridor(red_edges, R, corridor_pts, corridor_mask, EGO_WIDTH / 2.0)
        inside = points_in_polygon(corridor_pts[:1], obstacles.red_polygons, obstacles.red_vertex_mask)[..., 0]
        red_inter = (near | inside) & obstacles.red_valid
        red_progress = path_project(path, polygon_centroid(obstacles.red_polygons, obstacles.red_vertex_mask))
    else:
        red_inter = jnp.zeros((0,), bool)
        red_progress = jnp.zeros((0,), path.progress.dtype)

    def leading(i, states_prev, idm_prev):
        # forecast observation at refresh i (t = 2i + 2): boxes translated by dxy * delta
        delta = deltas[i]
        inter = inter_all[i]
        obj_progress = obj_progress_all[i]
        ego_prog = idm_prev[:, 0]  # [L]
        ego_r = ego_rects(states_prev)  # [L, 5]
        moved = jnp.concatenate([obstacles.boxes[:, :2] + obstacles.dxy * delta, obstacles.boxes[:, 2:]], -1)
        ahead_b = inter[None] & (obj_progress[None] > ego_prog[:, None])  # [L, N]
        ahead_r = red_inter[None] & (red_progress[None] > ego_prog[:, None])  # [L, R]
        d_b = rect_distance(ego_r[:, None], moved[None])  # [L, N]
        if R > 0:
            d_r = rect_polygon_distance(ego_r, box_corners(ego_r)[:, 0], red_edges, R)  # [L, R]
        else:
            d_r = jnp.zeros((L, 0), d_b.dtype)
        # candidates in NAVSIM order: static + dynamic objects, then red lights
        dist = jnp.concatenate([jnp.where(ahead_b, d_b, jnp.inf), jnp.where(ahead_r, d_r, jnp.inf)], -1)
        any_ahead = jnp.any(ahead_b, -1) | jnp.any(ahead_r, -1)  # [L]
        k = jnp.argmin(dist, -1)
        is_red = k >= N
        kb = jnp.clip(k, 0, max(N - 1, 0))
        if N > 0:
            rel = obstacles.boxes[kb, 2] - states_prev[:, 2]
            v_proj = jnp.where(obstacles.is_agent[kb], obstacles.speed[kb] * jnp.cos(geo.normalize_angle(rel, xp=jnp)), 0.0)
        else:
            v_proj = jnp.zeros((L,), d_b.dtype)
        nearest_d = jnp.take_along_axis(dist, k[:, None], -1)[:, 0]
        return _shared_leading_buffer(any_ahead, is_red, ego_prog + nearest_d, v_proj, path.length)

    idm0 = jnp.broadcast_to(jnp.stack([progress0, ego_speed]), (L, 2))
    states0 = jnp.broadcast_to(pose0, (L, 3))
    lead0 = jnp.zeros((L, 3), idm0.dtype)

    def step(carry, i):
        # steps t = 2i + 1 (odd: keeps the previous leading state; all zeros before the first
        # refresh) and t = 2i + 2 (even: refreshed from the states at t - 1)
        idm_prev, states_prev, lead_prev = carry
        idm1 = _idm_step(idm_prev, lead_prev, target_velocities)
        states1 = path_interpolate(path, idm1[:, 0])
        lead = leading(i, states1, idm1)
        idm2 = _idm_step(idm1, lead, target_velocities)
        states2 = path_interpolate(path, idm2[:, 0])
        return (idm2, states2, lead), (jnp.stack([idm1, idm2]), jnp.stack([states1, states2]))

    _, (idms, states) = jax.lax.scan(step, (idm0, states0, lead0), jnp.arange(n_refresh), unroll=IDM_UNROLL)
    idms = idms.reshape((NUM_POSES,) + idms.shape[2:])
    states = states.reshape((NUM_POSES,) + states.shape[2:])
    poses = jnp.concatenate([states0[None], states], 0).transpose(1, 0, 2)
    idm_all = jnp.concatenate([idm0[None], idms], 0).transpose(1, 0, 2)
    return poses, idm_all


def collided_at_start(obstacles: Obstacles):
    """Objects overlapping the ego footprint at t = 0 (ignored by PDM-Closed afterwards); red-light
    areas count only if the ego lies completely within them. Returns (boxes `[N]`, red `[R]`)."""
    ego_c = ego_corners(jnp.zeros((3,), obstacles.boxes.dtype))
    N = obstacles.boxes.shape[0]
    box_c = box_corners(obstacles.boxes)
    d = polygon_distance(ego_c[None], jnp.ones((1, 4), bool), box_c, jnp.ones((N, 4), bool)) if N > 0 else jnp.zeros((0,))
    boxes_hit = (d <= 0.0) & obstacles.valid
    within = jnp.all(points_in_polygon(ego_c, obstacles.red_polygons, obstacles.red_vertex_mask), -1)
    red_hit = within & obstacles.red_valid
    return boxes_hit, red_hit


def generate_proposals(centerline_xyh, centerline_mask, ego_speed, speed_limit, obstacles: Obstacles):
    """All 15 PDM-Closed proposals (ego frame).

    Args:
      centerline_xyh: `[P, 3]` centerline (x, y, heading) in the ego frame at t = 0, mask `[P]`.
      ego_speed: scalar, rear-axle longitudinal speed (m/s).
      speed_limit: scalar (m/s), NaN -> 15 m/s fallback.
      obstacles: `Obstacles` in the ego frame.
    Returns:
      dict(poses `[15, 41, 3]`, idm `[15, 41, 2]`, collided `[N]`, collided_red `[R]`).
    """
    dtype = centerline_xyh.dtype
    fr = jnp.asarray(SPEED_LIMIT_FRACTIONS, dtype)
    limit = jnp.where(jnp.isfinite(speed_limit), speed_limit, FALLBACK_TARGET_VELOCITY)
    target = fr * limit
    collided, collided_red = collided_at_start(obstacles)
    obs = obstacles._replace(red_valid=obstacles.red_valid & ~collided_red)
    ego_pose = jnp.zeros((3,), dtype)

    red_edges = compact_edges(obs.red_polygons, obs.red_vertex_mask, obs.red_valid)
    # objects that can lead (observed, not overlapping the ego at t = 0) first, in their original
    # order (a stable partition keeps argmin's tie-breaking among them)
    order = jnp.argsort(~(obs.valid & ~collided), stable=True)
    obs_sorted = obs._replace(boxes=obs.boxes[order], dxy=obs.dxy[order], speed=obs.speed[order],
                              is_agent=obs.is_agent[order], valid=obs.valid[order])

    def one_path(off):
        path = make_path(centerline_xyh, centerline_mask, off)
        return unroll_path(path, ego_pose, ego_speed, target, jnp.max(target), obs_sorted, collided[order], red_edges)

    all_poses, all_idm = jax.vmap(one_path)(jnp.asarray(LATERAL_OFFSETS, dtype))
    return dict(
        poses=all_poses.reshape((-1,) + all_poses.shape[2:]),
        idm=all_idm.reshape((-1,) + all_idm.shape[2:]),
        collided=collided,
        collided_red=collided_red,
    )


# =====================================================================================================
# ScoringScene adapters
# =====================================================================================================


def _red_connectors_t0(scene):
    """Lane connectors of the route whose light is red at t = 0: `[L]` bool."""
    return scene.lane_red[:, 0] & scene.lane_valid & scene.lane_on_route & scene.lane_is_connector


def _in_observation_t0(scene):
    """PDM-Closed's observation: objects present at t = 0 whose centre is within 100 m of the ego
    centre (NAVSIM `_get_object_manager`)."""
    ego_centre = jnp.array([REAR_TO_CENTER, 0.0], scene.agent_boxes.dtype)
    d = jnp.hypot(*(scene.agent_boxes[0, :, :2] - ego_centre).T)
    return scene.agent_valid[0] & (d <= MAP_RADIUS)


def obstacles_from_scene(scene) -> Obstacles:
    """The constant-velocity forecast inputs of PDM-Closed from a `ScoringScene` (ego frame).

    Agents (vehicle / pedestrian / bicycle) move at their t = 0 speed along their heading, or
    against it when their velocity points backwards (NAVSIM `PDMObjectManager.add_object`); static
    objects stay put. Red-light areas: on-route lane connectors red at t = 0.
    """
    boxes = scene.agent_boxes[0]
    vel = scene.agent_velocity[0]
    speed = jnp.hypot(vel[:, 0], vel[:, 1])
    vel_angle = jnp.arctan2(vel[:, 1], vel[:, 0])
    forward = jnp.abs(geo.normalize_angle(boxes[:, 2] - vel_angle, xp=jnp)) < np.pi / 2
    th = jnp.where(forward, boxes[:, 2], geo.normalize_angle(boxes[:, 2] + np.pi, xp=jnp))
    is_agent = scene.agent_is_agent
    red = _red_connectors_t0(scene)
    R = min(MAX_RED_AREAS, red.shape[0])
    _, red_idx = jax.lax.top_k(red.astype(jnp.float32), R)  # the red ones first (lowest index on ties)
    dxy = jnp.where(is_agent[:, None], jnp.stack([jnp.cos(th) * speed, jnp.sin(th) * speed], -1), 0.0)
    return Obstacles(
        boxes=boxes,
        dxy=dxy,
        speed=jnp.where(is_agent, speed, 0.0),
        is_agent=is_agent,
        valid=_in_observation_t0(scene),
        red_polygons=scene.lane_polygons[red_idx],
        red_vertex_mask=scene.lane_vertex_mask[red_idx],
        red_valid=red[red_idx],
    )


def forecast_scene(scene, collided=None):
    """A copy of `scene` whose observation is PDM-Closed's forecast (what its scorer sees).

    At 10 Hz step t the objects sit at their t = 0 box moved by dxy * 0.2 * floor(t / 2) s (NAVSIM
    keeps one forecast map per 0.2 s, `observation_sample_res=2`); objects outside the 100 m radius
    or overlapping the ego at t = 0 (`collided`, ignored by PDM-Closed's NC / TTC) are dropped; red
    lights keep their t = 0 state over the horizon. Velocities / first-observed states are the
    t = 0 ones.
    """
    obs = obstacles_from_scene(scene)
    T = scene.agent_boxes.shape[0]
    t = jnp.arange(T)
    delta = (t // LEADING_AGENT_UPDATE_RATE) * LEADING_AGENT_UPDATE_RATE * DT  # [T]
    xy = obs.boxes[None, :, :2] + delta[:, None, None] * obs.dxy[None]
    boxes = jnp.broadcast_to(obs.boxes, (T,) + obs.boxes.shape).at[..., :2].set(xy)
    valid = obs.valid if collided is None else obs.valid & ~collided
    vel0 = scene.agent_velocity[0]
    return dataclasses.replace(
        scene,
        agent_boxes=boxes,
        agent_velocity=jnp.broadcast_to(vel0, (T,) + vel0.shape),
        agent_valid=jnp.broadcast_to(valid, (T,) + valid.shape),
        agent_first_velocity=vel0,
        agent_first_heading=obs.boxes[:, 2],
        agent_exists=valid,
        agent_overlaps_ego_at_start=jnp.zeros_like(valid),
        lane_red=jnp.broadcast_to(_red_connectors_t0(scene)[:, None], scene.lane_red.shape),
    )


def proposals_from_scene(scene):
    """The 15 IDM proposals of a `ScoringScene`: dict(poses `[15, 41, 3]` ego frame, idm, collided)."""
    return generate_proposals(
        scene.centerline, scene.centerline_mask, scene.ego_state[3], scene.speed_limit, obstacles_from_scene(scene)
    )


# =====================================================================================================
# Scoring the proposals and picking the best (PDMScorer inside PDM-Closed)
# =====================================================================================================


_AGENT_TIME_FIELDS = ("agent_boxes", "agent_velocity", "agent_valid")  # [T, A, ...]
_AGENT_FIELDS = ("agent_type", "agent_is_agent", "agent_first_velocity", "agent_first_heading", "agent_exists",
                 "agent_overlaps_ego_at_start")  # [A, ...]


def _agent_subscene(scene, idx, keep):
    """`scene` restricted to the agents `idx [C]` (those with `keep [C]` False become invalid)."""
    upd = {}
    for f in dataclasses.fields(scene):
        if not f.name.startswith("agent_"):
            continue
        x = getattr(scene, f.name)
        if f.name in _AGENT_TIME_FIELDS:
            upd[f.name] = x[:, idx]
        elif f.name in _AGENT_FIELDS:
            upd[f.name] = x[idx]
        else:
            raise ValueError(f"ScoringScene.{f.name}: unknown agent field (add it to pdm_closed._AGENT_FIELDS)")
    upd["agent_valid"] = upd["agent_valid"] & keep[None]
    upd["agent_exists"] = upd["agent_exists"] & keep
    return dataclasses.replace(scene, **upd)


def agent_chunked_min(scene, present, fn, init_shape, chunk=AGENT_CHUNK):
    """min over agent chunks of `fn(subscene) -> [K]`, for agent-separable metrics whose value is
    a min over agents (NC) or 1 - any over agents (TTC). The agents with `present [A]` are
    compacted to the front and visited `chunk` at a time, so a scene's agent padding (and every
    agent absent from PDM-Closed's observation) costs nothing; an empty chunk scores 1."""
    A = present.shape[0]
    if A == 0:
        return fn(scene)
    chunk = min(chunk, A)
    Ap = _num_chunks(A, chunk) * chunk
    order = jnp.argsort(~present, stable=True).astype(jnp.int32)
    idx_all = _pad_rows(order, Ap, 0)
    keep_all = _pad_rows(present[order], Ap, False)

    def body(c, acc):
        idx = jax.lax.dynamic_slice_in_dim(idx_all, c * chunk, chunk, 0)
        keep = jax.lax.dynamic_slice_in_dim(keep_all, c * chunk, chunk, 0)
        return jnp.minimum(acc, fn(_agent_subscene(scene, idx, keep)))

    return jax.lax.fori_loop(0, _trips(jnp.sum(present), chunk), body, jnp.ones(init_shape, jnp.float32))


def traffic_light_compliance_fast(scene, states):
    """TLC `[K]` of `metrics_v2.traffic_light_compliance` for PDM-Closed's forecast scene, whose
    red lights are constant over the horizon: the ego box touches (distance 0 to) one of the
    `MAX_RED_LANES` red lane polygons at some step. The red polygons' edges are compacted, so
    the cost scales with the red edges present, not the padding."""
    K, T = states.shape[0], states.shape[1]
    red = scene.lane_red[:, :T] & scene.lane_valid[:, None]
    R = min(M2.MAX_RED_LANES, red.shape[0])
    if R == 0:
        return jnp.ones((K,), jnp.float32)
    _, idx = jax.lax.top_k(jnp.sum(red, axis=1).astype(jnp.float32), R)
    red_any = jnp.any(red[idx], axis=1)  # [R]; forecast: red at every step or never
    edges = compact_edges(scene.lane_polygons[idx], scene.lane_vertex_mask[idx], red_any)
    rects = ego_rects(states[..., :3]).reshape(K * T, 5)
    d = rect_polygon_distance(rects, box_corners(rects)[:, 0], edges, R)  # [K T, R]
    hit = jnp.any((d <= 0.0) & red_any[None], axis=-1).reshape(K, T)
    return jnp.where(jnp.any(hit, axis=-1), 0.0, 1.0)


def centerline_distance_chunked(scene, points, chunk=None):
    """`metrics_v2.centerline_distance` (distance of `points [..., 2]` to the centerline polyline),
    visiting the valid centerline segments `chunk` at a time (padding-independent cost), its trip
    count the batch maximum under vmap (`_trips`; metrics_v2's loop has a batched trip count there).
    PDM-Closed's distance for :func:`metrics_v2.lane_keeping`."""
    cl = scene.centerline[:, :2]
    a_all, b_all = cl[:-1], cl[1:]
    S = a_all.shape[0]
    chunk = min(PROJECT_CHUNK if chunk is None else chunk, max(S, 1))
    Sp = _num_chunks(S, chunk) * chunk
    a_all, b_all = _pad_rows(a_all, Sp), _pad_rows(b_all, Sp)
    valid_all = _pad_rows(scene.centerline_mask[1:], Sp, False)
    p = points[..., None, :]

    def body(c, best):
        sl = lambda x: jax.lax.dynamic_slice_in_dim(x, c * chunk, chunk, 0)
        a, b, valid = sl(a_all), sl(b_all), sl(valid_all)
        d2 = geo.point_segment_d2(p, a, b - a, xp=jnp)
        return jnp.minimum(best, jnp.min(jnp.where(valid, d2, jnp.inf), -1))

    init = jnp.full(points.shape[:-1], jnp.inf, points.dtype)
    return jnp.sqrt(jax.lax.fori_loop(0, _trips(jnp.sum(scene.centerline_mask[1:]), chunk), body, init))


def score_proposals(scene, poses, version="v1"):
    """Scores PDM-Closed proposals as its own PDMScorer does (against `scene`'s observation).

    Same values as :func:`score_proposals_reference` (the plain `metrics` / `metrics_v2` calls), with
    PDM-Closed-specific shortcuts: NC and TTC are evaluated over the observed agents only (agent
    chunks, see :func:`agent_chunked_min`), TLC over the compacted red-light edges (the forecast's
    lights are constant), LK's centerline distance in batch-maximum chunks, and both intersection tests (rear axle, box
    centre) in the same point-in-polygon pass as the ego areas (`metrics.ego_areas(rear_axle=)`).

    Args:
      scene: the scene to score against (PDM-Closed uses `forecast_scene(scene, collided)`).
      poses: `[K, 41, 3]` proposal poses (ego frame).
      version: "v1" (NC*DAC*(5EP+5TTC+2C)/12) or "v2" (NC*DAC*DDC*TLC*(5EP+5TTC+2LK+2HC)/14,
        HC = 1: PDM-Closed passes no human history; EC is not part of the proposal score).
    Returns:
      dict of `[K]` arrays (sub-metrics and `score`) and `states` `[K, 41, 11]`.
    """
    if version not in ("v1", "v2"):
        raise ValueError(f"version: expected 'v1' or 'v2', got {version!r}")
    states = simulate_poses(poses, scene.ego_state)
    K = states.shape[0]
    coords = M.ego_coords(states)
    areas = M.ego_areas(scene, coords, rear_axle=states[..., :2])  # + both intersection tests, one pass
    present = jnp.any(scene.agent_valid, axis=0)
    nc = agent_chunked_min(scene, present, lambda s: M.no_at_fault_collision(s, states, coords, areas), (K,))
    dac = M.drivable_area_compliance(areas)
    progress = M.raw_progress(scene, coords)
    rear_in_isec, centre_in_isec = areas["rear_in_intersection"], areas["centre_in_intersection"]
    out = dict(nc=nc, dac=dac, states=states, progress=progress)
    if version == "v1":
        multiplier = nc * dac
        ttc = agent_chunked_min(scene, present, lambda s: M.time_to_collision(s, states, areas, rear_in_isec), (K,))
        c = M.comfort_v1(states)
        out.update(ttc=ttc, c=c)
    else:
        ddc = M.driving_direction_compliance(coords, areas, centre_in_isec)
        tlc = traffic_light_compliance_fast(scene, states)
        multiplier = nc * dac * ddc * tlc
        ttc = agent_chunked_min(
            scene, present,
            lambda s: M.time_to_collision(s, states, areas, rear_in_isec, num_start_steps=M2.TTC_START_STEPS), (K,))
        lk = M2.lane_keeping(scene, coords, centre_in_isec, distance=centerline_distance_chunked)
        out.update(ddc=ddc, tlc=tlc, ttc=ttc, lk=lk, hc=jnp.ones_like(nc))
    return _aggregate(out, multiplier, version)


def _aggregate(out, multiplier, version):
    """EP normalised among the proposals (PDMScorer._aggregate_scores) and the proposal score."""
    masked = out["progress"] * multiplier
    top = jnp.max(masked)
    ep = jnp.where(top > 5.0, masked / jnp.where(top > 0, top, 1.0), jnp.where(multiplier == 0.0, 0.0, 1.0))
    out["ep"] = ep
    if version == "v1":
        score = multiplier * (5.0 * ep + 5.0 * out["ttc"] + 2.0 * out["c"]) / 12.0
    else:
        score = multiplier * (5.0 * ep + 5.0 * out["ttc"] + 2.0 * out["lk"] + 2.0 * out["hc"]) / 14.0
    out["score"] = score
    return out


def score_proposals_reference(scene, poses, version="v1"):
    """:func:`score_proposals` with the plain `metrics` / `metrics_v2` functions (tests)."""
    states = simulate_poses(poses, scene.ego_state)
    coords = M.ego_coords(states)
    areas = M.ego_areas(scene, coords, rear_axle=states[..., :2])
    nc = M.no_at_fault_collision(scene, states, coords, areas)
    dac = M.drivable_area_compliance(areas)
    progress = M.raw_progress(scene, coords)
    rear_in_isec = areas["rear_in_intersection"]
    out = dict(nc=nc, dac=dac, states=states, progress=progress)
    if version == "v1":
        multiplier = nc * dac
        ttc = M.time_to_collision(scene, states, areas, rear_in_isec)
        c = M.comfort_v1(states)
        out.update(ttc=ttc, c=c)
    elif version == "v2":
        centre_in_isec = areas["centre_in_intersection"]
        ddc = M.driving_direction_compliance(coords, areas, centre_in_isec)
        tlc = M2.traffic_light_compliance(scene, coords)
        multiplier = nc * dac * ddc * tlc
        ttc = M.time_to_collision(scene, states, areas, rear_in_isec, num_start_steps=M2.TTC_START_STEPS)
        lk = M2.lane_keeping(scene, coords, centre_in_isec)
        out.update(ddc=ddc, tlc=tlc, ttc=ttc, lk=lk, hc=jnp.ones_like(nc))
    else:
        raise ValueError(f"version: expected 'v1' or 'v2', got {version!r}")
    return _aggregate(out, multiplier, version)


def _pdm_closed_one(scene, version):
    gen = proposals_from_scene(scene)
    fscene = forecast_scene(scene, gen["collided"])
    scored = score_proposals(fscene, gen["poses"], version)
    idx = jnp.argmax(scored["score"])
    return dict(poses=gen["poses"][idx], index=idx, scores=scored["score"], proposals=gen["poses"])


BATCH_MODE = "auto"  # pdm_closed under jax.vmap: "map" (lax.map over the scenes), "vmap", or "auto" (map on CPU)


def _batch_mode():
    if BATCH_MODE not in ("auto", "map", "vmap"):
        raise ValueError(f"pdm_closed.BATCH_MODE: expected 'auto', 'map' or 'vmap', got {BATCH_MODE!r}")
    if BATCH_MODE != "auto":
        return BATCH_MODE
    return "map" if jax.default_backend() == "cpu" else "vmap"


@functools.lru_cache(maxsize=None)
def _pdm_closed_fn(version):
    @jax.custom_batching.custom_vmap
    def run(scene):
        return _pdm_closed_one(scene, version)

    @run.def_vmap
    def run_batched(axis_size, in_batched, scene):
        (batched,) = in_batched
        scene = jax.tree.map(lambda x, b: x if b else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x)), scene, batched)
        if _batch_mode() == "map":
            out = jax.lax.map(lambda s: _pdm_closed_one(s, version), scene)
        else:
            out = jax.vmap(lambda s: _pdm_closed_one(s, version))(scene)
        return out, jax.tree.map(lambda _: True, out)

    return run


def pdm_closed(scene, version="v1"):
    """Runs PDM-Closed on a `ScoringScene` (jit-able, vmappable over scenes).

    Gradients do not flow through it (the inputs pass through `stop_gradient`).
    Under `jax.vmap` over scenes, the scenes are run one after the other (`lax.map`) on CPU and
    vmapped on other backends (`BATCH_MODE`): PDM-Closed's loops have data-dependent trip counts (the
    valid agents, path segments, red-light edges of each scene), which a CPU runs fastest per scene;
    a vmapped loop runs every scene for the largest count, for no parallel gain on a CPU.

    Returns:
      dict(poses `[41, 3]` ego-frame rear-axle poses at t = 0 ... 4 s of the best proposal (its IDM
      poses, pose 0 = the ego projected on the chosen path), index `[]` int (0-4 centerline, 5-9
      -1 m, 10-14 +1 m; speed fraction 0.2 ... 1.0 within each), scores `[15]`,
      proposals `[15, 41, 3]`).
    """
    if version not in ("v1", "v2"):
        raise ValueError(f"version: expected 'v1' or 'v2', got {version!r}")
    # a reference, not differentiated (argmax; loops with data-dependent trip counts): constants
    # under jax.grad / jvp
    return _pdm_closed_fn(version)(jax.lax.stop_gradient(scene))


def pdm_closed_poses(scene, version="v1"):
    """The hook for `score.reference_states`: PDM-Closed's 41 ego-frame poses `[41, 3]` (t = 0 ... 4 s,
    10 Hz). Simulate them with `simulate.simulate_poses(poses, scene.ego_state)` as proposal 0."""
    return pdm_closed(scene, version)["poses"]
