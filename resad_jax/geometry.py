"""SE(2) and polygon geometry, written once for numpy and jax.numpy.

Every function takes arrays of either kind and an optional `xp=` array namespace.
By default the namespace is inferred: if any argument is a jax array (or tracer)
the result is jnp, otherwise numpy. The data pipeline (numpy, in grain workers)
and the jnp scorer / model therefore share one implementation. Numpy only (float64,
no `xp=`): the polygon sets (`PolygonSet` and shapely's predicates on them, for the
host-side scene build of `resad_jax.pdm.build`) and `absolute_to_relative_poses`.

Conventions:
  * A pose is `[..., 3] = (x, y, heading)`, heading in radians, counter-clockwise
    from +x. A box is `[..., 5] = (x, y, heading, length, width)` with (x, y) its centre.
  * "ego frame": x forward along the ego heading, y to the left, origin at the ego pose.
  * All functions broadcast over arbitrary leading dimensions.
"""

from __future__ import annotations

import numpy as np


def _is_jax(x) -> bool:
    mod = type(x).__module__
    return mod.startswith("jax") or mod.startswith("jaxlib")


def array_namespace(*arrays):
    """jnp if any argument is a jax array or tracer, else numpy."""
    for a in arrays:
        if _is_jax(a):
            import jax.numpy as jnp

            return jnp
    return np


def _ns(xp, *arrays):
    return xp if xp is not None else array_namespace(*arrays)


# ---------------------------------------------------------------------------
# Angles and SE(2)
# ---------------------------------------------------------------------------


def wrap_angle(angle, xp=None):
    """Wraps angles to [-pi, pi) (modulo; nuPlan's `principal_value`)."""
    xp = _ns(xp, angle)
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


def normalize_angle(angle, xp=None):
    """Wraps angles to [-pi, pi] as atan2(sin, cos) (nuPlan's / NAVSIM's `normalize_angle`; +-pi
    both occur, depending on the sign of the rounded sine).

    Not interchangeable with :func:`wrap_angle` bit for bit (other range end, other rounding):
    code that reproduces a NAVSIM computation uses the variant NAVSIM's code uses there.
    """
    xp = _ns(xp, angle)
    return xp.arctan2(xp.sin(angle), xp.cos(angle))


def se2_compose(a, b, xp=None):
    """Pose composition a ∘ b: `b` expressed in the frame of `a` -> in a's parent frame.

    Args:
      a, b: poses `[..., 3]`.
    Returns:
      `[..., 3]`, heading wrapped to [-pi, pi).
    """
    xp = _ns(xp, a, b)
    c, s = xp.cos(a[..., 2]), xp.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    h = wrap_angle(a[..., 2] + b[..., 2], xp=xp)
    return xp.stack([x, y, h], axis=-1)


def se2_inverse(p, xp=None):
    """Inverse pose: se2_compose(p, se2_inverse(p)) == identity."""
    xp = _ns(xp, p)
    c, s = xp.cos(p[..., 2]), xp.sin(p[..., 2])
    x = -(c * p[..., 0] + s * p[..., 1])
    y = s * p[..., 0] - c * p[..., 1]
    return xp.stack([x, y, wrap_angle(-p[..., 2], xp=xp)], axis=-1)


def transform_points(points, pose, xp=None):
    """Maps points given in the local frame of `pose` into the pose's parent frame.

    Args:
      points: `[..., N, 2]` local coordinates.
      pose: `[..., 3]`, broadcast against the leading dims of `points`.
    Returns:
      `[..., N, 2]`.
    """
    xp = _ns(xp, points, pose)
    c = xp.cos(pose[..., 2])[..., None]
    s = xp.sin(pose[..., 2])[..., None]
    x = pose[..., 0][..., None] + c * points[..., 0] - s * points[..., 1]
    y = pose[..., 1][..., None] + s * points[..., 0] + c * points[..., 1]
    return xp.stack([x, y], axis=-1)


def _inverse_transform_points(points, pose, xp):
    c = xp.cos(pose[..., 2])[..., None]
    s = xp.sin(pose[..., 2])[..., None]
    dx = points[..., 0] - pose[..., 0][..., None]
    dy = points[..., 1] - pose[..., 1][..., None]
    return xp.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


