"""Geometry: jnp vs float64 numpy references, batched vs looped, jit vs eager, hand cases."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from resad_jax import geometry as g


# ---- float64 numpy references written independently of the library -------------------------

def ref_compose(a, b):
    c, s = math.cos(a[2]), math.sin(a[2])
    h = (a[2] + b[2] + math.pi) % (2 * math.pi) - math.pi
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], h])


def ref_to_ego(p, ego):
    c, s = math.cos(ego[2]), math.sin(ego[2])
    R = np.array([[c, -s], [s, c]])
    xy = R.T @ (np.asarray(p[:2]) - ego[:2])
    return xy


def ref_corners(box):
    x, y, h, l, w = box
    R = np.array([[math.cos(h), -math.sin(h)], [math.sin(h), math.cos(h)]])
    local = np.array([[l / 2, w / 2], [-l / 2, w / 2], [-l / 2, -w / 2], [l / 2, -w / 2]])
    return local @ R.T + np.array([x, y])


def ref_point_in_polygon(pt, poly):
    """Classic ray casting (W. R. Franklin), float64."""
    inside = False
    n = len(poly)
    j = n - 1
    for i in range(n):
        xi, yi = poly[i]
        xj, yj = poly[j]
        if (yi > pt[1]) != (yj > pt[1]):
            x_at = (xj - xi) * (pt[1] - yi) / (yj - yi) + xi
            if pt[0] < x_at:
                inside = not inside
        j = i
    return inside


def ref_boxes_overlap(a, b):
    ca, cb = ref_corners(a), ref_corners(b)
    for poly in (ca, cb):
        for i in range(4):
            e = poly[(i + 1) % 4] - poly[i]
            axis = np.array([-e[1], e[0]])
            pa, pb = ca @ axis, cb @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def random_poses(rng, n):
    return np.stack([rng.uniform(-50, 50, n), rng.uniform(-50, 50, n), rng.uniform(-np.pi, np.pi, n)], -1)


def star_polygon(rng, n_vertices):
    """A random simple polygon (star-shaped around the origin, generally concave)."""
    angles = np.sort(rng.uniform(0, 2 * np.pi, n_vertices))
    radii = rng.uniform(0.3, 1.0, n_vertices) * 5
    return np.stack([radii * np.cos(angles), radii * np.sin(angles)], -1)


# ---- tests ------------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", [0, 1, 2])
def test_se2_against_numpy_reference(seed):
    rng = np.random.default_rng(seed)
    a, b = random_poses(rng, 16), random_poses(rng, 16)
    got = np.asarray(g.se2_compose(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)))
    want = np.stack([ref_compose(x, y) for x, y in zip(a, b)])
    np.testing.assert_allclose(got[:, :2], want[:, :2], atol=1e-3)
    np.testing.assert_allclose(np.asarray(g.wrap_angle(jnp.asarray(got[:, 2] - want[:, 2]))), 0, atol=1e-5)
    # numpy path gives the float64 answer exactly
    np.testing.assert_allclose(g.se2_compose(a, b), want, atol=1e-9)
    # inverse
    ident = g.se2_compose(a, g.se2_inverse(a))
    np.testing.assert_allclose(ident, np.zeros_like(a), atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1])
def test_ego_global_round_trip_and_reference(seed):
    rng = np.random.default_rng(seed)
    ego = random_poses(rng, 5)
    pts = rng.uniform(-60, 60, (5, 7, 2))
    poses = np.concatenate([pts, rng.uniform(-3, 3, (5, 7, 1))], -1)
    local = g.to_ego_frame(pts, ego)
    want = np.stack([[ref_to_ego(p, e) for p in ps] for ps, e in zip(pts, ego)])
    np.testing.assert_allclose(local, want, atol=1e-9)
    np.testing.assert_allclose(g.to_global_frame(local, ego), pts, atol=1e-9)
    back = g.to_global_frame(g.to_ego_frame(poses, ego), ego)
    np.testing.assert_allclose(back[..., :2], poses[..., :2], atol=1e-9)
    np.testing.assert_allclose(g.wrap_angle(back[..., 2] - poses[..., 2]), 0, atol=1e-9)
    # jnp matches numpy; batched == looped; jit == eager
    j = np.asarray(g.to_ego_frame(jnp.asarray(pts, jnp.float32), jnp.asarray(ego, jnp.float32)))
    np.testing.assert_allclose(j, want, atol=2e-4)
    looped = np.stack([np.asarray(g.to_ego_frame(jnp.asarray(p, jnp.float32), jnp.asarray(e, jnp.float32)))
                       for p, e in zip(pts, ego)])
    np.testing.assert_allclose(j, looped, atol=1e-6)
    jitted = np.asarray(jax.jit(g.to_ego_frame)(jnp.asarray(pts, jnp.float32), jnp.asarray(ego, jnp.float32)))
    np.testing.assert_allclose(j, jitted, atol=1e-5)


def test_box_corners_reference_and_order():
    rng = np.random.default_rng(3)
    boxes = np.concatenate([random_poses(rng, 10), rng.uniform(1, 6, (10, 2))], -1)
    want = np.stack([ref_corners(b) for b in boxes])
    np.testing.assert_allclose(g.box_corners(boxes), want, atol=1e-9)
    np.testing.assert_allclose(np.asarray(g.box_corners(jnp.asarray(boxes, jnp.float32))), want, atol=1e-3)
    c = g.box_corners(np.array([0.0, 0.0, 0.0, 4.0, 2.0]))
    np.testing.assert_allclose(c, [[2, 1], [-2, 1], [-2, -1], [2, -1]])


@pytest.mark.parametrize(
    "a,b,expected",
    [
        ([0, 0, 0, 2, 2], [2, 0, 0, 2, 2], True),  # touching edges
        ([0, 0, 0, 2, 2], [2.001, 0, 0, 2, 2], False),  # separated by a hair
        ([0, 0, 0, 2, 2], [1 + math.sqrt(2) - 0.01, 0, math.pi / 4, 2, 2], True),  # rotated 45°, overlap
        ([0, 0, 0, 2, 2], [1 + math.sqrt(2) + 0.01, 0, math.pi / 4, 2, 2], False),  # rotated 45°, apart
        ([0, 0, 0, 10, 10], [1, 1, 0.3, 1, 1], True),  # contained
        ([0, 0, 0, 4, 1], [0, 2.4, math.pi / 2, 4, 1], True),  # T-shape crossing
        ([0, 0, 0, 4, 1], [0, 2.6, math.pi / 2, 4, 1], False),
    ],
)
def test_boxes_overlap_hand_cases(a, b, expected):
    a, b = np.array(a, float), np.array(b, float)
    assert bool(g.boxes_overlap(a, b)) is expected
    assert bool(g.boxes_overlap(b, a)) is expected
    assert bool(g.boxes_overlap(jnp.asarray(a), jnp.asarray(b))) is expected


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_boxes_overlap_random_against_reference(seed):
    rng = np.random.default_rng(seed)
    n = 200
    a = np.concatenate([rng.uniform(-4, 4, (n, 2)), rng.uniform(-3, 3, (n, 1)), rng.uniform(1, 5, (n, 2))], -1)
    b = np.concatenate([rng.uniform(-4, 4, (n, 2)), rng.uniform(-3, 3, (n, 1)), rng.uniform(1, 5, (n, 2))], -1)
    want = np.array([ref_boxes_overlap(x, y) for x, y in zip(a, b)])
    got = np.asarray(jax.jit(g.boxes_overlap)(jnp.asarray(a), jnp.asarray(b)))
    assert 0.1 < want.mean() < 0.9
    assert (got == want).mean() >= 0.99  # float32 grazing cases may flip
    np.testing.assert_array_equal(g.boxes_overlap(a, b), want)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_points_in_polygon_against_ray_casting(seed):
    rng = np.random.default_rng(seed)
    polys, masks, refs, pts_all = [], [], [], []
    V = 12
    for _ in range(6):
        nv = int(rng.integers(3, V + 1))
        poly = star_polygon(rng, nv)
        pts = rng.uniform(-5.5, 5.5, (50, 2))
        refs.append([ref_point_in_polygon(p, poly) for p in pts])
        padded = np.zeros((V, 2))
        padded[:nv] = poly
        padded[nv:] = 1e3  # garbage in padded slots must be ignored
        m = np.arange(V) < nv
        polys.append(padded), masks.append(m), pts_all.append(pts)
    polys, masks, pts_all, refs = map(np.asarray, (polys, masks, pts_all, refs))
    got_np = g.points_in_polygon(pts_all, polys, masks)
    np.testing.assert_array_equal(got_np, refs)
    got_j = np.asarray(jax.jit(g.points_in_polygon)(jnp.asarray(pts_all), jnp.asarray(polys), jnp.asarray(masks)))
    assert (got_j == refs).mean() >= 0.995
    looped = np.stack([g.points_in_polygon(p, q, m) for p, q, m in zip(pts_all, polys, masks)])
    np.testing.assert_array_equal(looped, got_np)
    assert 0.05 < refs.mean() < 0.95


def test_points_in_concave_polygon_hand_case():
    # A "U" shape: the notch is outside.
    u = np.array([[0, 0], [3, 0], [3, 3], [2, 3], [2, 1], [1, 1], [1, 3], [0, 3]], float)
    pts = np.array([[0.5, 2.0], [1.5, 2.0], [2.5, 2.0], [1.5, 0.5], [4, 1]])
    np.testing.assert_array_equal(g.points_in_polygon(pts, u), [True, False, True, True, False])


def test_segments_intersect_cases():
    P = lambda *v: np.array(v, float)
    assert g.segments_intersect(P(0, 0), P(2, 2), P(0, 2), P(2, 0))
    assert not g.segments_intersect(P(0, 0), P(1, 0), P(0, 1), P(1, 1))
    assert g.segments_intersect(P(0, 0), P(2, 0), P(1, 0), P(3, 0))  # collinear overlap
    assert g.segments_intersect(P(0, 0), P(1, 0), P(1, 0), P(1, 5))  # touching at an endpoint
    assert not g.segments_intersect(P(0, 0), P(1, 0), P(2, 0), P(3, 0))
    batched = g.segments_intersect(jnp.array([[0.0, 0], [0, 0]]), jnp.array([[2.0, 2], [1, 0]]),
                                   jnp.array([[0.0, 2], [0, 1]]), jnp.array([[2.0, 0], [1, 1]]))
    np.testing.assert_array_equal(np.asarray(batched), [True, False])


def test_polygons_overlap():
    sq = np.array([[0, 0], [2, 0], [2, 2], [0, 2]], float)
    m = np.ones(4, bool)
    assert g.polygons_overlap(sq, m, sq + 1.5, m)
    assert not g.polygons_overlap(sq, m, sq + 2.5, m)
    assert g.polygons_overlap(sq, m, sq * 0.2 + 0.5, m)  # containment, no edge crossing
    assert bool(g.polygons_overlap(jnp.asarray(sq), jnp.asarray(m), jnp.asarray(sq * 0.2 + 0.5), jnp.asarray(m)))


def test_wrap_angle():
    a = np.array([0.0, np.pi, -np.pi, 3 * np.pi, 7.0, -7.0])
    w = g.wrap_angle(a)
    assert np.all(w >= -np.pi) and np.all(w < np.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)


def test_normalize_angle_range_and_jnp():
    a = np.array([0.0, np.pi, -np.pi, 3 * np.pi, 7.0, -7.0, 1e-3])
    w = g.normalize_angle(a)
    assert np.all(np.abs(w) <= np.pi)
    np.testing.assert_array_equal(w, np.arctan2(np.sin(a), np.cos(a)))
    assert w[1] == np.pi and w[3] == pytest.approx(np.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)
    jw = np.asarray(jax.jit(g.normalize_angle)(jnp.asarray(a, jnp.float32)))  # +-pi may flip in float32
    assert np.all(np.abs(jw) <= np.float32(np.pi))
    np.testing.assert_allclose(np.cos(jw), np.cos(w), atol=1e-6)
    np.testing.assert_allclose(np.sin(jw), np.sin(w), atol=1e-6)


@pytest.mark.parametrize("seed", [0, 1])
def test_rotate_to_ego_frame_and_nuplan_order_variants(seed):
    """The NAVSIM-order variants agree with the plain functions (and the float64 references) up to
    rounding; rotate_to_ego_frame is to_ego_frame without the translation."""
    rng = np.random.default_rng(seed)
    ego = np.array([rng.uniform(-500, 500), rng.uniform(-500, 500), rng.uniform(-4, 4)])
    v = rng.normal(size=(7, 2)) * 10
    np.testing.assert_allclose(g.rotate_to_ego_frame(v, ego[2]), g.to_ego_frame(v + ego[:2], ego), atol=1e-9)
    np.testing.assert_allclose(g.rotate_to_ego_frame(v, ego[2]), [ref_to_ego(p, np.r_[0.0, 0.0, ego[2]]) for p in v],
                               atol=1e-12)
    boxes = np.concatenate([rng.uniform(-50, 50, (9, 2)), rng.uniform(-7, 7, (9, 1)), rng.uniform(0.5, 9, (9, 2))], 1)
    np.testing.assert_allclose(g.box_corners_nuplan(boxes), [ref_corners(b) for b in boxes], atol=1e-12)
    np.testing.assert_allclose(np.asarray(g.box_corners_nuplan(jnp.asarray(boxes, jnp.float32))),
                               g.box_corners(boxes), atol=1e-4)
    poses = np.concatenate([rng.uniform(-500, 500, (6, 2)), rng.uniform(-4, 4, (6, 1))], 1)
    rel = g.absolute_to_relative_poses(ego, poses)
    np.testing.assert_allclose(rel[:, :2], g.to_ego_frame(poses, ego)[:, :2], atol=1e-9)
    np.testing.assert_allclose(np.cos(rel[:, 2]), np.cos(poses[:, 2] - ego[2]), atol=1e-12)
    assert np.all(np.abs(rel[:, 2]) <= np.pi)
    np.testing.assert_allclose(g.absolute_to_relative_poses(ego, poses[0]), rel[0], atol=0)  # one pose [3]


def test_segments_cross_point_segment_d2_and_polygon_edges():
    p1, p2 = np.array([0.0, 0.0]), np.array([2.0, 0.0])
    assert g.segments_cross(p1, p2, np.array([1.0, -1.0]), np.array([1.0, 1.0]))
    assert not g.segments_cross(p1, p2, np.array([1.0, 0.0]), np.array([1.0, 1.0]))  # touching: no crossing
    assert g.segments_intersect(p1, p2, np.array([1.0, 0.0]), np.array([1.0, 1.0]))
    rng = np.random.default_rng(0)
    p, a, b = (rng.uniform(-3, 3, (200, 2)) for _ in range(3))
    want = []
    for pi, ai, bi in zip(p, a, b):
        t = min(max(np.dot(pi - ai, bi - ai) / np.dot(bi - ai, bi - ai), 0.0), 1.0)
        want.append(np.sum((pi - (ai + t * (bi - ai))) ** 2))
    np.testing.assert_allclose(g.point_segment_d2(p, a, b - a), want, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(g.point_segment_d2(jnp.asarray(p), jnp.asarray(a), jnp.asarray(b - a))), want,
                               rtol=1e-4, atol=1e-5)
    assert g.point_segment_d2(np.array([1.0, 1.0]), np.zeros(2), np.zeros(2)) == 2.0  # zero-length segment
    poly = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [9.0, 9.0]])
    start, end = g.polygon_edges(poly, np.array([True, True, True, False]))
    np.testing.assert_array_equal(end[:3], [[1.0, 0.0], [1.0, 1.0], [0.0, 0.0]])


def test_rear_axle_box():
    pose = np.array([[1.0, 2.0, 0.0], [0.0, 0.0, np.pi / 2]])
    box = g.rear_axle_box(pose, 1.5, 5.0, 2.0)
    np.testing.assert_allclose(box, [[2.5, 2.0, 0.0, 5.0, 2.0], [0.0, 1.5, np.pi / 2, 5.0, 2.0]], atol=1e-12)
    assert g.rear_axle_box(np.zeros(11), 1.5, 5.0, 2.0).shape == (5,)  # a state vector: x, y, heading first
    jbox = g.rear_axle_box(jnp.asarray(pose, jnp.float32), 1.5, 5.0, 2.0)
    assert isinstance(jbox, jax.Array) and jbox.dtype == jnp.float32
