"""The uniform grid over the polygon edges: the exact acceleration structure of the scorer's
point-in-polygon tests (`resad_jax.pdm.metrics.polygon_local_bits`), built on the host (numpy) by
`edge_grid` for every scene (`resad_jax.pdm.build`, stage 4). Each grid cell lists the edges that can
cross a horizontal ray from a point in it, so a point's even-odd test reads one cell's edges instead
of every edge of the map. The sizes (cells, cell capacity, local words) are measured per scene by
`build._Sizes`; a scene that does not fit raises SceneError naming the size.
"""

from __future__ import annotations

import numpy as np

from resad_jax.pdm.scene import SceneError, grid_index_dtype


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
      dict of numpy arrays: grid_cells [NC, CAP] (edge index; E = BA*8 + BL*8 marks unused slots;
      int16, int32 when E does not fit), grid_slot_bit [NC, CAP] int8 (local bit of the slot's
      polygon within its word), grid_map [NC, 32 * W_l] int16 (global polygon id of each local
      index, -1 unused), grid_lo [2] float32, grid_cell_size [2] float32, grid_shape [2] int32,
      grid_max_count [W_l] int32 (largest slot count of each local word over the cells).
    Raises:
      SceneError (`grid_cell_capacity` / `grid_local_words`) when a cell does not fit.
    """
    plan = grid_plan(area_edge_blocks, lane_edge_blocks, area_block_owner, lane_block_owner,
                           num_area_polygons, num_cells)
    return grid_fill(plan, capacity, local_words)


def _count_below(bounds, v, side: str):
    """`np.searchsorted(bounds, v, side)` for the evenly spaced, increasing cell bounds of the grid:
    a guess from the spacing, then exact corrections against `bounds` itself (a few vectorized
    passes; same result as the binary search, several times faster for unsorted `v`)."""
    n = len(bounds)
    if n == 1:
        return (bounds[0] <= v if side == "right" else bounds[0] < v).astype(np.int64)
    step = (bounds[-1] - bounds[0]) / (n - 1)
    g = np.clip(np.floor((v - bounds[0]) / step).astype(np.int64) + 1, 0, n)
    before = (lambda a: a <= v) if side == "right" else (lambda a: a < v)  # bounds counted below v
    while True:  # g = count of bounds before v: bounds[g - 1] before v, bounds[g] not
        up = (g < n) & before(bounds[np.minimum(g, n - 1)])
        down = (g > 0) & ~before(bounds[np.maximum(g - 1, 0)])
        if not (up.any() or down.any()):
            return g
        g = g + up - down


def grid_plan(area_edge_blocks, lane_edge_blocks, area_block_owner, lane_block_owner, num_area_polygons,
              num_cells):
    """Everything of :func:`edge_grid` that does not depend on the cell capacity / local words:
    the layout, every (cell, edge) listing with the edge's local polygon number, and the sizes the
    grid needs (`need_local_words`, `need_region`: the most slots any cell uses in one local word).

    Vectorized: an edge's cells form a rectangle of the layout (a contiguous row range, found with
    `searchsorted` on the same float64 cell bounds as the per-cell comparisons, times the columns
    left of its x-max), so cell counts come from a 2-D prefix sum and the listings are generated
    edge by edge with `np.repeat`, in increasing edge order within each cell."""
    blk = np.asarray(area_edge_blocks).shape[-2]
    e32 = np.concatenate([np.asarray(area_edge_blocks, np.float32).reshape(-1, 4),
                          np.asarray(lane_edge_blocks, np.float32).reshape(-1, 4)])
    oa = np.repeat(np.asarray(area_block_owner), blk)
    ol = np.repeat(np.asarray(lane_block_owner), blk)
    E = len(e32)
    P = int(num_area_polygons)
    owner = np.concatenate([oa, np.where(ol >= 0, ol + P, -1)]).astype(np.int64)
    e = e32.astype(np.float64)
    # padding edges (y = 1e9) and horizontal edges never cross a horizontal ray
    real = np.nonzero((e[:, 1] < 1e8) & (e[:, 3] < 1e8) & (e32[:, 1] != e32[:, 3]) & (owner >= 0))[0]
    plan = dict(E=E, num_cells=num_cells, real=real)
    if len(real) == 0:
        plan.update(need_local_words=1, need_region=0)
        return plan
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
        y0 = lo32[1] + np.arange(ny) * size[1]
        # cell (iy, ix) lists edge r iff ymax >= y0[iy] - m, ymin <= y0[iy] + size_y + m, xmax >= x0[ix] - m:
        # rows [row_lo, row_hi) (the bounds increase with the index); its first column holds every
        # edge of the row that any column does, so the fullest cell is a row's first
        row_hi = _count_below(y0 - GRID_MARGIN, ymax, "right")
        row_lo = _count_below(y0 + size[1] + GRID_MARGIN, ymin, "left")
        in_col0 = xmax >= lo32[0] - GRID_MARGIN  # x0[0] = lo32[0]
        ok = (row_hi > row_lo) & in_col0
        per_row = np.cumsum(np.bincount(row_lo[ok], minlength=ny + 1) - np.bincount(row_hi[ok], minlength=ny + 1))
        top = int(per_row.max())
        if best is None or top < best[0]:
            best = (top, nx, ny, size32, row_lo, row_hi)
        nx *= 2
    _, nx, ny, size32, row_lo, row_hi = best
    size = size32.astype(np.float64)
    x0 = lo32[0] + np.arange(nx) * size[0]
    col_hi = _count_below(x0 - GRID_MARGIN, xmax, "right")  # columns [0, col_hi)
    # every (cell, edge) listing: edge by edge, then sorted by (cell, edge)
    n_rows = np.maximum(row_hi - row_lo, 0)
    rr = np.repeat(np.arange(len(real)), n_rows)  # (edge, row) pairs
    row = row_lo[rr] + np.arange(len(rr)) - np.repeat(np.cumsum(n_rows) - n_rows, n_rows)
    per = col_hi[rr]
    pair = np.repeat(np.arange(len(rr)), per)  # (edge, row, column) listings
    col = np.arange(len(pair)) - np.repeat(np.cumsum(per) - per, per)
    cell = row[pair] * nx + col
    shift = max(int(E).bit_length(), 1)
    key = np.sort((cell << shift) | real[rr[pair]])
    cell, edge = key >> shift, key & ((1 << shift) - 1)
    poly = owner[edge]
    idx = np.arange(len(key))
    start = np.ones(len(key), dtype=bool)  # first listing of its cell
    start[1:] = cell[1:] != cell[:-1]
    if np.all(owner[real][1:] >= owner[real][:-1]):
        # polygons own contiguous edge ranges in increasing id (as scene_from_json lays them out): in
        # (cell, edge) order a cell's polygons come in increasing id, so a polygon's local number is
        # the count of polygon changes since the cell's first listing, and each (cell, local word)
        # group of listings is contiguous, in edge order
        new_entry = start.copy()  # first listing of each (cell, polygon)
        new_entry[1:] |= poly[1:] != poly[:-1]
        count = np.cumsum(new_entry)
        local = count - count[np.maximum.accumulate(np.where(start, idx, 0))]
        word = local // 32
        n_words = int(word.max()) + 1
        gstart = start.copy()
        gstart[1:] |= word[1:] != word[:-1]
        pos = idx - np.maximum.accumulate(np.where(gstart, idx, 0))
    else:  # any other edge order: rank among the cell's distinct polygons, then sort by (cell, word)
        n_poly = int(owner.max()) + 1
        ukey, first_at, inverse = np.unique(cell * n_poly + poly, return_index=True, return_inverse=True)
        ucell = ukey // n_poly
        local = (np.arange(len(ukey)) - np.searchsorted(ucell, ucell, side="left"))[inverse]
        new_entry = np.zeros(len(key), dtype=bool)
        new_entry[first_at] = True
        word = local // 32
        n_words = int(word.max()) + 1
        group = cell * n_words + word
        order = np.argsort(group, kind="stable")
        gs = group[order]
        gstart = np.ones(len(gs), dtype=bool)
        gstart[1:] = gs[1:] != gs[:-1]
        pos = np.empty(len(group), dtype=np.int64)
        pos[order] = idx - np.maximum.accumulate(np.where(gstart, idx, 0))
    counts = np.bincount(cell * n_words + word, minlength=num_cells * n_words).reshape(num_cells, n_words)
    polys_per_cell = np.bincount(cell[new_entry], minlength=num_cells)
    plan.update(lo32=lo32, size32=size32, nx=nx, ny=ny, cell=cell, edge=edge, local=local, word=word, pos=pos,
                ucell=cell[new_entry], upoly=poly[new_entry], rank=local[new_entry], counts=counts,
                need_local_words=max(1, -(-int(polys_per_cell.max()) // 32)), max_polys=int(polys_per_cell.max()),
                need_region=int(counts.max()))
    return plan



def grid_fill(plan, capacity, local_words):
    """The grid arrays of a plan for `capacity` slots per cell and `local_words` words (see :func:`edge_grid`)."""
    E, num_cells = plan["E"], plan["num_cells"]
    nl = 32 * local_words
    region = capacity // local_words
    if region * local_words != capacity:
        raise SceneError(f"grid_cell_capacity: {capacity} must be a multiple of grid_local_words ({local_words})")
    table = np.full((num_cells, capacity), E, dtype=grid_index_dtype(E))
    slot_bit = np.zeros((num_cells, capacity), dtype=np.int8)
    gmap = np.full((num_cells, nl), -1, dtype=np.int16)
    if len(plan["real"]) == 0:
        return dict(grid_cells=table, grid_slot_bit=slot_bit, grid_map=gmap, grid_lo=np.zeros(2, np.float32),
                    grid_cell_size=np.ones(2, np.float32), grid_shape=np.array([1, num_cells], np.int32),
                    grid_max_count=np.zeros(local_words, np.int32))
    if plan["max_polys"] > nl:
        raise SceneError(f"grid_local_words: a grid cell meets {plan['max_polys']} polygons; raise "
                         f"scoring.grid_local_words to at least {plan['need_local_words']}")
    if plan["need_region"] > region:
        need = plan["need_region"] * local_words
        raise SceneError(f"grid_cell_capacity: a grid cell needs {need} edge slots; "
                         f"raise scoring.grid_cell_capacity to at least {need} (or scoring.grid_cells)")
    gmap[plan["ucell"], plan["rank"]] = plan["upoly"]
    col = plan["word"] * region + plan["pos"]
    table[plan["cell"], col] = plan["edge"]
    slot_bit[plan["cell"], col] = plan["local"] % 32
    max_count = np.zeros(local_words, np.int32)
    nw = plan["counts"].shape[1]
    max_count[:nw] = plan["counts"].max(axis=0)
    return dict(grid_cells=table, grid_slot_bit=slot_bit, grid_map=gmap, grid_lo=plan["lo32"],
                grid_cell_size=plan["size32"], grid_shape=np.array([plan["nx"], plan["ny"]], np.int32),
                grid_max_count=max_count)
