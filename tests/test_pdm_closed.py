"""PDM-Closed (resad_jax/pdm/pdm_closed.py): primitives against float64 numpy / hand-derived values,
and the reference trajectories of the public fixtures."""

import json
import math

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from resad_jax.pdm import pdm_closed as pc


# ---------------------------------------------------------------- primitives


def _np_path(xyh, offset):
    th = xyh[:, 2] + np.pi / 2
    x = xyh[:, 0] + np.cos(th) * offset
    y = xyh[:, 1] + np.sin(th) * offset
    prog = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
    return np.stack([x, y, np.unwrap(xyh[:, 2])], -1), prog


def _curve(n=12):
    s = np.linspace(0, 60, n)
    x, y = s, 0.004 * s**2
    h = np.arctan2(np.gradient(y), np.gradient(x))
    return np.stack([x, y, h], -1)


@pytest.mark.parametrize("offset", [0.0, -1.0, 1.0])
def test_path_interpolate_and_project_match_numpy(offset):
    cl = _curve()
    P = 20
    pad = np.zeros((P, 3))
    pad[: len(cl)] = cl
    mask = np.arange(P) < len(cl)
    path = jax.jit(pc.make_path)(jnp.asarray(pad), jnp.asarray(mask), offset)
    ref_xyh, ref_prog = _np_path(cl, offset)
    np.testing.assert_allclose(np.asarray(path.progress)[: len(cl)], ref_prog, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(float(path.length), ref_prog[-1], rtol=1e-6)
    # interpolation (scipy interp1d on progress, clipped to [1e-5, length])
    d = np.array([-3.0, 0.0, 7.3, 21.0, 33.3, ref_prog[-1] + 5.0])
    got = np.asarray(jax.jit(pc.path_interpolate)(path, jnp.asarray(d)))
    dc = np.clip(d, 1e-5, ref_prog[-1])
    exp = np.stack([np.interp(dc, ref_prog, ref_xyh[:, c]) for c in range(3)], -1)
    exp[:, 2] = np.arctan2(np.sin(exp[:, 2]), np.cos(exp[:, 2]))
    np.testing.assert_allclose(got, exp, atol=2e-4)
    # projection: brute force nearest point on the polyline
    pts = np.array([[5.0, 3.0], [30.0, -2.0], [-4.0, 1.0], [70.0, 20.0]])
    got_p = np.asarray(jax.jit(pc.path_project)(path, jnp.asarray(pts)))
    for p, g in zip(pts, got_p):
        best, arc = np.inf, 0.0
        for i in range(len(cl) - 1):
            a, b = ref_xyh[i, :2], ref_xyh[i + 1, :2]
            ab = b - a
            t = np.clip((p - a) @ ab / (ab @ ab), 0, 1)
            dist = np.linalg.norm(a + t * ab - p)
            if dist < best:
                best, arc = dist, ref_prog[i] + t * np.linalg.norm(ab)
        assert abs(g - arc) < 1e-3


def test_polygon_distance_hand_values():
    pdist = jax.jit(pc.polygon_distance)
    sq = lambda cx, cy, h: jnp.array([[cx + h, cy + h], [cx - h, cy + h], [cx - h, cy - h], [cx + h, cy - h]])
    m4 = jnp.ones(4, bool)
    assert float(pdist(sq(0, 0, 1), m4, sq(5, 0, 1), m4)) == pytest.approx(3.0, abs=1e-6)
    assert float(pdist(sq(0, 0, 1), m4, sq(3, 3, 1), m4)) == pytest.approx(math.sqrt(2.0), abs=1e-6)
    assert float(pdist(sq(0, 0, 1), m4, sq(1.5, 0, 1), m4)) == 0.0  # overlap
    assert float(pdist(sq(0, 0, 3), m4, sq(0, 0, 1), m4)) == 0.0  # containment
    # padded vertices are ignored
    tri = jnp.array([[4.0, -1.0], [6.0, 0.0], [4.0, 1.0], [99.0, 99.0]])
    assert float(pdist(sq(0, 0, 1), m4, tri, jnp.array([1, 1, 1, 0], bool))) == pytest.approx(3.0)
    c = pc.polygon_centroid(jnp.array([[0.0, 0.0], [4.0, 0.0], [4.0, 2.0], [0.0, 2.0], [0.0, 0.0]]),
                            jnp.array([1, 1, 1, 1, 0], bool))
    np.testing.assert_allclose(np.asarray(c), [2.0, 1.0], atol=1e-6)


def test_idm_step_hand_derived():
    # free road, v = 10, target 8: (10/8)^10 = 9.31 -> clipped to -3
    s = pc._idm_step(jnp.array([[0.0, 10.0]]), jnp.array([[1000.0, 0.0, 2.588]]), jnp.array([8.0]))
    np.testing.assert_allclose(np.asarray(s), [[1.0, 9.7]], atol=1e-6)
    # v = 5, target 10, leader 30 m ahead at 5 m/s, rear length 0:
    v, gap = 5.0, 30.0
    s_star = 1.0 + v * 1.5 + 0.0
    a = 1.5 * (1 - (v / 10.0) ** 10 - (s_star / gap) ** 2)
    s = pc._idm_step(jnp.array([[0.0, v]]), jnp.array([[gap, 5.0, 0.0]]), jnp.array([10.0]))
    np.testing.assert_allclose(np.asarray(s), [[0.5, v + 0.1 * a]], atol=1e-6)
    # the all-zero leading state of step 1 (NAVSIM quirk): gap clamps to 1 m -> full braking
    s = pc._idm_step(jnp.array([[20.0, 12.0]]), jnp.zeros((1, 3)), jnp.array([15.0]))
    np.testing.assert_allclose(np.asarray(s), [[21.2, 11.7]], atol=1e-5)


def _straight_obstacles(boxes=(), red=()):
    N = max(len(boxes), 1)
    B = np.zeros((N, 5))
    B[:, 3:] = 1.0
    valid = np.zeros(N, bool)
    for i, b in enumerate(boxes):
        B[i] = b
        valid[i] = True
    R, V = 2, 4
    RP = np.zeros((R, V, 2))
    RM = np.zeros((R, V), bool)
    RV = np.zeros(R, bool)
    for i, r in enumerate(red):
        RP[i] = r
        RM[i] = True
        RV[i] = True
    return pc.Obstacles(jnp.asarray(B), jnp.zeros((N, 2)), jnp.zeros(N), jnp.zeros(N, bool), jnp.asarray(valid),
                        jnp.asarray(RP), jnp.asarray(RM), jnp.asarray(RV))


def _straight_centerline(P=16):
    cl = np.zeros((P, 3))
    n = 12
    cl[:n, 0] = np.linspace(-20, 200, n)
    return jnp.asarray(cl), jnp.asarray(np.arange(P) < n)


def test_generator_free_road_and_stop_for_obstacle():
    cl, m = _straight_centerline()
    gen = jax.jit(pc.generate_proposals)
    free = gen(cl, m, 10.0, 10.0, _straight_obstacles())
    poses = np.asarray(free["poses"])
    assert poses.shape == (15, 41, 3)
    # path-major order: centre, -1 m (right), +1 m (left)
    np.testing.assert_allclose(poses[0:5, :, 1], 0.0, atol=1e-5)
    np.testing.assert_allclose(poses[5:10, :, 1], -1.0, atol=1e-5)
    np.testing.assert_allclose(poses[10:15, :, 1], 1.0, atol=1e-5)
    # v0 = 10 = speed limit; step 1 brakes at 3 m/s^2 (zero leading state), then re-accelerates
    idm = np.asarray(free["idm"])
    np.testing.assert_allclose(idm[4, 1], [21.0, 9.7], atol=1e-5)  # path starts at x = -20
    assert np.all(np.diff(idm[:5, -1, 0]) > 0)  # faster policies progress further
    # a static box 30 m ahead on the centre path: the IDM stops behind it
    blocked = gen(cl, m, 10.0, 10.0, _straight_obstacles([(30.0, 0.0, 0.0, 4.0, 2.0)]))
    idm_b = np.asarray(blocked["idm"])
    front = idm_b[4, :, 0] - 20.0 + pc.EGO_FRONT  # IDM progress (rear axle) from x = -20
    assert front.max() < 28.0 and idm_b[4, -1, 1] < 2.0
    # ... and the +1 m path (box half width 1 + ego half width 1.15 > 1 m offset) too, while an
    # object 6 m to the side does not matter
    side = gen(cl, m, 10.0, 10.0, _straight_obstacles([(30.0, 6.0, 0.0, 4.0, 2.0)]))
    np.testing.assert_allclose(np.asarray(side["poses"]), poses, atol=1e-5)


def test_generator_red_light_stop():
    cl, m = _straight_centerline()
    red = [np.array([[44.0, 2.0], [40.0, 2.0], [40.0, -2.0], [44.0, -2.0]])]
    out = jax.jit(pc.generate_proposals)(cl, m, 8.0, 10.0, _straight_obstacles(red=red))
    idm = np.asarray(out["idm"])
    assert (idm[4, :, 0] - 20.0 + pc.EGO_FRONT).max() < 40.0  # stops before the red connector
    assert not bool(np.asarray(out["collided_red"]).any())


# ---------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def scenes(fixtures_dir):
    from resad_jax.pdm.batch import stack_scenes
    from resad_jax.pdm.build import scene_from_json

    d = fixtures_dir / "pdm_reference"
    out = {}
    for ver in ("v2", "v1"):
        ref = json.loads((d / f"reference_{ver}.json").read_text())["scenarios"]
        names = sorted(ref)
        sc = stack_scenes([scene_from_json(d / "scenarios" / f"{n}.json", version=ver) for n in names])
        out[ver] = (names, sc, ref)
    return out


@pytest.mark.parametrize("version", ["v2", "v1"])
def test_pdm_closed_matches_fixture_references(scenes, version):
    """All 12 public scenes: the chosen trajectory (41 poses, and its 2 Hz subsample) equals the
    fixture's. v1 and v2 differ only in the ranking (they pick different proposals in 2 scenes)."""
    names, sc, ref = scenes[version]
    res = jax.jit(jax.vmap(lambda s: pc.pdm_closed(s, version)))(sc)
    poses = np.asarray(res["poses"])
    for i, n in enumerate(names):
        r = np.asarray(ref[n]["pdm_closed"]["poses_10hz"])
        err = np.abs(poses[i] - r).max()
        assert err < 2e-4, f"{version} {n}: max pose error {err:.2e} (chosen proposal {int(res['index'][i])})"
        r2 = np.asarray(ref[n]["pdm_closed"]["poses_2hz"])
        np.testing.assert_allclose(poses[i, 5::5], r2, atol=2e-4)


# ---------------------------------------------------------------- fast paths == reference


def _rand_boxes(rng, n, spread=8.0):
    b = np.zeros((n, 5))
    b[:, :2] = rng.uniform(-spread, spread, (n, 2))
    b[:, 2] = rng.uniform(-np.pi, np.pi, n)
    b[:, 3] = rng.uniform(0.5, 6.0, n)
    b[:, 4] = rng.uniform(0.5, 3.0, n)
    return b


def test_rect_distance_matches_polygon_distance():
    rng = np.random.default_rng(0)
    a, b = _rand_boxes(rng, 400), _rand_boxes(rng, 400)
    a[:20] = b[:20]  # identical boxes
    a[20:40, :2] = b[20:40, :2] + 1e-3  # nearly identical
    a, b = jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)
    got = np.asarray(jax.jit(pc.rect_distance)(a, b))
    m4 = jnp.ones((400, 4), bool)
    ref = np.asarray(jax.jit(pc.polygon_distance)(pc.box_corners(a), m4, pc.box_corners(b), m4))
    np.testing.assert_allclose(got, ref, atol=2e-5)
    assert (got == 0).sum() > 50 and (got > 0).sum() > 50  # both regimes covered


