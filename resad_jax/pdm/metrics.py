"""NAVSIM v1 PDM sub-metrics in jnp, each its own function, plus shared helpers for v2.

All functions take simulated states `[K, T, 11]` (T = 41 at 10 Hz, NAVSIM `StateIndex`
layout, scene frame) and a `ScoringScene`, and return per-proposal `[K]` arrays (float32 for
scores, bool for masks). They follow NAVSIM v1.1 `pdm_scorer.py` / `pdm_comfort_metrics.py`:

* :func:`ego_coords` / :func:`ego_boxes`: Pacifica footprint per state (corners FL, RL, RR, FR
  and centre, as `state_array_to_coords_array`).
* :func:`ego_areas`: `multiple_lanes`, `non_drivable`, `oncoming`, `centre_in_intersection`
  (and `rear_in_intersection`) per step, in one point-in-polygon pass.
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
from resad_jax.pdm.constants import (
    AREA_INTERSECTION,
    AX,
    AY,
    DT,
    EGO_LENGTH,
    EGO_REAR_AXLE_TO_CENTER,
    EGO_WIDTH,
    HEADING,
    VX,
    VY,
    WEIGHT_C,
    WEIGHT_EP,
    WEIGHT_TTC,
)
STOPPED_SPEED_COLLISION = 5e-2  # nuPlan get_collision_type
STOPPED_SPEED_TTC = 5e-3  # PDMScorerConfig.stopped_speed_threshold
PROGRESS_DISTANCE_THRESHOLD = 5.0
TTC_FUTURE_STEPS = (0, 3, 6, 9)
AHEAD_ANGLE = np.deg2rad(30.0)
BEHIND_ANGLE = np.deg2rad(150.0)
DDC_HORIZON = 10
DDC_COMPLIANCE, DDC_VIOLATION = 2.0, 6.0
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
    boxes = ego_boxes(states)
    return jnp.concatenate([geo.box_corners(boxes, xp=jnp), boxes[..., None, :2]], axis=-2)


def ego_boxes(states):
    """`[..., T, 11]` -> `[..., T, 5]` boxes (centre x, y, heading, length, width)."""
    return geo.rear_axle_box(states, EGO_REAR_AXLE_TO_CENTER, EGO_LENGTH, EGO_WIDTH, xp=jnp)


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


GRID_CHUNK = 16  # grid-cell edge slots tested per loop iteration in :func:`polygon_local_bits`
POINT_BLOCK = 2048  # points per block of :func:`polygon_local_bits` on CPU (keeps the temporaries in cache)


def _point_block() -> int:
    """Block size of the point loop: POINT_BLOCK on CPU; on accelerators all points at once."""
    return POINT_BLOCK if jax.default_backend() == "cpu" else 1 << 30


def _edges_flat(scene):
    """All polygon edges `[E + 1, 4]` as :func:`resad_jax.pdm.edge_grid.edge_grid` indexes them (area
    edges, lane edges, a never-crossing sentinel for unused slots)."""
    return jnp.concatenate([scene.area_edge_blocks.reshape(-1, 4), scene.lane_edge_blocks.reshape(-1, 4),
                            jnp.asarray([[0.0, 1e9, 0.0, 1e9]], scene.area_edge_blocks.dtype)])


def num_words(scene) -> int:
    """Words W of the global uint32 polygon bit sets (area polygons, then lane polygons)."""
    return -(-(scene.area_polygons.shape[0] + scene.lane_polygons.shape[0]) // 32)


def _xor_reduce(x, axis):
    return jax.lax.reduce(x, np.uint32(0), jax.lax.bitwise_xor, (axis,))


def _local_bits_unbatched(wl, edges, grid_cells, grid_slot_bit, cell, p, inside, cell_count):
    """The crossing loop of :func:`polygon_local_bits` for one flat set of points: edges `[E', 4]`,
    grid_cells / grid_slot_bit `[NC', CAP]`, cell `[N]`, p `[N, 2]`, inside `[N]`, cell_count
    `[NC', W_l]` (filled slots per cell and local word; each word runs its own loop, as many
    iterations as the fullest cell among these points needs). Each iteration gathers only its
    `GRID_CHUNK` slots of the points' cells (one packed int32 per slot: edge index * 32 + bit)."""
    cap = grid_cells.shape[-1]
    region = cap // wl
    chunk = min(GRID_CHUNK, region)
    packed = grid_cells.astype(jnp.int32) * 32 + grid_slot_bit.astype(jnp.int32)  # [NC', CAP]
    px, py = p[None, :, 0], p[None, :, 1]

    def word_bits(j):
        def body(c, acc):
            start = jnp.minimum(c * chunk, region - chunk)
            fresh = (start + jnp.arange(chunk) >= c * chunk)[:, None]  # the last, clamped chunk: skip done slots
            tbl = jax.lax.dynamic_slice_in_dim(packed, j * region + start, chunk, axis=1)  # [NC', chunk]
            slot = tbl[cell].T  # [chunk, N] (slots major: the reduction runs over contiguous rows)
            e = edges[slot >> 5]
            b = (slot & 31).astype(jnp.uint32)
            x1, y1, x2, y2 = e[..., 0], e[..., 1], e[..., 2], e[..., 3]
            crosses = (y1 > py) != (y2 > py)
            dy = jnp.where(y2 - y1 == 0, 1.0, y2 - y1)
            x_at = x1 + (py - y1) * (x2 - x1) / dy
            hit = crosses & (px < x_at) & fresh
            return acc ^ _xor_reduce(jnp.where(hit, jnp.left_shift(jnp.uint32(1), b), jnp.uint32(0)), 0)

        n_iter = jnp.minimum((jnp.max(cell_count[cell, j]) + chunk - 1) // chunk, -(-region // chunk))
        return jax.lax.fori_loop(0, n_iter, body, jnp.zeros((p.shape[0],), jnp.uint32))

    bits = jnp.stack([word_bits(j) for j in range(wl)], axis=-1)
    return jnp.where(inside[:, None], bits, jnp.uint32(0))


@functools.lru_cache(maxsize=None)
def _local_bits_core(wl: int):
    """:func:`_local_bits_unbatched` with a vmap rule that folds the batch into the point axis (one
    flat edge table with per-scene index offsets): under vmap over scenes the gathers stay
    unbatched, which XLA runs much faster than batched gathers. Same numbers either way."""

    @jax.custom_batching.custom_vmap
    def core(edges, grid_cells, grid_slot_bit, cell, p, inside, cell_count):
        n = cell.shape[0]
        blk = _point_block()
        if n <= blk:
            return _local_bits_unbatched(wl, edges, grid_cells, grid_slot_bit, cell, p, inside, cell_count)
        nb = -(-n // blk)
        pad = nb * blk - n
        padf = lambda x: jnp.concatenate([x, jnp.zeros((pad,) + x.shape[1:], x.dtype)]).reshape((nb, blk) + x.shape[1:])
        out = jax.lax.map(lambda a: _local_bits_unbatched(wl, edges, grid_cells, grid_slot_bit, a[0], a[1], a[2], cell_count),
                          (padf(cell), padf(p), padf(inside)))
        return out.reshape(nb * blk, -1)[:n]

    @core.def_vmap
    def _rule(axis_size, in_batched, edges, grid_cells, grid_slot_bit, cell, p, inside, cell_count):
        B = axis_size
        bc = lambda x, b: x if b else jnp.broadcast_to(x, (B,) + x.shape)
        edges, grid_cells, grid_slot_bit, cell, p, inside, cell_count = (
            bc(x, b) for x, b in zip((edges, grid_cells, grid_slot_bit, cell, p, inside, cell_count), in_batched))
        E1, NC, N = edges.shape[1], grid_cells.shape[1], cell.shape[1]
        off_e = (jnp.arange(B, dtype=jnp.int32) * E1)[:, None, None]
        cells_flat = (grid_cells.astype(jnp.int32) + off_e).reshape(B * NC, -1)
        cell_flat = (cell + (jnp.arange(B, dtype=jnp.int32) * NC)[:, None]).reshape(-1)
        out = core(edges.reshape(B * E1, 4), cells_flat, grid_slot_bit.reshape(B * NC, -1), cell_flat,
                   p.reshape(B * N, 2), inside.reshape(-1), cell_count.reshape(B * NC, -1))
        return out.reshape(B, N, -1), True

    return core


def polygon_local_bits(scene, points):
    """Even-odd point-in-polygon of `points [..., 2]` against every area and lane polygon at once,
    in the numbering of each point's grid cell: returns (bits `[..., W_l]` uint32 - bit b of word j
    set: inside the cell's local polygon 32 j + b, whose global id is `scene.grid_map[cell, 32 j + b]`
    -, cell `[...]` int32).

    Exactly the crossing count of :func:`points_in_edge_blocks` (same +x ray, same abscissa
    formula) restricted to the edges listed in the point's grid cell (`scene.grid_*`), which are all
    the edges that can cross that ray; the parity per polygon is the XOR of its crossing edges'
    bits. Points outside the grid (>= 1 m from every edge's bounding box) are inside nothing."""
    lead = points.shape[:-1]
    p = points.reshape(-1, 2)
    shape = scene.grid_shape
    rel = (p - scene.grid_lo) / scene.grid_cell_size
    inside = jnp.all((rel >= 0.0) & (rel <= shape.astype(rel.dtype)), axis=-1)
    ij = jnp.clip(jnp.floor(rel).astype(jnp.int32), 0, shape - 1)
    cell = ij[:, 1] * shape[0] + ij[:, 0]
    wl = scene.grid_map.shape[-1] // 32
    edges = _edges_flat(scene)
    region = scene.grid_cells.shape[-1] // wl
    filled = (scene.grid_cells.astype(jnp.int32) < edges.shape[0] - 1).reshape(-1, wl, region)  # unused: sentinel
    cell_count = jnp.sum(filled, axis=-1, dtype=jnp.int32)  # [NC, W_l] (slots fill each word's region from its start)
    bits = _local_bits_core(wl)(edges, scene.grid_cells, scene.grid_slot_bit, cell, p, inside, cell_count)
    return bits.reshape(lead + (wl,)), cell.reshape(lead)


def _local_flags(bits):
    """`[..., W_l]` uint32 -> `[..., 32 W_l]` bool (local polygon b inside)."""
    sh = jnp.arange(32, dtype=jnp.uint32)
    return (((bits[..., :, None] >> sh) & 1) != 0).reshape(bits.shape[:-1] + (-1,))


def cell_masks(scene, selected):
    """`[NC, W_l]` uint32: for each grid cell, the local bits of the polygons with `selected [P + L]`."""
    gm = scene.grid_map.astype(jnp.int32)
    sel = jnp.where(gm >= 0, selected[jnp.maximum(gm, 0)], False)  # [NC, 32 W_l]
    wl = gm.shape[-1] // 32
    vals = jnp.left_shift(jnp.uint32(1), jnp.arange(32, dtype=jnp.uint32))
    return jnp.sum(jnp.where(sel.reshape(-1, wl, 32), vals, jnp.uint32(0)), axis=-1, dtype=jnp.uint32)


def _global_selection(scene, area_sel=None, lane_sel=None):
    P, L = scene.area_polygons.shape[0], scene.lane_polygons.shape[0]
    return jnp.concatenate([jnp.zeros((P,), bool) if area_sel is None else area_sel,
                            jnp.zeros((L,), bool) if lane_sel is None else lane_sel])


def inside_selected(scene, bits, cell, selected):
    """`[...]` bool: the point (local `bits [..., W_l]` in grid `cell [...]`) is inside some polygon
    with `selected [P + L]` (see :func:`polygon_local_bits`)."""
    return jnp.any((bits & cell_masks(scene, selected)[cell]) != 0, axis=-1)


def to_global_bits(scene, bits, cell, lo: int, n: int):
    """Local bit sets -> global ones restricted to the global ids [lo, lo + n): `[..., ceil(n / 32)]`
    uint32 (bit i: inside polygon lo + i). Within one cell the local polygons are distinct, so the
    sum of their distinct global bits equals their union."""
    flags = _local_flags(bits)  # [..., 32 W_l]
    g = scene.grid_map.astype(jnp.int32)[cell] - lo  # [..., 32 W_l]
    ok = flags & (g >= 0) & (g < n)
    g = jnp.clip(g, 0, n - 1)
    out = []
    for j in range(-(-n // 32)):
        v = jnp.where(ok & (g // 32 == j), jnp.left_shift(jnp.uint32(1), (g % 32).astype(jnp.uint32)), jnp.uint32(0))
        out.append(jnp.sum(v, axis=-1, dtype=jnp.uint32))
    return jnp.stack(out, axis=-1)


def selected_global_bits(scene, bits, cell, selected, lo: int, n: int):
    """Like :func:`to_global_bits` for the polygons with `selected [P + L]` only (global ids in
    [lo, lo + n)): `[..., ceil(n / 32)]` uint32. Visits the set bits one at a time (a point lies in
    a handful of lanes) instead of all 32 W_l local slots: as many iterations as the most
    memberships of any point. Same bits as `to_global_bits(...) & polygon_words(selected[lo:lo+n])`."""
    lead = bits.shape[:-1]
    wl = bits.shape[-1]
    nw = -(-n // 32)
    lb = (bits & cell_masks(scene, selected)[cell]).reshape(-1, wl)  # [N, W_l]
    cells = cell.reshape(-1)
    gmap = scene.grid_map.astype(jnp.int32)
    rounds = jnp.max(jnp.sum(jax.lax.population_count(lb).astype(jnp.int32), axis=-1))

    def body(_, carry):
        lb, out = carry
        first = jnp.argmax(lb != 0, axis=-1)  # the first word with a bit left (0 if none)
        w = jnp.take_along_axis(lb, first[:, None], axis=-1)[:, 0]
        low = w & (~w + jnp.uint32(1))  # lowest set bit
        has = w != 0
        idx = jax.lax.population_count(low - jnp.uint32(1)).astype(jnp.int32)  # its position
        g = jnp.clip(gmap[cells, first * 32 + idx] - lo, 0, n - 1)
        bit = jnp.where(has, jnp.left_shift(jnp.uint32(1), (g % 32).astype(jnp.uint32)), jnp.uint32(0))
        out = out | jnp.where(jnp.arange(nw)[None, :] == (g // 32)[:, None], bit[:, None], jnp.uint32(0))
        lb = lb & jnp.where(jnp.arange(wl)[None, :] == first[:, None], ~low[:, None], jnp.uint32(0xFFFFFFFF))
        return lb, out

    _, out = jax.lax.fori_loop(0, rounds, body, (lb, jnp.zeros((lb.shape[0], nw), jnp.uint32)))
    return out.reshape(lead + (nw,))


def polygon_bits(scene, points):
    """`[..., W]` uint32 global bit sets (bit p: inside area polygon p; bit P + l: inside lane
    polygon l) of `points [..., 2]` (:func:`polygon_local_bits` translated)."""
    bits, cell = polygon_local_bits(scene, points)
    return to_global_bits(scene, bits, cell, 0, scene.area_polygons.shape[0] + scene.lane_polygons.shape[0])


def ego_areas(scene, coords, rear_axle=None):
    """Per-step ego areas (NAVSIM `_calculate_ego_area`, plus the intersection tests of TTC and v2).

    Args:
      coords: `[..., T, 5, 2]` from :func:`ego_coords`.
      rear_axle: optional `[..., T, 2]` rear-axle positions (`states[..., :2]`), tested in the same
        point-in-polygon pass.
    Returns:
      dict of `[..., T]` bool: `multiple_lanes` (corners in > 1 lane / lane-connector polygon and
      no single one holds all 4), `non_drivable` (some corner in no roadblock / intersection /
      car-park polygon), `oncoming` (centre in no on-route lane or lane connector),
      `centre_in_intersection` (box centre in an INTERSECTION polygon: v2's DDC / LK) and, with
      `rear_axle`, `rear_in_intersection` (TTC's `is_in_layer`, as
      :func:`rear_axle_in_intersection`). Computed from one :func:`polygon_local_bits` pass (same
      result as :func:`ego_areas_dense`).
    """
    P, L = scene.area_polygons.shape[0], scene.lane_polygons.shape[0]
    pts = coords if rear_axle is None else jnp.concatenate([coords, rear_axle[..., None, :]], axis=-2)
    bits, cell = polygon_local_bits(scene, pts)  # [..., T, 5 (+1), W_l], [..., T, 5 (+1)]
    in_area = inside_selected(scene, bits[..., CORNERS, :], cell[..., CORNERS], _global_selection(scene, area_sel=scene.area_valid))
    on_route = inside_selected(scene, bits[..., CENTER, :], cell[..., CENTER],
                               _global_selection(scene, lane_sel=scene.lane_valid & scene.lane_on_route))
    lanes = selected_global_bits(scene, bits[..., CORNERS, :], cell[..., CORNERS],
                                 _global_selection(scene, lane_sel=scene.lane_valid), P, L)  # [..., T, 4, LW]
    union = functools.reduce(jnp.bitwise_or, [lanes[..., i, :] for i in range(4)])
    inter = functools.reduce(jnp.bitwise_and, [lanes[..., i, :] for i in range(4)])
    n_lanes_touched = jnp.sum(jax.lax.population_count(union).astype(jnp.int32), axis=-1)
    multiple = (n_lanes_touched > 1) & ~jnp.any(inter != 0, axis=-1)
    non_drivable = ~jnp.all(in_area, axis=-1)
    isec = cell_masks(scene, intersection_selection(scene))  # [NC, W_l]
    in_isec = lambda i: jnp.any((bits[..., i, :] & isec[cell[..., i]]) != 0, axis=-1)
    out = dict(multiple_lanes=multiple, non_drivable=non_drivable, oncoming=~on_route,
               centre_in_intersection=in_isec(CENTER))
    if rear_axle is not None:
        out["rear_in_intersection"] = in_isec(CENTER + 1)
    return out


def polygon_words(selected):
    """`[n]` bool -> `[ceil(n / 32)]` uint32 bit set."""
    n = selected.shape[0]
    w = -(-n // 32)
    sel = jnp.concatenate([selected, jnp.zeros((w * 32 - n,), bool)]).reshape(w, 32)
    vals = jnp.left_shift(jnp.uint32(1), jnp.arange(32, dtype=jnp.uint32))
    return jnp.sum(jnp.where(sel, vals, jnp.uint32(0)), axis=-1, dtype=jnp.uint32)


def ego_areas_dense(scene, coords, rear_axle=None):
    """Reference of :func:`ego_areas` with the bbox-pruned per-polygon counts (tests)."""
    L, P = scene.lane_polygons.shape[0], scene.area_polygons.shape[0]
    in_lane = points_in_edge_blocks_grouped(coords, scene.lane_edge_blocks, scene.lane_block_owner, L, scene.lane_valid)  # [..., T, 5, L]
    in_area = points_in_edge_blocks_grouped(coords, scene.area_edge_blocks, scene.area_block_owner, P, scene.area_valid)  # [..., T, 5, P]
    corners_lane = in_lane[..., CORNERS, :]
    n_lanes_touched = jnp.sum(jnp.any(corners_lane, axis=-2), axis=-1)
    any_lane_all4 = jnp.any(jnp.all(corners_lane, axis=-2), axis=-1)
    multiple = (n_lanes_touched > 1) & ~any_lane_all4
    non_drivable = ~jnp.all(jnp.any(in_area[..., CORNERS, :], axis=-1), axis=-1)
    oncoming = ~jnp.any(in_lane[..., CENTER, :] & scene.lane_on_route, axis=-1)
    isec = scene.area_valid & (scene.area_kind == AREA_INTERSECTION)
    out = dict(multiple_lanes=multiple, non_drivable=non_drivable, oncoming=oncoming,
               centre_in_intersection=jnp.any(in_area[..., CENTER, :] & isec, axis=-1))
    if rear_axle is not None:
        out["rear_in_intersection"] = rear_axle_in_intersection_dense(scene, rear_axle)
    return out


def intersection_selection(scene):
    """`[P + L]` bool: the valid INTERSECTION area polygons (global numbering)."""
    return _global_selection(scene, area_sel=scene.area_valid & (scene.area_kind == AREA_INTERSECTION))


def points_in_intersection(scene, points):
    """`[...]` bool: `points [..., 2]` inside an INTERSECTION polygon."""
    bits, cell = polygon_local_bits(scene, points)
    return inside_selected(scene, bits, cell, intersection_selection(scene))


def rear_axle_in_intersection(scene, states):
    """`[..., T]` bool: rear axle inside an INTERSECTION polygon (TTC's `is_in_layer`)."""
    return points_in_intersection(scene, states[..., :2])


def rear_axle_in_intersection_dense(scene, states):
    """Reference of :func:`rear_axle_in_intersection` (bbox-pruned per-polygon counts; tests)."""
    inside = points_in_edge_blocks_grouped(states[..., None, :2], scene.area_edge_blocks, scene.area_block_owner,
                                           scene.area_polygons.shape[0], scene.area_valid & (scene.area_kind == AREA_INTERSECTION))
    return jnp.any(inside[..., 0, :], axis=-1)


# --------------------------------------------------------------------------
# Collision helpers
# --------------------------------------------------------------------------


def _relative_cos(ego_xy, ego_unit, agent_xy):
    """cos of nuPlan's get_agent_relative_angle (the angle between the ego heading, as the unit
    vector `ego_unit [..., 2]`, and the ego -> agent vector); NaN when the points coincide, where
    every angle test is False (as nuPlan)."""
    d = agent_xy - ego_xy
    n = jnp.sqrt(jnp.sum(d * d, axis=-1))
    return (ego_unit[..., 0] * d[..., 0] + ego_unit[..., 1] * d[..., 1]) / n


COS_AHEAD = float(np.cos(AHEAD_ANGLE))  # angle < 30 deg  <=>  cos > cos(30 deg)
COS_BEHIND = float(np.cos(BEHIND_ANGLE))  # angle > 150 deg <=>  cos < cos(150 deg)
EGO_HALF = (EGO_LENGTH / 2.0, EGO_WIDTH / 2.0)
FRONT_BUMPER_HALF = (0.0, EGO_WIDTH / 2.0)  # the front bumper FL-FR as a zero-length box


def heading_unit(heading):
    """`[...]` -> `[..., 2]` (cos, sin)."""
    return jnp.stack([jnp.cos(heading), jnp.sin(heading)], axis=-1)


def obb_overlap(ca, ua, ha, cb, ub, hb):
    """Oriented boxes overlap or touch (closed sets: shapely `intersects`), all broadcast: centres
    `[..., 2]`, unit heading vectors `[..., 2]`, half extents (along, across the heading) `[..., 2]`
    or a pair of floats. Separating-axis test on the 4 box axes in the centre-distance form
    (|d . u| > r_a(u) + r_b(u)); a zero half extent gives a segment, which the same test handles
    exactly (SAT holds for any convex set; the segment's own normal is one of the axes)."""
    ha0, ha1 = (ha[0], ha[1]) if isinstance(ha, tuple) else (ha[..., 0], ha[..., 1])
    hb0, hb1 = (hb[0], hb[1]) if isinstance(hb, tuple) else (hb[..., 0], hb[..., 1])
    ua0, ua1, ub0, ub1 = ua[..., 0], ua[..., 1], ub[..., 0], ub[..., 1]
    c = jnp.abs(ua0 * ub0 + ua1 * ub1)  # |a0 . b0| = |a1 . b1|
    s = jnp.abs(ua0 * ub1 - ua1 * ub0)  # |a0 . b1| = |a1 . b0|
    dx, dy = cb[..., 0] - ca[..., 0], cb[..., 1] - ca[..., 1]
    sep = ((jnp.abs(dx * ua0 + dy * ua1) > ha0 + hb0 * c + hb1 * s)
           | (jnp.abs(dy * ua0 - dx * ua1) > ha1 + hb0 * s + hb1 * c)
           | (jnp.abs(dx * ub0 + dy * ub1) > hb0 + ha0 * c + ha1 * s)
           | (jnp.abs(dy * ub0 - dx * ub1) > hb1 + ha0 * s + ha1 * c))
    return ~sep


def _collision_terms(state, ego_unit, lateral_fault, agent_box, agent_unit, agent_valid, first_velocity, is_agent):
    """Overlap and at-fault flags of ego states vs agents, all arguments broadcast elementwise:
    `state [..., 11]`, its heading unit vector `[..., 2]`, lateral_fault `[...]` (multiple lanes
    or off the drivable area), agent_box `[..., 5]` with its unit vector `[..., 2]`,
    agent_valid / is_agent `[...]`, first_velocity `[..., 2]`."""
    ego_centre = state[..., :2] + EGO_REAR_AXLE_TO_CENTER * ego_unit
    agent_centre, agent_half = agent_box[..., :2], agent_box[..., 3:5] / 2.0
    overlap = obb_overlap(ego_centre, ego_unit, EGO_HALF, agent_centre, agent_unit, agent_half) & agent_valid
    speed = jnp.hypot(state[..., VX], state[..., VY])
    ego_stopped = speed <= STOPPED_SPEED_COLLISION
    track_speed = jnp.hypot(first_velocity[..., 0], first_velocity[..., 1])
    track_stopped = ~is_agent | (track_speed <= STOPPED_SPEED_COLLISION)
    behind = _relative_cos(state[..., :2], ego_unit, agent_centre) < COS_BEHIND
    # the front bumper (segment FL-FR) touches the agent box
    front_mid = ego_centre + (EGO_LENGTH / 2.0) * ego_unit
    front = obb_overlap(front_mid, ego_unit, FRONT_BUMPER_HALF, agent_centre, agent_unit, agent_half)
    at_fault = ~ego_stopped & (track_stopped | (~behind & (front | lateral_fault)))
    return overlap, at_fault


def collision_classes(scene, states_t, coords_t, multi_t, nondrive_t, t):
    """Classify ego-agent overlaps at one step (nuPlan/NAVSIM `get_collision_type`).

    Args:
      states_t: `[K, 11]`, coords_t `[K, 5, 2]`, multi_t / nondrive_t `[K]`, t: step index.
    Returns:
      overlap `[K, A]` (ego box touches a valid agent box), at_fault `[K, A]`.
    """
    del coords_t  # the front bumper is taken from the state (the same segment FL-FR)
    boxes = scene.agent_boxes[t]
    return _collision_terms(states_t[:, None], heading_unit(states_t[:, None, HEADING]), (multi_t | nondrive_t)[:, None],
                            boxes[None], heading_unit(boxes[None, :, 2]), scene.agent_valid[t][None],
                            scene.agent_first_velocity[None], scene.agent_is_agent[None])


# --------------------------------------------------------------------------
# Candidate (proposal, agent) pairs: a bounding-circle prefilter and a compacted loop
# --------------------------------------------------------------------------

EGO_RADIUS = float(np.hypot(EGO_LENGTH / 2.0, EGO_WIDTH / 2.0))  # box centre -> corner
NEAR_MARGIN = 0.1  # [m] added to the sum of the circumradii (>> float32 rounding of the SAT projections)
PAIR_CHUNK = 32  # (proposal, agent) pairs evaluated per loop iteration


def _near(centre, radius, agent_xy, agent_radius):
    """Circumcircles (grown by NEAR_MARGIN) meet: boxes farther apart can neither overlap nor
    touch, so every SAT / collision test on them is False (broadcast `[..., 2]`, `[...]`)."""
    d = centre - agent_xy
    r = radius + agent_radius + NEAR_MARGIN
    return d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] <= r * r


def _pair_loop(pair_mask, chunk, init, body):
    """Runs `body(ids [chunk] int32 flat pair indices, has [chunk] bool, carry) -> carry` over the True
    entries of `pair_mask [M]`, `chunk` at a time (as many iterations as needed, dynamic)."""
    M_ = pair_mask.shape[0]
    count = jnp.sum(pair_mask, dtype=jnp.int32)
    order = jnp.nonzero(pair_mask, size=M_ + chunk, fill_value=0)[0].astype(jnp.int32)

    def step(c, carry):
        ids = jax.lax.dynamic_slice_in_dim(order, c * chunk, chunk)
        has = c * chunk + jnp.arange(chunk) < count
        return body(ids, has, carry)

    return jax.lax.fori_loop(0, (count + chunk - 1) // chunk, step, init)


def _pair_min_unbatched(fn, chunk, rows_per_group, pair_mask, ego, agent):
    """min over pairs: out[r] = min(1, min over a with pair_mask[r, a] of fn(ego[r], agent[g(r) * A + a]))
    with g(r) = r // rows_per_group; `pair_mask [R, A]`, ego leaves `[R, ...]`, agent leaves `[G * A, ...]`."""
    R, A = pair_mask.shape

    def body(ids, has, out):
        r, a = ids // A, ids % A
        ar = (r // rows_per_group) * A + a
        val = fn(jax.tree_util.tree_map(lambda x: x[r], ego), jax.tree_util.tree_map(lambda x: x[ar], agent))
        return out.at[r].min(jnp.where(has, val, 1.0))

    return _pair_loop(pair_mask.reshape(-1), chunk, jnp.ones((R,), jnp.float32), body)


@functools.lru_cache(maxsize=None)
def _pair_min_core(fn, chunk: int):
    """:func:`_pair_min_unbatched` with a vmap rule that folds the batch (scenes) into the row and
    agent axes, so the loop's gathers and scatter stay unbatched (XLA:CPU runs batched gathers
    much slower). Same numbers either way."""

    @jax.custom_batching.custom_vmap
    def core(rows_per_group, pair_mask, ego, agent):
        del rows_per_group  # static in the unbatched call: every row is in group 0
        return _pair_min_unbatched(fn, chunk, pair_mask.shape[0], pair_mask, ego, agent)

    @core.def_vmap
    def _rule(axis_size, in_batched, rows_per_group, pair_mask, ego, agent):
        B = axis_size
        _, mb, eb, ab = in_batched
        bc = lambda x, b: x if b else jnp.broadcast_to(x, (B,) + x.shape)
        pair_mask = bc(pair_mask, mb)
        ego = jax.tree_util.tree_map(bc, ego, eb)
        agent = jax.tree_util.tree_map(bc, agent, ab)
        R, A = pair_mask.shape[1], pair_mask.shape[2]
        flat = lambda x: x.reshape((B * x.shape[1],) + x.shape[2:])
        out = _pair_min_unbatched(fn, chunk, R, flat(pair_mask), jax.tree_util.tree_map(flat, ego),
                                  jax.tree_util.tree_map(flat, agent))
        return out.reshape(B, R), True

    return core


def pair_min(fn, pair_mask, ego, agent, chunk=PAIR_CHUNK):
    """`[R]` float32: for each row r (e.g. a proposal), the min of 1 and `fn(ego_rows, agent_rows) ->
    [C]` over the agents a with `pair_mask[r, a]` (C = chunk pairs at a time; `ego` / `agent` are
    pytrees with leading axes R / A, indexed per pair). `fn` must be a hashable module-level
    function. Vmappable over scenes (a custom rule folds the batch into the pair axis)."""
    return _pair_min_core(fn, chunk)(jnp.int32(pair_mask.shape[0]), pair_mask, ego, agent)


# --------------------------------------------------------------------------
# Multiplicative metrics
# --------------------------------------------------------------------------


def collision_events(scene, states, coords, areas):
    """`collision_classes` at every step: overlap, at_fault `[T, K, A]` bool (dense reference)."""
    T = states.shape[1]
    return jax.vmap(
        lambda st, co, mu, nd, t: collision_classes(scene, st, co, mu, nd, t), in_axes=(1, 1, 1, 1, 0)
    )(states, coords, areas["multiple_lanes"], areas["non_drivable"], jnp.arange(T))


def _nc_reduce(overlap, at_fault, is_agent, axis):
    """NC per (proposal, agent) from per-step flags along `axis` (time)."""
    counts = _ttc_reduce(overlap, at_fault, axis)  # the first overlap is at fault
    return jnp.where(counts, jnp.where(is_agent, 0.0, 0.5), 1.0)


def no_at_fault_collision_dense(scene, states, coords, areas):
    """Reference of :func:`no_at_fault_collision` (every step x proposal x agent; tests)."""
    overlap, at_fault = collision_events(scene, states, coords, areas)  # [T, K, A]
    return jnp.min(_nc_reduce(overlap, at_fault, scene.agent_is_agent[None, :], axis=0), axis=-1)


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

    Only (proposal, agent) pairs whose circumcircles meet at some step are evaluated (the others
    never overlap); same result as :func:`no_at_fault_collision_dense`.
    """
    T = states.shape[1]
    agents = scene.agent_boxes[:T]  # [T, A, 5]
    valid = scene.agent_valid[:T]
    centre = coords[..., CENTER, :]  # [K, T, 2] box centres (already computed by ego_coords)
    agent_r = 0.5 * jnp.hypot(agents[..., 3], agents[..., 4])  # [T, A]
    near = _near(centre[:, :, None], EGO_RADIUS, agents[None, ..., :2], agent_r[None]) & valid[None]  # [K, T, A]
    ego = dict(state=states, unit=heading_unit(states[..., HEADING]),
               lateral=areas["multiple_lanes"] | areas["non_drivable"])  # rows: proposals
    boxes = jnp.swapaxes(agents, 0, 1)
    agent = dict(box=boxes, unit=heading_unit(boxes[..., 2]), valid=valid.T, v0=scene.agent_first_velocity,
                 is_agent=scene.agent_is_agent)  # rows: agents
    return pair_min(_nc_pair, jnp.any(near, axis=1), ego, agent)


def _nc_pair(e, g):
    """NC of (proposal, agent) pairs: e leaves `[C, T, ...]`, g leaves `[C, T, ...]` / `[C, ...]`."""
    overlap, at_fault = _collision_terms(e["state"], e["unit"], e["lateral"], g["box"], g["unit"], g["valid"],
                                         g["v0"][:, None], g["is_agent"][:, None])  # [C, T]
    return _nc_reduce(overlap, at_fault, g["is_agent"], axis=1)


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


def _ttc_pairs(n_start, n_obs):
    """Event list in NAVSIM's loop order (start step t outer, projection s in (0, 3, 6, 9) inner)."""
    pairs = np.array([(t, s) for t in range(n_start) for s in TTC_FUTURE_STEPS if t + s < n_obs], np.int32)
    return pairs[:, 0], pairs[:, 1]


def _ttc_terms(ego_centre, ego_unit, dxy, s, moving, pos, flag, ag_centre, ag_unit, ag_half, agent_valid):
    """TTC event flags, arguments broadcast elementwise: ego box centre `[..., 2]` and heading unit
    vector `[..., 2]` at the start step, dxy `[..., 2]` (speed * heading vector), s `[...]`
    projection steps (int), moving / flag `[...]` bool, rear-axle pos `[..., 2]`, agent centre /
    unit vector / half extents / valid at step t + s. Returns active, counts `[...]` bool."""
    shift = dxy * (s.astype(jnp.float32) * DT)[..., None]
    overlap = obb_overlap(ego_centre + shift, ego_unit, EGO_HALF, ag_centre, ag_unit, ag_half) & agent_valid
    active = overlap & moving
    cos = _relative_cos(pos, ego_unit, ag_centre)
    counts = (cos > COS_AHEAD) | (flag & ~(cos < COS_BEHIND))
    return active, counts


def _ttc_setup(scene, states, areas, in_intersection):
    """Per (proposal, step): ego box centre `[K, T, 2]`, heading unit vector `[K, T, 2]`, speed
    `[K, T]`, dxy = speed * unit `[K, T, 2]`, flag (multiple lanes | off-road | rear axle in an
    intersection) `[K, T]`; per (step, agent): agent unit vectors `[n_obs, A, 2]` and half extents."""
    unit = heading_unit(states[..., HEADING])
    centre = states[..., :2] + EGO_REAR_AXLE_TO_CENTER * unit
    speed = jnp.hypot(states[..., VX], states[..., VY])
    dxy = unit * speed[..., None]
    flag = areas["multiple_lanes"] | areas["non_drivable"] | in_intersection  # [K, T]
    ag_unit = heading_unit(scene.agent_boxes[..., 2])
    ag_half = scene.agent_boxes[..., 3:5] / 2.0
    return centre, unit, speed, dxy, flag, ag_unit, ag_half


def ttc_events(scene, states, areas, in_intersection, num_start_steps=None):
    """TTC events in NAVSIM's loop order (start step t outer, projection s in (0, 3, 6, 9) inner):
    `active` (projected ego box touches a valid agent while the ego moves >= 5e-3 m/s) and
    `counts` (the overlap is an infraction), each `[E, K, A]` bool (dense reference)."""
    T = states.shape[1]
    n_obs = scene.agent_boxes.shape[0]
    n_start = T if num_start_steps is None else num_start_steps
    centre, unit, speed, dxy, flag, ag_unit, ag_half = _ttc_setup(scene, states, areas, in_intersection)
    pt, ps = _ttc_pairs(n_start, n_obs)

    def event(t, s):
        obs = t + s
        return _ttc_terms(centre[:, t, None], unit[:, t, None], dxy[:, t, None], s[None, None],
                          (speed[:, t] >= STOPPED_SPEED_TTC)[:, None], states[:, t, None, :2], flag[:, t][:, None],
                          scene.agent_boxes[obs][None, :, :2], ag_unit[obs][None], ag_half[obs][None],
                          scene.agent_valid[obs][None])

    return jax.lax.map(lambda ts: event(ts[0], ts[1]), jnp.stack([jnp.asarray(pt), jnp.asarray(ps)], -1))  # [E, K, A]


def _ttc_reduce(active, counts, axis):
    """True where the first active event (along `axis`, in event order) counts (TTC; NC's first
    overlap at fault)."""
    n = active.shape[axis]
    shape = [1] * active.ndim
    shape[axis] = n
    order = jnp.arange(n).reshape(shape)
    big = jnp.int32(n + 1)
    first_count = jnp.min(jnp.where(active & counts, order, big), axis=axis)
    first_skip = jnp.min(jnp.where(active & ~counts, order, big), axis=axis)
    return first_count < first_skip


def time_to_collision_dense(scene, states, areas, in_intersection, num_start_steps=None):
    """Reference of :func:`time_to_collision` (every event x proposal x agent; tests)."""
    active, counts = ttc_events(scene, states, areas, in_intersection, num_start_steps)
    violated = jnp.any(_ttc_reduce(active, counts, axis=0), axis=-1)
    return jnp.where(violated, 0.0, 1.0)


def time_to_collision(scene, states, areas, in_intersection, num_start_steps=None):
    """TTC `[K]` in {0, 1} (NAVSIM `_calculate_ttc`).

    For start steps t (all T in v1) and projections s in (0, 3, 6, 9) steps, in that order, the ego
    box moved by speed * s * 0.1 s along its heading is tested against the agents at step t + s.
    Skipped while the ego speed < 5e-3 m/s or for an agent on the ignore list. An overlap counts
    (TTC = 0) if the agent's centroid is within 30 deg of the ego heading seen from the rear axle,
    or if the ego is in multiple lanes / off the drivable area / with its rear axle in an
    intersection and the agent is not > 150 deg behind; otherwise the agent is ignored from then on.
    An agent whose first active event does not count is ignored from then on; one whose first
    active event counts sets TTC = 0 (NAVSIM's sequential ignore list, reduced in event order).

    Only (proposal, agent) pairs whose circumcircles meet at some event are evaluated (the others
    have no active event); same result as :func:`time_to_collision_dense`.
    """
    K, T = states.shape[0], states.shape[1]
    n_obs, A = scene.agent_boxes.shape[0], scene.agent_boxes.shape[1]
    n_start = T if num_start_steps is None else num_start_steps
    centre, unit, speed, dxy, flag, ag_unit, ag_half = _ttc_setup(scene, states, areas, in_intersection)
    pt, ps = _ttc_pairs(n_start, n_obs)
    obs = pt + ps
    ps_j = jnp.asarray(ps)
    moving = speed >= STOPPED_SPEED_TTC  # [K, T]
    agent_r = 0.5 * jnp.hypot(scene.agent_boxes[..., 3], scene.agent_boxes[..., 4])  # [n_obs, A]
    shift = dxy[:, pt] * (ps_j.astype(jnp.float32) * DT)[None, :, None]  # [K, E, 2]
    near = (_near(centre[:, pt][:, :, None] + shift[:, :, None], EGO_RADIUS, scene.agent_boxes[obs][None, ..., :2],
                  agent_r[obs][None])
            & scene.agent_valid[obs][None] & moving[:, pt][..., None])  # [K, E, A]

    ego = dict(c=centre[:, pt], u=unit[:, pt], dxy=dxy[:, pt], moving=moving[:, pt], pos=states[:, pt, :2],
               flag=flag[:, pt])  # rows: proposals, [K, E, ...]
    sw = lambda x: jnp.swapaxes(x[obs], 0, 1)
    agent = dict(c=sw(scene.agent_boxes[..., :2]), u=sw(ag_unit), half=sw(ag_half), valid=scene.agent_valid[obs].T,
                 s=jnp.broadcast_to(ps_j, (A,) + ps_j.shape))  # rows: agents, [A, E, ...]
    return pair_min(_ttc_pair, jnp.any(near, axis=1), ego, agent)


def _ttc_pair(e, g):
    """TTC of (proposal, agent) pairs over the events: leaves `[C, E, ...]`."""
    active, counts = _ttc_terms(e["c"], e["u"], e["dxy"], g["s"], e["moving"], e["pos"], e["flag"],
                                g["c"], g["u"], g["half"], g["valid"])  # [C, E]
    return jnp.where(_ttc_reduce(active, counts, axis=1), 0.0, 1.0)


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
