"""NAVSIM v2.2 EPDMS sub-metrics in jnp (their aggregate, `score_v2`, is in `resad_jax.pdm.score`).

Built on the v1 helpers of :mod:`resad_jax.pdm.metrics` (ego footprint, ego areas, NC, DAC, DDC,
TTC, progress, Savitzky-Golay matrices) and :mod:`resad_jax.pdm.simulate`. Inputs are simulated
states `[K, 41, 11]` (NAVSIM `StateIndex` layout, ego frame at t = 0) and a `ScoringScene` built
with `version="v2"`. Definitions (NAVSIM v2.2 `pdm_scorer.py`, `pdm_comfort_metrics.py`,
`evaluate/pdm_score.py`, `run_pdm_score_one_stage.py`):

* DDC (multiplier {0, 0.5, 1}): v1's driving-direction compliance, with steps whose box centre is
  inside an INTERSECTION polygon contributing no distance.
* TLC (multiplier {0, 1}): 0 if the ego box touches a red-light area (on-route lane connector whose
  light is red at that step) at any of the 41 steps.
* EP: raw progress / max(masked progress of PDM-Closed, masked progress of the candidate), clipped
  to [0, 1], if that max exceeds 5 m, else 1 (the numerator is *not* masked in v2).
* TTC: v1's TTC over start steps 0 ... 31 only (the v2 observation ends at 4 s).
* LK (weight 2): 0 once the box centre has been > 0.5 m from the centerline for 20 consecutive
  steps (2 s); steps with the centre inside an intersection are skipped without resetting the count.
* HC (weight 2): the six comfort bounds on [ego history t = -1.5 ... -0.2 s (14 states at 10 Hz) +
  the 41 simulated states], treated as evenly spaced at 0.1 s; lon / lat acceleration at the box
  centre (nuPlan's `get_acceleration_shifted`: a_x + d (w^2 + w_dot), a_y unchanged, d = 1.461 m),
  SG window 8; jerk: window-8-smoothed acceleration differentiated with window 15 (magnitude jerk on
  the rear-axle acceleration magnitude, lon jerk on the centre one); yaw rate / accel window 5
  (poly 2 / poly 3).
* EC (weight 2): two-frame extended comfort between the current simulation without its last 5
  steps and the previous frame's simulation (same model, 0.5 s earlier, simulated from
  `previous_ego`) without its first 5 steps: RMS differences of acceleration magnitude (window 8),
  jerk magnitude (8 / 15), yaw rate (5, poly 2) and yaw acceleration (5, **poly 2**) must be
  <= 0.7 m/s^2, 0.5 m/s^3, 0.1 rad/s, 0.1 rad/s^2. NaN without a previous frame.
* Human filter (original scenes, `scene.has_human`): the logged human trajectory is simulated and
  scored alone; every one of NC, DAC, DDC, TLC, TTC, LK on which it scores 0 is set to 1 for all
  candidates (its EP and HC are always 1). EP is normalised before the filter (as the scorer
  does); the products and the weighted sum are recomputed after it.
* EPDMS = NC DAC DDC TLC (5 EP + 5 TTC + 2 LK + 2 HC + 2 EC) / 16, or with EC and its weight
  dropped (/ 14) where EC is NaN, as NAVSIM's one-stage evaluation. (The ResAD paper writes a
  variant with weights / 22 including v1's C; NAVSIM's code defines the benchmark.)

Deviations: float32 and no 8-decimal rounding of the comfort signals (below float32 resolution);
shapely boundary cases (a corner exactly on an edge) may fall either way.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from resad_jax import geometry as geo
from resad_jax.pdm import deprecation
from resad_jax.pdm import metrics as M
from resad_jax.pdm.constants import ANG_ACC, ANG_VEL, AREA_INTERSECTION, AX, AY, DT, EGO_REAR_AXLE_TO_CENTER, HEADING
from resad_jax.pdm.simulate import simulate_trajectories

TTC_START_STEPS = 32  # range(40 - 9 + 1)
LK_DEVIATION_LIMIT = 0.5  # [m]
LK_STEPS = 20  # ceil(2.0 s / 0.1 s)
HISTORY_STEPS = 14  # t = -1.5 ... -0.2 s
EC_SHIFT = 5  # 0.5 s between frames
EC_ACCEL, EC_JERK, EC_YAW_RATE, EC_YAW_ACCEL = 0.7, 0.5, 0.1, 0.1
MAX_RED_LANES = 16  # red-light areas tested per scene (the most often red on-route connectors)
WEIGHTS = dict(ep=5.0, ttc=5.0, lk=2.0, hc=2.0, ec=2.0)
V2_KEYS = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc", "ec", "epdms")
FILTERED = ("nc", "dac", "ddc", "tlc", "ttc", "lk")


# --------------------------------------------------------------------------
# Map-based metrics
# --------------------------------------------------------------------------


def centre_in_intersection(scene, coords):
    """`[K, T]` bool: the ego box centre lies in an INTERSECTION polygon."""
    return M.points_in_intersection(scene, coords[..., M.CENTER, :])


def centre_in_intersection_dense(scene, coords):
    """Reference of :func:`centre_in_intersection` (dense ray casting on the padded polygons; tests)."""
    pts = coords[..., M.CENTER : M.CENTER + 1, :]  # [K, T, 1, 2]
    inside = M.points_in_polygons(
        pts, scene.area_polygons, scene.area_vertex_mask, scene.area_valid & (scene.area_kind == AREA_INTERSECTION)
    )
    return jnp.any(inside[..., 0, :], axis=-1)


def _box_touches_polygon(corners, poly, vmask):
    """Ego boxes `[..., 4, 2]` vs one padded polygon `[V, 2]` -> `[...]` bool (overlap or touch)."""
    corners_in = geo.points_in_polygon(corners, poly, vmask)  # [..., 4]
    # polygon vertices inside the box (box is convex: all edge cross products >= 0, CCW corners)
    a = corners
    b = jnp.roll(corners, -1, axis=-2)
    e = b - a  # [..., 4, 2]
    d = poly[(None,) * (corners.ndim - 2) + (slice(None), None, slice(None))] - a[..., None, :, :]  # [..., V, 4, 2]
    cross = e[..., None, :, 0] * d[..., 1] - e[..., None, :, 1] * d[..., 0]
    vert_in = jnp.all(cross >= 0, axis=-1) & vmask
    # edge crossings
    p2 = geo.polygon_edges(poly, vmask, xp=jnp)[1]
    hit = geo.segments_intersect(a[..., :, None, :], b[..., :, None, :], poly, p2) & vmask
    return jnp.any(corners_in, -1) | jnp.any(vert_in, -1) | jnp.any(hit, axis=(-2, -1))


TLC_MARGIN = 0.05  # [m] bounding boxes are grown by this before the pair prefilter
TLC_CHUNK = 16  # (ego box, red lane) pairs per loop iteration


def _red_lanes(scene, T):
    """Red-light areas tested per step: `red [L, T]` restricted to the `MAX_RED_LANES` lanes that are
    red most often (`top [L]` bool)."""
    red = scene.lane_red[:, :T] & scene.lane_valid[:, None]  # [L, T]
    n_red = jnp.sum(red, axis=1)
    R = min(MAX_RED_LANES, red.shape[0])
    _, idx = jax.lax.top_k(n_red.astype(jnp.float32), R)
    return red, idx


def traffic_light_compliance_dense(scene, coords):
    """Reference of :func:`traffic_light_compliance` (every box vs every tested red lane; tests)."""
    T = coords.shape[1]
    red, idx = _red_lanes(scene, T)
    corners = coords[..., M.CORNERS, :]  # [K, T, 4, 2]

    def one(i):
        touch = _box_touches_polygon(corners, scene.lane_polygons[i], scene.lane_vertex_mask[i])  # [K, T]
        return jnp.any(touch & red[i][None, :], axis=-1)

    hit = jnp.any(jax.vmap(one)(idx), axis=0)
    return jnp.where(hit, 0.0, 1.0)


def traffic_light_compliance(scene, coords):
    """TLC `[K]`: 0 if the ego box touches a red-light area at any step (t = 0 ... T-1).

    Red-light areas are the lane polygons with `scene.lane_red[:, t]`; only the `MAX_RED_LANES`
    lanes that are red most often are tested (all of them in any realistic scene). Only the
    (box, red lane) pairs whose bounding boxes (grown by TLC_MARGIN) meet at a red step are tested
    exactly (touching needs intersecting boxes); same result as :func:`traffic_light_compliance_dense`."""
    K, T = coords.shape[0], coords.shape[1]
    red, idx = _red_lanes(scene, T)
    R = idx.shape[0]
    corners = coords[..., M.CORNERS, :]  # [K, T, 4, 2]
    blo, bhi = jnp.min(corners, axis=-2), jnp.max(corners, axis=-2)  # [K, T, 2]
    big = jnp.float32(3e38)
    vm = scene.lane_vertex_mask[idx][..., None]  # [R, V, 1]
    polys = scene.lane_polygons[idx]  # [R, V, 2]
    plo = jnp.min(jnp.where(vm, polys, big), axis=1)  # [R, 2]
    phi = jnp.max(jnp.where(vm, polys, -big), axis=1)
    meet = (jnp.all(blo[:, :, None] <= phi[None, None] + TLC_MARGIN, axis=-1)
            & jnp.all(bhi[:, :, None] >= plo[None, None] - TLC_MARGIN, axis=-1))  # [K, T, R]
    cand = meet & red[idx].T[None]  # [K, T, R]

    ego = dict(corners=corners.reshape(K * T, 4, 2))  # rows: boxes
    lane = dict(poly=polys, vmask=scene.lane_vertex_mask[idx])  # rows: the tested red lanes
    free = M.pair_min(_tlc_pair, cand.reshape(K * T, R), ego, lane, chunk=TLC_CHUNK)  # [K * T]
    return jnp.min(free.reshape(K, T), axis=1)


def _tlc_pair(e, g):
    """1 - touch of (ego box, red lane) pairs: e leaves `[C, 4, 2]`, g leaves `[C, V, ...]`."""
    touch = jax.vmap(_box_touches_polygon)(e["corners"], g["poly"], g["vmask"])
    return jnp.where(touch, 0.0, 1.0)


CL_CHUNK = 16  # centerline segments per loop iteration


def centerline_distance_dense(scene, points):
    """Reference of :func:`centerline_distance` (every padded segment; tests)."""
    cl = scene.centerline[:, :2]
    a, b = cl[:-1], cl[1:]
    ab = b - a
    L2 = jnp.sum(ab * ab, axis=-1)
    d2 = geo.point_segment_d2(points[..., None, :], a, ab, L2, xp=jnp)
    d2 = jnp.where(scene.centerline_mask[1:], d2, jnp.inf)
    return jnp.sqrt(jnp.min(d2, axis=-1))


def centerline_distance(scene, points):
    """Distance of `points [..., 2]` to the centerline polyline (shapely `distance`). The segments
    are visited CL_CHUNK at a time up to the last valid one (the padding is skipped); the minimum
    is the same as over all of them (:func:`centerline_distance_dense`)."""
    cl = scene.centerline[:, :2]
    a, b = cl[:-1], cl[1:]
    ab = b - a
    L2 = jnp.sum(ab * ab, axis=-1)
    valid = scene.centerline_mask[1:]
    n_seg = a.shape[0]
    chunk = min(CL_CHUNK, n_seg)
    used = jnp.max(jnp.where(valid, jnp.arange(1, n_seg + 1), 0))
    lead = points.shape[:-1]
    p = points.reshape(-1, 1, 2)

    def body(c, best):
        start = jnp.minimum(c * chunk, n_seg - chunk)
        keep = jax.lax.dynamic_slice_in_dim(valid, start, chunk) & (start + jnp.arange(chunk) >= c * chunk)
        sl = lambda x: jax.lax.dynamic_slice_in_dim(x, start, chunk)
        d2 = geo.point_segment_d2(p, sl(a), sl(ab), sl(L2), xp=jnp)
        return jnp.minimum(best, jnp.min(jnp.where(keep, d2, jnp.inf), axis=-1))

    best = jax.lax.fori_loop(0, (used + chunk - 1) // chunk, body, jnp.full(p.shape[:1], jnp.inf, p.dtype))
    return jnp.sqrt(best).reshape(lead)


def lane_keeping(scene, coords, in_intersection, distance=None):
    """LK `[K]`: 0 once the centre is > 0.5 m off the centerline for 20 consecutive
    non-intersection steps (intersection steps neither count nor reset). `distance(scene, points)`
    is the centerline distance (default :func:`centerline_distance`; PDM-Closed passes its
    batch-aware loop, same values).

    In closed form (no scan): the run of far steps since the last near, non-intersection step is
    the cumulative count of far, non-intersection steps minus its value at that reset step.
    """
    far = (distance or centerline_distance)(scene, coords[..., M.CENTER, :]) > LK_DEVIATION_LIMIT  # [K, T]
    inc = far & ~in_intersection
    reset = ~far & ~in_intersection
    T = far.shape[-1]
    cf = jnp.cumsum(inc.astype(jnp.int32), axis=-1)
    last = jax.lax.cummax(jnp.where(reset, jnp.arange(T), -1), axis=far.ndim - 1)
    base = jnp.where(last >= 0, jnp.take_along_axis(cf, jnp.maximum(last, 0), axis=-1), 0)
    fail = jnp.any(cf - base >= LK_STEPS, axis=-1)
    return jnp.where(fail, 0.0, 1.0)


def ego_progress_v2(progress, multiplier, ref_progress, ref_multiplier):
    """v2 EP `[K]`: clip(raw / max(masked ref, masked candidate), 0, 1) if that max > 5 m, else 1."""
    top = jnp.maximum(progress * multiplier, ref_progress * ref_multiplier)
    safe = jnp.where(top > 0, top, 1.0)
    return jnp.where(top > M.PROGRESS_DISTANCE_THRESHOLD, jnp.clip(progress / safe, 0.0, 1.0), 1.0)


# --------------------------------------------------------------------------
# Comfort (HC, EC)
# --------------------------------------------------------------------------


def centre_acceleration(states):
    """nuPlan `get_acceleration_shifted` to the box centre: (a_x + d (w^2 + w_dot), a_y)."""
    w, wd = states[..., ANG_VEL], states[..., ANG_ACC]
    return states[..., AX] + EGO_REAR_AXLE_TO_CENTER * (w * w + wd), states[..., AY]


def history_comfort_signals(states):
    """The six v2 comfort signals `[K, T]` of `states [K, T, 11]` (evenly spaced at 0.1 s)."""
    ax_c, ay_c = centre_acceleration(states)
    mag = jnp.hypot(states[..., AX], states[..., AY])
    heading = M.phase_unwrap(states[..., HEADING])
    return dict(
        lon_accel=M.savgol(ax_c, 8, 2),
        lat_accel=M.savgol(ay_c, 8, 2),
        jerk=M.savgol(M.savgol(mag, 8, 2), 15, 2, deriv=1, delta=DT),
        lon_jerk=M.savgol(M.savgol(ax_c, 8, 2), 15, 2, deriv=1, delta=DT),
        yaw_rate=M.savgol(heading, 5, 2, deriv=1, delta=DT),
        yaw_accel=M.savgol(heading, 5, 3, deriv=2, delta=DT),
    )


def history_comfort(scene, states):
    """HC `[K]`: comfort on the 14 history states (t = -1.5 ... -0.2 s) followed by the 41 simulated
    states. `scene.ego_history_10hz [16, 11]` holds t = -1.5 ... 0.0 s.

    Follows NAVSIM v2.2 `PDMScorer._calculate_history_comfort` (scoring/pdm_scorer.py): the metric
    cache's past trajectory (ego states of frames -3 ... 0, `scenario.get_ego_past_trajectory(0, 1.5)`
    in metric_cache_processor.py) sampled at `np.arange(start_us, end_us, 100_000)[:-1]` as nuPlan
    interpolated EgoStates (angular velocity / acceleration 0), then `ego_is_comfortable` on
    [history, simulated states] with time stamps `arange(55) * 0.1` (the -0.2 -> 0.0 s step counts as
    one 0.1 s step), signals as in :func:`history_comfort_signals` (pdm_comfort_metrics.py, v2
    defaults), strict bounds. tests/test_pdm_hc.py checks this against a float64 statement of that code
    and a hand-derived steady turn. Deviation: no 8-decimal rounding (below float32 resolution)."""
    K = states.shape[0]
    hist = jnp.broadcast_to(scene.ego_history_10hz[:HISTORY_STEPS], (K, HISTORY_STEPS, states.shape[-1]))
    padded = jnp.concatenate([hist.astype(states.dtype), states], axis=1)
    checks = M.comfort_checks(history_comfort_signals(padded))
    ok = functools.reduce(jnp.logical_and, checks.values())
    return jnp.where(ok, 1.0, 0.0)


def extended_comfort_features(states):
    """EC features `[K, T]`: acceleration magnitude, jerk magnitude, yaw rate, yaw acceleration."""
    acc = M.savgol(jnp.hypot(states[..., AX], states[..., AY]), 8, 2)
    heading = M.phase_unwrap(states[..., HEADING])
    return dict(
        acceleration=acc,
        jerk=M.savgol(acc, 15, 2, deriv=1, delta=DT),
        yaw_rate=M.savgol(heading, 5, 2, deriv=1, delta=DT),
        yaw_accel=M.savgol(heading, 5, 2, deriv=2, delta=DT),
    )


def two_frame_extended_comfort(states, previous_states):
    """EC `[K]` in {0, 1}: current `[K, 41, 11]` without its last 5 steps vs previous `[K, 41, 11]`
    (0.5 s earlier) without its first 5 steps."""
    cur = extended_comfort_features(states[:, :-EC_SHIFT])
    prev = extended_comfort_features(previous_states[:, EC_SHIFT:])
    rms = {k: jnp.sqrt(jnp.mean((cur[k] - prev[k]) ** 2, axis=-1)) for k in cur}
    ok = (
        (rms["acceleration"] <= EC_ACCEL)
        & (rms["jerk"] <= EC_JERK)
        & (rms["yaw_rate"] <= EC_YAW_RATE)
        & (rms["yaw_accel"] <= EC_YAW_ACCEL)
    )
    return jnp.where(ok, 1.0, 0.0)


def simulate_previous(scene, previous_trajectories):
    """Simulates the previous frame's plans `[K, 8, 3]` (ego frame of `previous_ego`, 0.5 ... 4.0 s
    after it) from `scene.previous_ego`, in the current ego frame -> `[K, 41, 11]`."""
    prev_pose = scene.previous_ego[:3]
    poses = geo.se2_compose(jnp.broadcast_to(prev_pose, previous_trajectories.shape), previous_trajectories)
    return simulate_trajectories(poses, scene.previous_ego)


# --------------------------------------------------------------------------
# Scoring
# --------------------------------------------------------------------------


def v2_submetrics(scene, states):
    """NC, DAC, DDC, TLC, TTC, LK and raw progress `[K]` of simulated states `[K, 41, 11]`."""
    coords = M.ego_coords(states)
    areas = M.ego_areas(scene, coords, rear_axle=states[..., :2])
    centre_isec = areas["centre_in_intersection"]
    rear_isec = areas["rear_in_intersection"]
    return dict(
        nc=M.no_at_fault_collision(scene, states, coords, areas),
        dac=M.drivable_area_compliance(areas),
        ddc=M.driving_direction_compliance(coords, areas, centre_isec),
        tlc=traffic_light_compliance(scene, coords),
        ttc=M.time_to_collision(scene, states, areas, rear_isec, num_start_steps=TTC_START_STEPS),
        lk=lane_keeping(scene, coords, centre_isec),
        progress=M.raw_progress(scene, coords),
    )


# --------------------------------------------------------------------------
# Deprecated names (the v2 aggregate moved to resad_jax.pdm.score)
# --------------------------------------------------------------------------

# The v2 aggregate lives in `resad_jax.pdm.score` now (the v1 and v2 aggregates side by side, above
# PDM-Closed); the old names go away in the next release. Not a plain import: `score` imports this
# module (through `pdm_closed`), and an old name must warn when it is used.
_MOVED = {n: ("resad_jax.pdm.score", n) for n in ("epdms", "human_penalty_filter", "score_v2")}

__getattr__ = deprecation.forwarder(__name__, _MOVED)