def _star(rng, n_vert, V, centre, r_lo, r_hi):
    ang = np.sort(rng.uniform(0, 2 * np.pi, n_vert))
    r = rng.uniform(r_lo, r_hi, n_vert)
    poly = np.zeros((V, 2))
    poly[:n_vert] = centre + np.stack([np.cos(ang) * r, np.sin(ang) * r], -1)
    return poly, np.arange(V) < n_vert


def test_rect_polygon_distance_matches_polygon_distance():
    """Rectangles vs padded non-convex polygons (incl. thin polygons crossing the rectangle with no
    vertex inside either, rectangles inside polygons and polygons inside rectangles)."""
    rng = np.random.default_rng(1)
    R, V, K = 6, 12, 64
    polys, masks = [], []
    for i in range(R):
        poly, m = _star(rng, int(rng.integers(3, V + 1)), V, rng.uniform(-6, 6, 2), 0.5, 7.0)
        polys.append(poly), masks.append(m)
    # a thin cross-shaped bar through the origin (crosses rectangles centred near 0)
    polys[0] = np.zeros((V, 2))
    polys[0][:4] = [[-20, -0.1], [20, -0.1], [20, 0.1], [-20, 0.1]]
    masks[0] = np.arange(V) < 4
    polys, masks = np.stack(polys), np.stack(masks)
    rects = _rand_boxes(rng, K, spread=8.0)
    rects[:8, :2] = rng.uniform(-0.5, 0.5, (8, 2))
    rects[:8, 2] = np.pi / 2  # across the bar
    rects[:8, 3] = 3.0
    keep = np.ones(R, bool)
    keep[3] = False  # a dropped polygon: never a candidate (inf)
    rects, polys, masks = jnp.asarray(rects, jnp.float32), jnp.asarray(polys, jnp.float32), jnp.asarray(masks)
    edges = pc.compact_edges(polys, masks, jnp.asarray(keep), chunk=8)
    got = np.asarray(jax.jit(lambda r, e: pc.rect_polygon_distance(r, pc.box_corners(r)[:, 0], e, R, chunk=8))(rects, edges))
    corners = pc.box_corners(rects)
    ref = np.asarray(jax.jit(pc.polygon_distance)(corners[:, None], jnp.ones((K, 1, 4), bool), polys[None], masks[None]))
    assert np.all(np.isinf(got[:, 3]))
    sel = keep
    np.testing.assert_allclose(got[:, sel], ref[:, sel], atol=2e-5)
    assert (got[:8, 0] == 0).all()  # the bar crosses them
    assert (got[:, sel] == 0).sum() > 20 and (got[:, sel] > 0).sum() > 100


