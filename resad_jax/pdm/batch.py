"""Built `ScoringScene`s as a batch: padded to common sizes and stacked along a leading axis (for
vmap), each scoring exactly as it would alone; the cached PDM-Closed references carried along.

`pad_scene(scene, sizes)` pads one scene to larger sizes (`scene.SIZE_FIELDS` names),
`common_sizes(scenes)` is what `stack_scenes(scenes)` pads a list to; `with_pdm_closed` /
`align_pdm_closed` attach and reconcile the cached references (`ScoringScene.pdm_closed`).
Host numpy or jnp scenes alike.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from resad_jax.pdm.constants import DEFAULT_SPEED_LIMIT, EDGE_BLOCK
from resad_jax.pdm.scene import ARRAY_FIELDS, SIZE_FIELDS, SceneError, ScoringScene, grid_index_dtype, scene_sizes


def with_pdm_closed(scene: ScoringScene, poses: dict | None) -> ScoringScene:
    """`scene` carrying PDM-Closed's reference poses {version: [..., 41, 3]} (None: without)."""
    return dataclasses.replace(scene, pdm_closed=None if poses is None else dict(poses))


def align_pdm_closed(scenes) -> list:
    """`scenes` as they stack: their cached PDM-Closed references kept when every scene has the same
    versions, else dropped from all (the scorer then computes every one)."""
    scenes = list(scenes)
    refs = {None if s.pdm_closed is None else tuple(sorted(s.pdm_closed)) for s in scenes}
    return scenes if len(refs) <= 1 else [with_pdm_closed(s, None) for s in scenes]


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
    blocks are invalid (as `build.scene_from_json` pads); the edge grid is re-indexed (lane edges and the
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
    f["grid_cells"] = cells.reshape(lead + (W1 * R1,)).astype(grid_index_dtype(E1))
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