def rotate_to_ego_frame(vectors, ego_heading, xp=None):
    """Free vectors (velocities, displacements) `[..., 2]` in the global frame -> the ego frame of an
    ego whose heading is `ego_heading` (scalar or broadcast against `vectors[..., 0]`): rotation by
    -heading, no translation."""
    xp = _ns(xp, vectors, ego_heading)
    c, s = xp.cos(ego_heading), xp.sin(ego_heading)
    return xp.stack([c * vectors[..., 0] + s * vectors[..., 1], -s * vectors[..., 0] + c * vectors[..., 1]], axis=-1)


def to_ego_frame(x_global, ego_pose, xp=None):
    """Global points `[..., N, 2]` or poses `[..., N, 3]` -> the ego frame of `ego_pose [..., 3]`."""
    xp = _ns(xp, x_global, ego_pose)
    xy = _inverse_transform_points(x_global[..., :2], ego_pose, xp)
    if x_global.shape[-1] == 2:
        return xy
    h = wrap_angle(x_global[..., 2] - ego_pose[..., 2][..., None], xp=xp)
    return xp.concatenate([xy, h[..., None]], axis=-1)


def to_global_frame(x_ego, ego_pose, xp=None):
    """Ego-frame points `[..., N, 2]` or poses `[..., N, 3]` -> global; inverse of `to_ego_frame`."""
    xp = _ns(xp, x_ego, ego_pose)
    xy = transform_points(x_ego[..., :2], ego_pose, xp=xp)
    if x_ego.shape[-1] == 2:
        return xy
    h = wrap_angle(x_ego[..., 2] + ego_pose[..., 2][..., None], xp=xp)
    return xp.concatenate([xy, h[..., None]], axis=-1)


# ---------------------------------------------------------------------------
# Boxes and polygons
# ---------------------------------------------------------------------------


def rear_axle_box(pose, rear_to_centre, length, width, xp=None):
    """The footprint box of a vehicle from its rear-axle pose.

    Args:
      pose: `[..., 3]` rear-axle poses (a longer state vector is fine: its first three entries are used).
      rear_to_centre: distance rear axle -> box centre along the heading; length, width: box size.
    Returns:
      `[..., 5]` = (centre x, y, heading, length, width).
    """
    xp = _ns(xp, pose)
    h = pose[..., 2]
    c, s = xp.cos(h), xp.sin(h)
    return xp.stack([pose[..., 0] + rear_to_centre * c, pose[..., 1] + rear_to_centre * s, h,
                     xp.full_like(h, length), xp.full_like(h, width)], axis=-1)


def box_corners(boxes, xp=None):
    """Corners of oriented boxes.

    Args:
      boxes: `[..., 5]` = (x, y, heading, length, width).
    Returns:
      `[..., 4, 2]` in the order front-left, rear-left, rear-right, front-right
      (counter-clockwise).
    """
    xp = _ns(xp, boxes)
    half_l = boxes[..., 3] / 2.0
    half_w = boxes[..., 4] / 2.0
    local = xp.stack(
        [
            xp.stack([half_l, half_w], axis=-1),
            xp.stack([-half_l, half_w], axis=-1),
            xp.stack([-half_l, -half_w], axis=-1),
            xp.stack([half_l, -half_w], axis=-1),
        ],
        axis=-2,
    )
    return transform_points(local, boxes[..., :3], xp=xp)


def _project(corners, axis, xp):
    # corners [..., 4, 2], axis [..., 2] -> min, max [...]
    proj = xp.sum(corners * axis[..., None, :], axis=-1)
    return xp.min(proj, axis=-1), xp.max(proj, axis=-1)


def boxes_overlap(a, b, xp=None):
    """Separating-axis test for two oriented boxes; touching counts as overlapping.

    Args:
      a, b: `[..., 5]` boxes (broadcast against each other).
    Returns:
      `[...]` bool.
    """
    xp = _ns(xp, a, b)
    ca = box_corners(a, xp=xp)
    cb = box_corners(b, xp=xp)
    ca, cb = xp.broadcast_arrays(ca, cb)
    separated = None
    for heading in (a[..., 2], b[..., 2]):
        for angle in (heading, heading + np.pi / 2):
            axis = xp.stack([xp.cos(angle), xp.sin(angle)], axis=-1)
            axis = xp.broadcast_to(axis, ca.shape[:-2] + (2,))
            amin, amax = _project(ca, axis, xp)
            bmin, bmax = _project(cb, axis, xp)
            sep = (amax < bmin) | (bmax < amin)
            separated = sep if separated is None else (separated | sep)
    return ~separated