def test_shared_leading_buffer_matches_sequential():
    rng = np.random.default_rng(2)
    for _ in range(50):
        L = 5
        any_a, red = rng.random(L) < 0.6, rng.random(L) < 0.3
        prog, v = rng.uniform(0, 50, L), rng.uniform(-5, 15, L)
        buf, ref = np.zeros(3), []
        for l in range(L):  # NAVSIM's loop over the proposals of one path
            if any_a[l]:
                buf[0] = prog[l]
                if not red[l]:
                    buf[1] = v[l]
            else:
                buf[0], buf[2] = 70.0, pc.EGO_LENGTH / 2.0
            ref.append(buf.copy())
        got = pc._shared_leading_buffer(jnp.asarray(any_a), jnp.asarray(red), jnp.asarray(prog, jnp.float32),
                                        jnp.asarray(v, jnp.float32), jnp.float32(70.0))
        np.testing.assert_allclose(np.asarray(got), np.stack(ref), rtol=1e-6)


def test_path_project_chunks_agree():
    cl = _curve(30)
    pad = np.zeros((40, 3))
    pad[:30] = cl
    path = pc.make_path(jnp.asarray(pad, jnp.float32), jnp.asarray(np.arange(40) < 30), 0.5)
    pts = jnp.asarray(np.random.default_rng(3).uniform(-10, 70, (50, 2)), jnp.float32)
    ref = np.asarray(pc.path_project(path, pts, chunk=64))
    for chunk in (1, 4, 7):
        np.testing.assert_allclose(np.asarray(jax.jit(lambda p, q: pc.path_project(p, q, chunk=chunk))(path, pts)), ref,
                                   atol=1e-5)


