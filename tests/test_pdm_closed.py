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
    from resad_jax.pdm.scene import scene_from_json, stack_scenes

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