def points_in_polygon(points, polygon, vertex_mask=None, xp=None):
    """Even-odd (ray casting) point-in-polygon for padded polygons.

    Args:
      points: `[..., N, 2]`.
      polygon: `[..., V, 2]` vertices in order (closed implicitly; no repeated last vertex
        needed). Padded vertices are ignored where `vertex_mask` is False; the valid
        vertices must come first.
      vertex_mask: `[..., V]` bool, or None (all valid).
    Returns:
      `[..., N]` bool. Points exactly on an edge may fall on either side.
    """
    xp = _ns(xp, points, polygon, vertex_mask)
    if vertex_mask is None:
        vertex_mask = xp.ones(polygon.shape[:-1], dtype=bool)
    # Edge i goes from vertex i to the next valid vertex (wrapping to vertex 0 after the last valid).
    p1, p2 = polygon_edges(polygon, vertex_mask, xp=xp)
    x1, y1 = p1[..., None, :, 0], p1[..., None, :, 1]  # [..., 1, V]
    x2, y2 = p2[..., None, :, 0], p2[..., None, :, 1]
    px, py = points[..., :, None, 0], points[..., :, None, 1]  # [..., N, 1]
    hit = _ray_hits(px, py, x1, y1, x2, y2, xp) & vertex_mask[..., None, :]
    return (xp.sum(hit.astype(np.int32), axis=-1) % 2) == 1


def _ray_hits(px, py, x1, y1, x2, y2, xp):
    """Whether the +x ray from (px, py) crosses the edge (x1, y1)-(x2, y2) (the even-odd rule's
    count; a point on the edge may fall on either side). All arguments broadcast."""
    crosses = (y1 > py) != (y2 > py)
    dy = xp.where(y2 - y1 == 0, 1.0, y2 - y1)
    x_at = x1 + (py - y1) * (x2 - x1) / dy
    return crosses & (px < x_at)


def point_segment_d2(p, a, ab, ab2=None, xp=None):
    """Squared distance of points to segments (the nearest point of each segment; a zero-length
    segment is its start point).

    Args:
      p: `[..., 2]` points; a: `[..., 2]` segment starts; ab: `[..., 2]` segment vectors (end - start);
        ab2: `|ab|^2` `[...]` if already at hand. All broadcast.
    Returns:
      `[...]`.
    """
    xp = _ns(xp, p, a, ab)
    if ab2 is None:
        ab2 = xp.sum(ab * ab, axis=-1)
    t = xp.clip(xp.sum((p - a) * ab, axis=-1) / xp.where(ab2 > 0, ab2, 1.0), 0.0, 1.0)
    return xp.sum((p - (a + t[..., None] * ab)) ** 2, axis=-1)


def _orient(ax, ay, bx, by, cx, cy):
    return (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)


def _orientations(p1, p2, q1, q2):
    """Signed areas (q1, q2, p1), (q1, q2, p2), (p1, p2, q1), (p1, p2, q2)."""
    d1 = _orient(q1[..., 0], q1[..., 1], q2[..., 0], q2[..., 1], p1[..., 0], p1[..., 1])
    d2 = _orient(q1[..., 0], q1[..., 1], q2[..., 0], q2[..., 1], p2[..., 0], p2[..., 1])
    d3 = _orient(p1[..., 0], p1[..., 1], p2[..., 0], p2[..., 1], q1[..., 0], q1[..., 1])
    d4 = _orient(p1[..., 0], p1[..., 1], p2[..., 0], p2[..., 1], q2[..., 0], q2[..., 1])
    return d1, d2, d3, d4


def _proper_crossing(d1, d2, d3, d4):
    return (((d1 > 0) & (d2 < 0)) | ((d1 < 0) & (d2 > 0))) & (((d3 > 0) & (d4 < 0)) | ((d3 < 0) & (d4 > 0)))


def segments_cross(p1, p2, q1, q2, xp=None):
    """Whether segments p1-p2 and q1-q2 cross properly (each strictly separates the other's end
    points; touching and collinear overlap excluded, unlike :func:`segments_intersect`).

    Args:
      p1, p2, q1, q2: `[..., 2]` (broadcast).
    Returns:
      `[...]` bool.
    """
    return _proper_crossing(*_orientations(p1, p2, q1, q2))