def test_corridor_hits_and_red_near_corridor_match_references():
    cl = _curve(16)
    pad = np.zeros((24, 3))
    pad[:16] = cl

    @jax.jit
    def corridor(xyh, mask):
        path = pc.make_path(xyh, mask, 0.0)
        pts, m = pc.corridor_polyline(path, 3.0, 45.0)
        return pts, m, pc.corridor_rectangles(pts, m, pc.EGO_WIDTH / 2.0)

    pts, m, cor = corridor(jnp.asarray(pad, jnp.float32), jnp.asarray(np.arange(24) < 16))
    rng = np.random.default_rng(4)
    boxes = _rand_boxes(rng, 40, spread=1.0)
    boxes[:, 0] = rng.uniform(-5, 60, 40)
    boxes[:, 1] = 0.004 * boxes[:, 0] ** 2 + rng.uniform(-6, 6, 40)
    dxy = rng.uniform(-3, 3, (40, 2))
    boxes, dxy = jnp.asarray(boxes, jnp.float32), jnp.asarray(dxy, jnp.float32)
    deltas = jnp.arange(1, 21, dtype=jnp.int32) * 2 * pc.DT
    got = np.asarray(jax.jit(lambda b, d: pc.corridor_hits(b, d, cor, deltas, chunk=3))(boxes, dxy))
    ref = jax.jit(jax.vmap(lambda dl: pc.box_intersects_corridor(boxes.at[:, :2].add(dxy * dl), cor)))(deltas)
    np.testing.assert_array_equal(got, np.asarray(ref))
    assert got.any() and not got.all()
    polys, masks = [], []
    for i in range(6):
        c = np.array([rng.uniform(0, 50), 0.0])
        c[1] = 0.004 * c[0] ** 2 + rng.uniform(-8, 8)
        poly, mk = _star(rng, int(rng.integers(3, 10)), 10, c, 0.5, 3.0)
        polys.append(poly), masks.append(mk)
    polys, masks = jnp.asarray(np.stack(polys), jnp.float32), jnp.asarray(np.stack(masks))

    @jax.jit
    def red(polys, masks, pts, m):
        edges = pc.compact_edges(polys, masks, jnp.ones(6, bool), chunk=4)
        return (pc.red_near_corridor(edges, 6, pts, m, pc.EGO_WIDTH / 2.0, chunk=4),
                pc.polygons_near_polyline(polys, masks, pts, m, pc.EGO_WIDTH / 2.0),
                pc.points_in_polygon(pts[:1], polys, masks)[..., 0])

    got_r, ref_r, inside = (np.asarray(x) for x in red(polys, masks, pts, m))
    np.testing.assert_array_equal(got_r | inside, ref_r)


