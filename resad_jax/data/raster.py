"""OpenCV-compatible polygon / polyline rasterisation in numpy (no opencv).

NAVSIM's Transfuser BEV semantic target is painted with `cv2.fillPoly(mask, [pts], 255)` (road,
walkways, boxes) and `cv2.polylines(mask, [pts], isClosed=False, color=255, thickness=2)`
(centerlines) on a uint8 mask with integer vertices (LINE_8, shift 0). This module re-implements
the integer algorithms of OpenCV 4.x `modules/imgproc/src/drawing.cpp` (as in opencv 4.10, which
produced the fixtures: clipped poly-edges, +0.5 rounding of unclipped edges), so masks agree pixel for pixel:

- `line8`: Bresenham `LineIterator` (8-connected, left to right) with `clipLine`.
- `fill_poly`: `CollectPolyEdges` (edge outlines drawn with `line8`, edges clipped to the image)
  followed by `FillEdgeCollection` (even-odd scanline fill, 16.16 fixed point; unclipped edges start
  at vertex x + 0.5 and spans are [floor(x_left), floor(x_right)]). Vectorised over scanlines.
- `polylines`: `PolyLine` -> `ThickLine`: for thickness > 1 each segment is a 16.16 fixed-point quad
  filled by `FillConvexPoly` (outlined with `Line2`) plus filled `Circle` caps at the joints.

All functions paint `value` into `mask` [H, W] in place (rows = image y, columns = image x) and take
points as integer (x, y) pairs, like OpenCV. Points may lie outside the image.
"""

from __future__ import annotations

import math

import numpy as np

XY_SHIFT = 16
XY_ONE = 1 << XY_SHIFT


def _cdiv(a: int, b: int) -> int:
    """C/C++ integer division (truncates toward zero)."""
    q = abs(a) // abs(b)
    return q if (a >= 0) == (b >= 0) else -q