def segments_intersect(p1, p2, q1, q2, xp=None):
    """Whether segments p1-p2 and q1-q2 intersect (touching and collinear overlap included).

    Args:
      p1, p2, q1, q2: `[..., 2]` (broadcast).
    Returns:
      `[...]` bool.
    """
    xp = _ns(xp, p1, p2, q1, q2)
    d1, d2, d3, d4 = _orientations(p1, p2, q1, q2)
    proper = _proper_crossing(d1, d2, d3, d4)

    def on_segment(a, b, c):  # c collinear with a-b and within its bounding box
        return (
            (xp.minimum(a[..., 0], b[..., 0]) <= c[..., 0])
            & (c[..., 0] <= xp.maximum(a[..., 0], b[..., 0]))
            & (xp.minimum(a[..., 1], b[..., 1]) <= c[..., 1])
            & (c[..., 1] <= xp.maximum(a[..., 1], b[..., 1]))
        )

    touch = (
        ((d1 == 0) & on_segment(q1, q2, p1))
        | ((d2 == 0) & on_segment(q1, q2, p2))
        | ((d3 == 0) & on_segment(p1, p2, q1))
        | ((d4 == 0) & on_segment(p1, p2, q2))
    )
    return proper | touch


def polygon_edges(polygon, vertex_mask, xp=None):
    """Edges of padded closed polygons: `(start, end)`, each `[..., V, 2]`; edge i goes from vertex i
    to the next valid vertex (the last valid one wraps to vertex 0). The valid vertices must come
    first; edges starting at a padded vertex are meaningless (mask them with `vertex_mask`)."""
    xp = _ns(xp, polygon, vertex_mask)
    V = polygon.shape[-2]
    count = xp.sum(vertex_mask.astype(np.int32), axis=-1)
    idx = xp.arange(V)
    nxt = xp.where(idx + 1 < count[..., None], idx + 1, 0)
    p2 = xp.take_along_axis(polygon, xp.broadcast_to(nxt[..., None], polygon.shape).astype(np.int32), axis=-2)
    return polygon, p2


def polygons_overlap(a, mask_a, b, mask_b, xp=None):
    """Whether two simple (possibly concave) padded polygons overlap or touch.

    True if any pair of edges intersects, or one polygon's first vertex lies inside the other
    (containment).

    Args:
      a: `[..., V, 2]`, mask_a `[..., V]`; b: `[..., W, 2]`, mask_b `[..., W]` (leading dims broadcast).
    Returns:
      `[...]` bool.
    """
    xp = _ns(xp, a, b, mask_a, mask_b)
    a1, a2 = polygon_edges(a, mask_a, xp=xp)
    b1, b2 = polygon_edges(b, mask_b, xp=xp)
    hit = segments_intersect(a1[..., :, None, :], a2[..., :, None, :], b1[..., None, :, :], b2[..., None, :, :], xp=xp)
    hit = hit & mask_a[..., :, None] & mask_b[..., None, :]
    edges = xp.any(hit, axis=(-2, -1))
    a_in_b = points_in_polygon(a[..., :1, :], b, mask_b, xp=xp)[..., 0]
    b_in_a = points_in_polygon(b[..., :1, :], a, mask_a, xp=xp)[..., 0]
    return edges | a_in_b | b_in_a


# ---------------------------------------------------------------------------
# Polygon sets (host side, float64 numpy): shapely's point / polygon predicates, vectorized
# ---------------------------------------------------------------------------

TOUCH_EPS = 1e-9  # [m] shapely `intersects` of two polygons / a point and a polygon: distance <= this
BOX_MARGIN = 1e-6  # [m] bounding boxes further apart than this cannot touch (>> TOUCH_EPS + rounding)


class PolygonSet:
    """Simple polygons (open rings `[n_i, 2]`, float64) concatenated for vectorized tests.

    `v [N, 2]` are the vertices, `w [N, 2]` each vertex's successor on its ring (edge k runs from
    v[k] to w[k]), `owner [N]` the polygon of each vertex, `start [n]` / `count [n]` each polygon's
    first vertex and vertex count. Every per-polygon quantity is a segmented reduction
    (`np.*.reduceat` over `start`), so no test loops over polygons in Python."""

    def __init__(self, v, count):
        self.v = np.asarray(v, dtype=np.float64).reshape(-1, 2)
        self.count = np.asarray(count, dtype=np.int64)
        self.n = len(self.count)
        self.start = np.cumsum(self.count) - self.count
        nxt = np.arange(len(self.v)) + 1
        if self.n:
            nxt[self.start + self.count - 1] = self.start
        self.w = self.v[nxt]
        self.owner = np.repeat(np.arange(self.n), self.count)

    @classmethod
    def of(cls, polys) -> "PolygonSet":
        """The set of the rings `polys` (each `[n_i, 2]`), in that order."""
        polys = list(polys)
        count = np.fromiter(map(len, polys), np.int64, len(polys))
        return cls(np.concatenate(polys, axis=0) if polys else np.zeros((0, 2)), count)

    def take(self, idx) -> "PolygonSet":
        """The polygons `idx` (in that order)."""
        idx = np.asarray(idx, dtype=np.int64)
        cnt = self.count[idx]
        new_start = np.cumsum(cnt) - cnt
        vi = np.arange(int(cnt.sum())) + np.repeat(self.start[idx] - new_start, cnt)
        return PolygonSet(self.v[vi], cnt)

    def with_vertices(self, v) -> "PolygonSet":
        """Same rings, vertices replaced (e.g. moved to another frame)."""
        return PolygonSet(v, self.count)

    def bounds(self):
        """Per-polygon axis-aligned boxes lo, hi `[n, 2]`."""
        return np.minimum.reduceat(self.v, self.start, axis=0), np.maximum.reduceat(self.v, self.start, axis=0)

    def split(self):
        """The polygons as a list of `[n_i, 2]` arrays (views)."""
        return np.split(self.v, self.start[1:]) if self.n else []