@pytest.mark.parametrize("version", ["v2", pytest.param("v1", marks=pytest.mark.slow)])
def test_score_proposals_matches_reference_scorer(scenes, fixtures_dir, version):
    """The PDM-Closed scorer's shortcuts (agent chunks, compacted red edges, closed-form LK) give the
    plain metrics' values, on the fixture candidates (and perturbed copies) of the scenes with agents
    and red lights, against PDM-Closed's forecast observation. (v1 differs from v2 only in TTC's
    start steps and C; the fixture-reference test covers v1's chosen proposals.)"""
    from resad_jax.pdm.build import candidate_arrays
    from resad_jax.pdm.simulate import interpolate_trajectory

    names, sc, _ = scenes[version]
    pick = [i for i, n in enumerate(names) if n.startswith(("pub_002", "pub_003", "pub_006"))]
    K = 16
    trajs = []
    for i in pick:
        t = candidate_arrays(fixtures_dir / "pdm_reference" / "scenarios" / f"{names[i]}.json")[1]
        t = np.concatenate([t] * (-(-K // len(t))))[:K]
        t[len(t) // 2:] += np.random.default_rng(i).normal(0, [1.0, 0.7, 0.05], t[len(t) // 2:].shape)
        trajs.append(t)
    trajs = jnp.asarray(np.stack(trajs), jnp.float32)
    keys = ("nc", "dac", "ttc", "c", "ep", "score") if version == "v1" else \
        ("nc", "dac", "ddc", "tlc", "ttc", "lk", "ep", "score")

    def both(s, traj):
        collided, _ = pc.collided_at_start(pc.obstacles_from_scene(s))
        f = pc.forecast_scene(s, collided)
        poses = interpolate_trajectory(traj, jnp.zeros(3))
        a = pc.score_proposals(f, poses, version)
        b = pc.score_proposals_reference(f, poses, version)
        return {k: a[k] for k in keys}, {k: b[k] for k in keys}

    sub = jax.tree.map(lambda x: x[jnp.asarray(pick)], sc)
    got, ref = jax.jit(jax.vmap(both))(sub, trajs)
    for k in keys:
        np.testing.assert_allclose(np.asarray(got[k]), np.asarray(ref[k]), atol=1e-5, err_msg=k)
    assert float(jnp.min(ref["nc"])) < 1.0 and float(jnp.max(ref["nc"])) == 1.0  # collisions exercised
    if version == "v2":
        assert float(jnp.min(ref["tlc"])) == 0.0  # a red light is run


@pytest.mark.slow
def test_batch_modes_agree(scenes):
    """vmap over scenes: lax.map (CPU default) and a real vmap give the same result as one call per scene."""
    names, sc, _ = scenes["v1"]
    pick = jnp.asarray([i for i, n in enumerate(names) if n.startswith(("pub_002", "pub_003"))])
    sub = jax.tree.map(lambda x: x[pick], sc)
    f = lambda s: pc.pdm_closed(s, "v1")["poses"]
    old = pc.BATCH_MODE
    try:
        pc.BATCH_MODE = "map"
        mapped = np.asarray(jax.jit(jax.vmap(f))(sub))
        pc.BATCH_MODE = "vmap"
        vmapped = np.asarray(jax.jit(jax.vmap(f))(sub))
    finally:
        pc.BATCH_MODE = old
    single = np.stack([np.asarray(jax.jit(f)(jax.tree.map(lambda x: x[i], sub))) for i in range(2)])
    np.testing.assert_allclose(mapped, single, atol=1e-6)
    np.testing.assert_allclose(vmapped, single, atol=1e-5)