def _cdiv_np(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    q = np.abs(a) // np.abs(b)
    return np.where((a >= 0) == (b >= 0), q, -q)


def clip_line(width: int, height: int, x1: int, y1: int, x2: int, y2: int):
    """OpenCV `clipLine(Size2l, Point2l&, Point2l&)`: returns (inside, x1, y1, x2, y2)."""
    right, bottom = width - 1, height - 1
    if width <= 0 or height <= 0:
        return False, x1, y1, x2, y2
    c1 = (x1 < 0) + (x1 > right) * 2 + (y1 < 0) * 4 + (y1 > bottom) * 8
    c2 = (x2 < 0) + (x2 > right) * 2 + (y2 < 0) * 4 + (y2 > bottom) * 8
    if (c1 & c2) == 0 and (c1 | c2) != 0:
        if c1 & 12:
            a = 0 if c1 < 8 else bottom
            x1 += int(float(a - y1) * (x2 - x1) / (y2 - y1))
            y1 = a
            c1 = (x1 < 0) + (x1 > right) * 2
        if c2 & 12:
            a = 0 if c2 < 8 else bottom
            x2 += int(float(a - y2) * (x2 - x1) / (y2 - y1))
            y2 = a
            c2 = (x2 < 0) + (x2 > right) * 2
        if (c1 & c2) == 0 and (c1 | c2) != 0:
            if c1:
                a = 0 if c1 == 1 else right
                y1 += int(float(a - x1) * (y2 - y1) / (x2 - x1))
                x1 = a
                c1 = 0
            if c2:
                a = 0 if c2 == 1 else right
                y2 += int(float(a - x2) * (y2 - y1) / (x2 - x1))
                x2 = a
                c2 = 0
    return (c1 | c2) == 0, x1, y1, x2, y2


def line8_pixels(width: int, height: int, x1: int, y1: int, x2: int, y2: int):
    """Pixels (xs, ys) int64 that OpenCV's 8-connected `Line` paints (closed form of LineIterator)."""
    if not (0 <= x1 < width and 0 <= x2 < width and 0 <= y1 < height and 0 <= y2 < height):
        inside, x1, y1, x2, y2 = clip_line(width, height, x1, y1, x2, y2)
        if not inside:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
    dx, dy = x2 - x1, y2 - y1
    if dx < 0:  # left to right
        dx, dy = -dx, -dy
        x1, y1 = x2, y2
    sy = -1 if dy < 0 else 1
    dy = abs(dy)
    k = np.arange(max(dx, dy) + 1, dtype=np.int64)
    if dy > dx:  # vertical major axis
        major, minor = dy, dx
    else:
        major, minor = dx, dy
    # Bresenham with err0 = major - 2*minor, minor step when err < 0 (before the update):
    # minor offset after k steps = ceil((2*minor*k - major) / (2*major)), clipped at 0.
    if major == 0:
        m = np.zeros_like(k)
    else:
        m = np.maximum(-((major - 2 * minor * k) // (2 * major)), 0)
    if dy > dx:
        return x1 + m, y1 + sy * k
    return x1 + k, y1 + sy * m


def line8(mask: np.ndarray, p1, p2, value=255) -> None:
    """`cv2.line(mask, p1, p2, value, thickness=1, lineType=LINE_8)` for integer points."""
    h, w = mask.shape[:2]
    xs, ys = line8_pixels(w, h, int(p1[0]), int(p1[1]), int(p2[0]), int(p2[1]))
    mask[ys, xs] = value


def line8_pixels_reference(width, height, x1, y1, x2, y2):
    """Step-by-step port of LineIterator (for tests of the closed form)."""
    if not (0 <= x1 < width and 0 <= x2 < width and 0 <= y1 < height and 0 <= y2 < height):
        inside, x1, y1, x2, y2 = clip_line(width, height, x1, y1, x2, y2)
        if not inside:
            return [], []
    delta_x, delta_y = 1, 1
    dx, dy = x2 - x1, y2 - y1
    if dx < 0:
        dx, dy = -dx, -dy
        x1, y1 = x2, y2
    if dy < 0:
        dy = -dy
        delta_y = -1
    vert = dy > dx
    if vert:
        dx, dy = dy, dx
        delta_x, delta_y = delta_y, delta_x
    err = dx - (dy + dy)
    plus_delta, minus_delta = dx + dx, -(dy + dy)
    count = dx + 1
    xs, ys = [], []
    x, y = x1, y1
    for _ in range(count):
        xs.append(x)
        ys.append(y)
        step_minor = err < 0
        err += minus_delta + (plus_delta if step_minor else 0)
        if vert:
            y += delta_x
            if step_minor:
                x += delta_y
        else:
            x += delta_x
            if step_minor:
                y += delta_y
    return xs, ys


# --------------------------------------------------------------------------------------------
# fillPoly
# --------------------------------------------------------------------------------------------


def _collect_poly_edges(mask, pts, value, edges):
    """CollectPolyEdges for LINE_8, shift 0, offset 0. Appends (y0, y1, x, dx) tuples."""
    h, w = mask.shape[:2]
    n = len(pts)
    px0, py0 = int(pts[n - 1][0]), int(pts[n - 1][1])
    for i in range(n):
        px1, py1 = int(pts[i][0]), int(pts[i][1])
        # t = integer endpoints (x was shifted by 16 and rounded back: identical for shift 0).
        t0x, t0y, t1x, t1y = px0, py0, px1, py1
        xs, ys = line8_pixels(w, h, t0x, t0y, t1x, t1y)
        mask[ys, xs] = value
        c0x, c0y, c1x, c1y = px0 << XY_SHIFT, py0, px1 << XY_SHIFT, py1
        if not (0 <= t0x < w and 0 <= t1x < w and 0 <= t0y < h and 0 <= t1y < h):
            # "use clipped endpoints to create a more accurate PolyEdge" (only when they differ in y)
            _, t0x, t0y, t1x, t1y = clip_line(w, h, t0x, t0y, t1x, t1y)
            if t0y != t1y:
                c0x, c0y, c1x, c1y = t0x << XY_SHIFT, t0y, t1x << XY_SHIFT, t1y
        else:
            c0x += XY_ONE >> 1
            c1x += XY_ONE >> 1
        if py0 != py1:
            dx = _cdiv(c1x - c0x, c1y - c0y)
            if py0 < py1:
                edges.append((py0, py1, c0x + (py0 - c0y) * dx, dx))
            else:
                edges.append((py1, py0, c1x + (py1 - c1y) * dx, dx))
        px0, py0 = px1, py1


def _fill_edge_collection(mask, edges, value):
    """FillEdgeCollection (LINE_8): even-odd spans [floor(xl), floor(xr)] per scanline (x in 16.16)."""
    h, w = mask.shape[:2]
    if len(edges) < 2:
        return
    e = np.asarray(edges, dtype=np.int64)
    y0, y1, x0, dx = e[:, 0], e[:, 1], e[:, 2], e[:, 3]
    xend = x0 + (y1 - y0) * dx
    if y1.max() < 0 or y0.min() >= h or max(x0.max(), xend.max()) < 0 or min(x0.min(), xend.min()) >= (w << XY_SHIFT):
        return
    ystart = max(int(y0.min()), 0)  # rows < 0 are skipped (edges still advance: closed form below)
    yend = min(int(y1.max()), h)
    if yend <= ystart:
        return
    ys = np.arange(ystart, yend, dtype=np.int64)[:, None]
    active = (y0[None, :] <= ys) & (ys < y1[None, :])
    big = np.iinfo(np.int64).max
    xs = np.where(active, x0[None, :] + (ys - y0[None, :]) * dx[None, :], big)
    xs.sort(axis=1)
    counts = active.sum(axis=1)
    cols = np.arange(w, dtype=np.int64)[None, :]
    paint = np.zeros((len(ys), w), dtype=bool)
    for j in range(0, int(counts.max()) - 1, 2):
        ok = counts >= j + 2
        if not ok.any():
            break
        xa = xs[:, j]
        xb = np.where(ok, xs[:, j + 1], 0)
        xa = np.where(ok, xa, 0)
        x1 = xa >> XY_SHIFT  # delta = 0 for LINE_8 (x already carries +0.5 from CollectPolyEdges)
        x2 = xb >> XY_SHIFT
        good = ok & (x1 < w) & (x2 >= 0)
        x1 = np.maximum(x1, 0)
        x2 = np.minimum(x2, w - 1)
        paint |= good[:, None] & (cols >= x1[:, None]) & (cols <= x2[:, None])
    rows = mask[ystart:yend]
    rows[paint] = value


def fill_poly(mask: np.ndarray, polygons, value=255) -> None:
    """`cv2.fillPoly(mask, polygons, value)` (LINE_8, shift 0): each polygon int [V, 2] of (x, y).

    All polygons of one call share one edge collection (even-odd over all of them), as in OpenCV.
    """
    edges: list = []
    for pts in polygons:
        pts = np.asarray(pts).reshape(-1, 2)
        if len(pts) > 0:
            _collect_poly_edges(mask, pts, value, edges)
    _fill_edge_collection(mask, edges, value)


# --------------------------------------------------------------------------------------------
# polylines (thickness > 1): ThickLine -> FillConvexPoly (16.16) + Line2 + Circle
# --------------------------------------------------------------------------------------------


def _line2(mask, x1, y1, x2, y2, value):
    """Line2: fixed-point (16.16) line used to outline FillConvexPoly with shift > 0."""
    h, w = mask.shape[:2]
    inside, x1, y1, x2, y2 = clip_line(w << XY_SHIFT, h << XY_SHIFT, x1, y1, x2, y2)
    if not inside:
        return
    dx, dy = x2 - x1, y2 - y1
    ax, ay = abs(dx), abs(dy)
    if ax > ay:
        if dx < 0:
            dy = -dy
            x1, x2 = x2, x1
            y1, y2 = y2, y1
        y_step = _cdiv(dy * XY_ONE, ax | 1)
        ecount = (x2 - x1) >> XY_SHIFT
    else:
        if dy < 0:
            dx = -dx
            x1, x2 = x2, x1
            y1, y2 = y2, y1
        x_step = _cdiv(dx * XY_ONE, ay | 1)
        ecount = (y2 - y1) >> XY_SHIFT
    x1 += XY_ONE >> 1
    y1 += XY_ONE >> 1
    px = (x2 + (XY_ONE >> 1)) >> XY_SHIFT
    py = (y2 + (XY_ONE >> 1)) >> XY_SHIFT
    if 0 <= px < w and 0 <= py < h:
        mask[py, px] = value
    if ecount > 64:  # long line: vectorised
        k = np.arange(ecount + 1, dtype=np.int64)
        if ax > ay:
            xs = (x1 >> XY_SHIFT) + k
            ys = (y1 + k * y_step) >> XY_SHIFT
        else:
            ys = (y1 >> XY_SHIFT) + k
            xs = (x1 + k * x_step) >> XY_SHIFT
        ok = (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h)
        mask[ys[ok], xs[ok]] = value
        return
    if ax > ay:
        x = x1 >> XY_SHIFT
        for _ in range(ecount + 1):
            yy = y1 >> XY_SHIFT
            if 0 <= x < w and 0 <= yy < h:
                mask[yy, x] = value
            x += 1
            y1 += y_step
    else:
        y = y1 >> XY_SHIFT
        for _ in range(ecount + 1):
            xx = x1 >> XY_SHIFT
            if 0 <= xx < w and 0 <= y < h:
                mask[y, xx] = value
            y += 1
            x1 += x_step


def _hline(mask, y, x1, x2, value):
    mask[y, x1 : x2 + 1] = value


def _fill_convex_poly(mask, v, value, shift=XY_SHIFT):
    """FillConvexPoly (LINE_8) for points v (list of (x, y) ints in `shift` fixed point)."""
    h, w = mask.shape[:2]
    npts = len(v)
    delta = (1 << shift) >> 1
    delta1 = delta2 = XY_ONE >> 1
    s = XY_SHIFT - shift
    p0x, p0y = v[npts - 1][0] << s, v[npts - 1][1] << s
    xmin = xmax = v[0][0]
    ymin = ymax = v[0][1]
    imin = 0
    for i in range(npts):
        px, py = v[i]
        if py < ymin:
            ymin = py
            imin = i
        ymax = max(ymax, py)
        xmax = max(xmax, px)
        xmin = min(xmin, px)
        px <<= s
        py <<= s
        if shift == 0:
            line8(mask, (p0x >> XY_SHIFT, p0y >> XY_SHIFT), (px >> XY_SHIFT, py >> XY_SHIFT), value)
        else:
            _line2(mask, p0x, p0y, px, py, value)
        p0x, p0y = px, py
    xmin = (xmin + delta) >> shift
    xmax = (xmax + delta) >> shift
    ymin = (ymin + delta) >> shift
    ymax = (ymax + delta) >> shift
    if npts < 3 or xmax < 0 or ymax < 0 or xmin >= w or ymin >= h:
        return
    ymax = min(ymax, h - 1)
    e_idx = [imin, imin]
    e_di = [1, npts - 1]
    e_x = [-XY_ONE, -XY_ONE]
    e_dx = [0, 0]
    e_ye = [ymin, ymin]
    y = ymin
    edges = npts
    while True:
        for i in range(2):
            if y >= e_ye[i]:
                idx0 = e_idx[i]
                di = e_di[i]
                idx = idx0 + di
                if idx >= npts:
                    idx -= npts
                while True:
                    cond = edges > 0
                    edges -= 1
                    if not cond:
                        break
                    ty = (v[idx][1] + delta) >> shift
                    if ty > y:
                        xs = v[idx0][0] << s
                        xe = v[idx][0] << s
                        e_ye[i] = ty
                        e_dx[i] = _cdiv((xe - xs) * 2 + (ty - y), 2 * (ty - y))
                        e_x[i] = xs
                        e_idx[i] = idx
                        break
                    idx0 = idx
                    idx += di
                    if idx >= npts:
                        idx -= npts
        if edges < 0:
            break
        if y >= 0:
            left, right = (1, 0) if e_x[0] > e_x[1] else (0, 1)
            xx1 = (e_x[left] + delta1) >> XY_SHIFT
            xx2 = (e_x[right] + delta2) >> XY_SHIFT
            if xx2 >= 0 and xx1 < w:
                xx1 = max(xx1, 0)
                xx2 = min(xx2, w - 1)
                _hline(mask, y, xx1, xx2, value)
        e_x[0] += e_dx[0]
        e_x[1] += e_dx[1]
        y += 1
        if y > ymax:
            break


def _circle_filled(mask, cx, cy, radius, value):
    """Circle(img, center, radius, color, fill=1) (Bresenham midpoint with horizontal spans)."""
    h, w = mask.shape[:2]
    err, dx, dy, plus, minus = 0, radius, 0, 1, (radius << 1) - 1
    while dx >= dy:
        y11, y12, y21, y22 = cy - dy, cy + dy, cy - dx, cy + dx
        x11, x12, x21, x22 = cx - dx, cx + dx, cx - dy, cx + dy
        if x11 < w and x12 >= 0 and y21 < h and y22 >= 0:
            a1, a2 = max(x11, 0), min(x12, w - 1)
            if 0 <= y11 < h:
                _hline(mask, y11, a1, a2, value)
            if 0 <= y12 < h:
                _hline(mask, y12, a1, a2, value)
            if x21 < w and x22 >= 0:
                b1, b2 = max(x21, 0), min(x22, w - 1)
                if 0 <= y21 < h:
                    _hline(mask, y21, b1, b2, value)
                if 0 <= y22 < h:
                    _hline(mask, y22, b1, b2, value)
        dy += 1
        err += plus
        plus += 2
        m = (1 if err <= 0 else 0) - 1
        err -= minus & m
        dx += m
        minus -= m & 2


def _thick_line(mask, p0, p1, thickness, flags, value):
    """ThickLine for shift 0 integer points, LINE_8."""
    p0x, p0y = int(p0[0]) << XY_SHIFT, int(p0[1]) << XY_SHIFT
    p1x, p1y = int(p1[0]) << XY_SHIFT, int(p1[1]) << XY_SHIFT
    if thickness <= 1:
        line8(mask, (int(p0[0]), int(p0[1])), (int(p1[0]), int(p1[1])), value)
        return
    dx = (p0x - p1x) / XY_ONE
    dy = (p1y - p0y) / XY_ONE
    r = dx * dx + dy * dy
    odd = thickness & 1
    thick = thickness << (XY_SHIFT - 1)
    if abs(r) > 2.220446049250313e-16:
        r = (thick + odd * XY_ONE * 0.5) / math.sqrt(r)
        dpx = round(dy * r)  # cvRound: round half to even
        dpy = round(dx * r)
        quad = [(p0x + dpx, p0y + dpy), (p0x - dpx, p0y - dpy), (p1x - dpx, p1y - dpy), (p1x + dpx, p1y + dpy)]
        _fill_convex_poly(mask, quad, value, XY_SHIFT)
    radius = (thick + (XY_ONE >> 1)) >> XY_SHIFT
    cx, cy = p0x, p0y
    for i in range(2):
        if flags & (i + 1):
            _circle_filled(mask, (cx + (XY_ONE >> 1)) >> XY_SHIFT, (cy + (XY_ONE >> 1)) >> XY_SHIFT, radius, value)
        cx, cy = p1x, p1y


def polylines(mask: np.ndarray, polylines_pts, is_closed: bool = False, value=255, thickness: int = 1) -> None:
    """`cv2.polylines(mask, polylines_pts, is_closed, value, thickness)` (LINE_8, shift 0)."""
    h, w = mask.shape[:2]
    margin = thickness + 2  # a segment's quad and round caps stay within this many pixels of it
    for pts in polylines_pts:
        pts = np.asarray(pts).reshape(-1, 2).astype(np.int64)
        n = len(pts)
        if n <= 0:
            continue
        i = n - 1 if is_closed else 0
        flags = 2 + (0 if is_closed else 1)
        p0 = tuple(int(v) for v in pts[i])
        for i in range(0 if is_closed else 1, n):
            p = (int(pts[i][0]), int(pts[i][1]))
            if not (max(p0[0], p[0]) < -margin or min(p0[0], p[0]) >= w + margin
                    or max(p0[1], p[1]) < -margin or min(p0[1], p[1]) >= h + margin):
                _thick_line(mask, p0, p, thickness, flags, value)
            p0 = p
            flags = 2