def _segment_distance(px, py, ax, ay, bx, by):
    """Distance of points (px, py) to segments (ax, ay)-(bx, by) (arguments broadcast; float64).

    Not :func:`point_segment_d2` (another operation order): the scene build's distances and their
    ties are fixed by this one."""
    abx, aby = bx - ax, by - ay
    denom = abx * abx + aby * aby
    degenerate = denom == 0
    t = np.clip(((px - ax) * abx + (py - ay) * aby) / np.where(degenerate, 1.0, denom), 0.0, 1.0)
    t = np.where(degenerate, 0.0, t)
    return np.hypot(ax + t * abx - px, ay + t * aby - py)


def point_in_polygon_set(pt, ps: PolygonSet):
    """Even-odd test of one point `[2]` against every polygon of `ps` -> `[n]` bool."""
    if ps.n == 0:
        return np.zeros(0, bool)
    hits = _ray_hits(pt[0], pt[1], ps.v[:, 0], ps.v[:, 1], ps.w[:, 0], ps.w[:, 1], np)
    return np.add.reduceat(hits.astype(np.int64), ps.start) % 2 == 1


def point_polygon_set_distance(pt, ps: PolygonSet):
    """shapely `distance` [m] of one point `[2]` to every polygon of `ps` (0 inside or on the
    boundary) -> `[n]`."""
    pt = np.asarray(pt, dtype=np.float64)
    if ps.n == 0:
        return np.zeros(0)
    d = _segment_distance(pt[0], pt[1], ps.v[:, 0], ps.v[:, 1], ps.w[:, 0], ps.w[:, 1])
    return np.where(point_in_polygon_set(pt, ps), 0.0, np.minimum.reduceat(d, ps.start))


def polygon_set_distance(ps: PolygonSet, poly):
    """shapely `distance` [m] between every polygon of `ps` and the simple polygon `poly [Q, 2]` (0
    when they touch or overlap) -> `[n]`: 0 when the first vertex of either lies inside the other
    or an edge pair crosses (the orientation test below, which also counts some touching pairs;
    those have distance 0 anyway), else the smallest vertex-to-edge distance; all edge pairs at once."""
    if ps.n == 0:
        return np.zeros(0)
    q = np.asarray(poly, dtype=np.float64)
    qn = np.roll(q, -1, axis=0)
    first_in_q = points_in_polygon(ps.v[ps.start], q, xp=np)  # [n]
    q_in = point_in_polygon_set(q[0], ps)  # [n]
    v, w = ps.v[:, None, :], ps.w[:, None, :]  # [N, 1, 2]
    a, b = q[None], qn[None]  # [1, Q, 2]
    d1, d2, d3, d4 = _orientations(v, w, a, b)
    cross = ((d1 > 0) != (d2 > 0)) & ((d3 > 0) != (d4 > 0)) & (d1 * d2 <= 0) & (d3 * d4 <= 0)
    d = np.minimum(_segment_distance(v[..., 0], v[..., 1], a[..., 0], a[..., 1], b[..., 0], b[..., 1]),
                   _segment_distance(a[..., 0], a[..., 1], v[..., 0], v[..., 1], w[..., 0], w[..., 1]))  # [N, Q]
    any_cross = np.add.reduceat(np.any(cross, axis=1).astype(np.int64), ps.start) > 0
    best = np.minimum.reduceat(np.min(d, axis=1), ps.start)
    return np.where(first_in_q | q_in | any_cross, 0.0, best)


def polygon_set_touches(ps: PolygonSet, poly):
    """`[n]` bool: `polygon_set_distance(ps, poly) <= TOUCH_EPS` (shapely `intersects`), computed
    exactly only for the polygons whose bounding box comes within BOX_MARGIN of `poly`'s (the others
    are > BOX_MARGIN away, so cannot touch)."""
    out = np.zeros(ps.n, dtype=bool)
    if ps.n == 0:
        return out
    q = np.asarray(poly, dtype=np.float64)
    lo, hi = ps.bounds()
    cand = np.nonzero(np.all(hi >= q.min(0) - BOX_MARGIN, axis=1) & np.all(lo <= q.max(0) + BOX_MARGIN, axis=1))[0]
    if len(cand):
        out[cand] = polygon_set_distance(ps.take(cand), q) <= TOUCH_EPS
    return out


def polygon_intersection_area(a, b, resolution: float = 0.1) -> float:
    """Approximate intersection area [m^2] of two simple polygons `[n, 2]` / `[m, 2]` (float64), by
    counting the centres of a `resolution` [m] grid that lie in both."""
    lo = np.maximum(a.min(0), b.min(0))
    hi = np.minimum(a.max(0), b.max(0))
    if np.any(hi <= lo):
        return 0.0
    xs = np.arange(lo[0] + resolution / 2, hi[0], resolution)
    ys = np.arange(lo[1] + resolution / 2, hi[1], resolution)
    if len(xs) == 0 or len(ys) == 0:
        return 0.0
    gx, gy = np.meshgrid(xs, ys)
    pts = np.stack([gx.ravel(), gy.ravel()], -1)
    inside = points_in_polygon(pts, a, xp=np) & points_in_polygon(pts, b, xp=np)
    return float(np.sum(inside) * resolution**2)


def polyline_headings(points):
    """nuPlan discrete-path headings of a polyline `[n, 2]` -> `[n]` (rad): the direction to the next
    point; the last point repeats the last segment's."""
    d = np.diff(points, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([h, h[-1:]])


def polyline_length(points) -> float:
    """Length [m] of a polyline `[n, 2]`."""
    return float(np.sum(np.hypot(*np.diff(points, axis=0).T)))


# ---------------------------------------------------------------------------
# NAVSIM / nuPlan operation order (float64 numpy reference code reproduced to the last bit)
# ---------------------------------------------------------------------------


def box_corners_nuplan(boxes, xp=None):
    """Corners of oriented boxes in nuPlan's `OrientedBox.geometry` operation order.

    Same corners as :func:`box_corners` up to rounding, but computed as nuPlan does (translate
    along the heading, then along heading + pi/2), so the BEV rasters built from them match
    NAVSIM's pixel for pixel.

    Args:
      boxes: `[..., 5]` = (x, y, heading, length, width).
    Returns:
      `[..., 4, 2]`: front-left, rear-left, rear-right, front-right.
    """
    xp = _ns(xp, boxes)
    h = boxes[..., 2][..., None]
    c, s = xp.cos(h), xp.sin(h)
    cl, sl = xp.cos(h + np.pi / 2.0), xp.sin(h + np.pi / 2.0)
    half_l = boxes[..., 3] / 2.0
    half_w = boxes[..., 4] / 2.0
    lon = xp.stack([half_l, -half_l, -half_l, half_l], axis=-1)
    lat = xp.stack([half_w, half_w, -half_w, -half_w], axis=-1)
    x = (boxes[..., 0][..., None] + lon * c) + lat * cl
    y = (boxes[..., 1][..., None] + lon * s) + lat * sl
    return xp.stack([x, y], axis=-1)


def absolute_to_relative_poses(origin, poses):
    """Global poses `[..., 3]` -> poses relative to `origin` `[3]` (numpy float64).

    NAVSIM's `convert_absolute_to_relative_se2_array` in its operation order (a rotation-matrix
    product, then :func:`normalize_angle` of the heading difference), so trajectory targets agree
    with NAVSIM's to the last bit. Same poses as :func:`to_ego_frame` up to rounding.
    """
    origin = np.asarray(origin, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64)
    theta = -origin[2]
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]], dtype=np.float64)
    rel = poses - origin[None, :] if poses.ndim == 2 else poses - origin
    rel = np.array(rel, dtype=np.float64)
    rel[..., :2] = rel[..., :2] @ rot.T
    rel[..., 2] = normalize_angle(rel[..., 2], xp=np)
    return rel
