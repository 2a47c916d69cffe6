"""The exact acceleration structures of the PDM scorer against brute force.

* `build.edge_grid` + `metrics.polygon_bits` (per-cell edge lists, XOR bit sets) == the dense even-odd
  count on every polygon (numpy float64 brute force and the jnp edge-block reference), on random
  points, on polygon vertices and on points along edges; jit == eager; batched == looped.
* NC / TTC / TLC with the circumcircle / bounding-box pair prefilter and the compacted loop == their
  dense references on perturbed fixture candidates (with many collisions and red-light hits).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from resad_jax.config import ScoringConfig
from resad_jax.pdm import metrics as M
from resad_jax.pdm import metrics_v2 as M2
from resad_jax.pdm import simulate as S
from resad_jax.pdm.batch import stack_scenes
from resad_jax.pdm.build import candidate_arrays, edge_grid, scene_from_json
from resad_jax.pdm.scene import SceneError

SCENES = ("pub_002_intersection", "pub_006_intersection", "pub_009_curved")


def _scenario(fixtures_dir, name):
    return fixtures_dir / "pdm_reference" / "scenarios" / f"{name}.json"


@pytest.fixture(scope="module")
def scenes(fixtures_dir):
    return {n: scene_from_json(_scenario(fixtures_dir, n), version="v2") for n in SCENES}


def _np_bits_brute(scene, pts):
    """float64-free brute force: the same float32 formula over every edge of every polygon (numpy)."""
    P = scene.area_polygons.shape[0]
    out = np.zeros((len(pts), P + scene.lane_polygons.shape[0]), bool)
    for blocks, owner, off in ((scene.area_edge_blocks, scene.area_block_owner, 0),
                               (scene.lane_edge_blocks, scene.lane_block_owner, P)):
        e = np.asarray(blocks, np.float32).reshape(-1, 4)
        own = np.repeat(np.asarray(owner), blocks.shape[1])
        keep = own >= 0
        e, own = e[keep], own[keep]
        x1, y1, x2, y2 = (e[None, :, i] for i in range(4))
        px, py = pts[:, None, 0], pts[:, None, 1]
        with np.errstate(all="ignore"):
            crosses = (y1 > py) != (y2 > py)
            dy = np.where(y2 - y1 == 0, np.float32(1.0), y2 - y1)
            x_at = x1 + (py - y1) * (x2 - x1) / dy
        hit = crosses & (px < x_at)
        for p in np.unique(own):
            out[:, off + p] ^= (np.sum(hit[:, own == p], axis=1) % 2) == 1
    return out


def _unpack(bits, n):
    bits = np.asarray(bits, np.uint32)
    return ((bits[..., :, None] >> np.arange(32, dtype=np.uint32)) & 1).astype(bool).reshape(bits.shape[:-1] + (-1,))[..., :n]


def _test_points(scene, rng, n_random=3000):
    lo = np.asarray(scene.grid_lo)
    hi = lo + np.asarray(scene.grid_cell_size) * np.asarray(scene.grid_shape)
    pts = [rng.uniform(lo - 3.0, hi + 3.0, size=(n_random, 2))]
    for polys, mask in ((scene.area_polygons, scene.area_vertex_mask), (scene.lane_polygons, scene.lane_vertex_mask)):
        v = np.asarray(polys)[np.asarray(mask)]
        pts.append(v)  # vertices exactly
        pts.append(v + rng.normal(scale=1e-3, size=v.shape))  # next to them
        nxt = np.roll(np.asarray(polys), -1, axis=1)[np.asarray(mask)]
        w = rng.uniform(size=(len(v), 1))
        pts.append(v + w * (nxt - v))  # on (or within rounding of) the edges
    return np.concatenate(pts).astype(np.float32)


@pytest.mark.parametrize("name", SCENES)
def test_polygon_bits_equal_brute_force(scenes, name):
    scene = scenes[name]
    pts = _test_points(scene, np.random.default_rng(0))
    n = scene.area_polygons.shape[0] + scene.lane_polygons.shape[0]
    got = _unpack(jax.jit(M.polygon_bits)(scene, jnp.asarray(pts)), n)
    np.testing.assert_array_equal(got, _np_bits_brute(scene, pts))
    assert got.any() and (~got).any()


def test_polygon_bits_jit_eager_batched(scenes):
    scs = [scenes[n] for n in SCENES]
    rng = np.random.default_rng(1)
    pts = np.stack([_test_points(s, rng, 500)[:600] for s in scs])  # [3, 600, 2]
    looped = np.stack([np.asarray(jax.jit(M.polygon_bits)(s, jnp.asarray(p))) for s, p in zip(scs, pts)])
    eager = np.asarray(M.polygon_bits(scs[0], jnp.asarray(pts[0])))
    batched = np.asarray(jax.jit(jax.vmap(M.polygon_bits))(stack_scenes(scs), jnp.asarray(pts)))
    np.testing.assert_array_equal(eager, looped[0])
    np.testing.assert_array_equal(batched, looped)


def test_edge_grid_lists_every_crossing_edge(scenes):
    """Each cell's list holds every edge that crosses the +x ray of some point in the cell (checked
    for random points: the edges a point's ray crosses are all in its cell's list)."""
    scene = scenes["pub_006_intersection"]
    e = np.concatenate([np.asarray(scene.area_edge_blocks).reshape(-1, 4), np.asarray(scene.lane_edge_blocks).reshape(-1, 4)])
    cells = np.asarray(scene.grid_cells)
    lo, size, shape = np.asarray(scene.grid_lo), np.asarray(scene.grid_cell_size), np.asarray(scene.grid_shape)
    pts = _test_points(scene, np.random.default_rng(2), 2000)
    rel = (pts - lo) / size
    inside = np.all((rel >= 0) & (rel <= shape), axis=-1)
    ij = np.clip(np.floor(rel).astype(int), 0, shape - 1)
    for p, (ix, iy), ins in zip(pts, ij, inside):
        x1, y1, x2, y2 = e.T
        with np.errstate(all="ignore"):
            x_at = x1 + (p[1] - y1) * (x2 - x1) / np.where(y2 - y1 == 0, 1, y2 - y1)
        crossing = set(np.nonzero(((y1 > p[1]) != (y2 > p[1])) & (p[0] < x_at))[0])
        if not ins:
            assert not crossing or all(np.asarray(
                [e[i, 1] < 1e8 for i in crossing]))  # outside the grid: only pairs of edges of a ring
            continue
        listed = set(cells[iy * shape[0] + ix].tolist())
        assert crossing <= listed


def test_edge_grid_capacity_error(fixtures_dir):
    cfg = dataclasses.replace(ScoringConfig(), grid_cell_capacity=8)
    with pytest.raises(SceneError, match="grid_cell_capacity"):
        scene_from_json(_scenario(fixtures_dir, "pub_006_intersection"), config=cfg)
    cfg = dataclasses.replace(ScoringConfig(), grid_cells=1, grid_local_words=1, grid_cell_capacity=4096)  # > 32 polygons
    with pytest.raises(SceneError, match="grid_local_words"):
        scene_from_json(_scenario(fixtures_dir, "pub_006_intersection"), config=cfg)
    # an empty map gives an empty grid
    pad = np.tile([0.0, 1e9, 0.0, 1e9], (2, 8, 1))
    g = edge_grid(pad, pad, np.full(2, -1), np.full(2, -1), 4, 16, 8)
    assert (g["grid_max_count"] == 0).all() and (g["grid_cells"] == 32).all() and (g["grid_map"] == -1).all()


def test_two_local_words_same_bits(fixtures_dir, scenes):
    """Several local words (one cell holding every polygon, slots split in four regions) give the same bit sets."""
    cfg = dataclasses.replace(ScoringConfig(), grid_local_words=4, grid_cells=1, grid_cell_capacity=4096)
    name = "pub_006_intersection"
    sc2 = scene_from_json(_scenario(fixtures_dir, name), config=cfg, version="v2")
    assert np.asarray(sc2.grid_map).max() >= 0 and (np.asarray(sc2.grid_map)[:, 32:] >= 0).any()  # word 1 used
    pts = jnp.asarray(_test_points(scenes[name], np.random.default_rng(5), 1000))
    np.testing.assert_array_equal(np.asarray(jax.jit(M.polygon_bits)(sc2, pts)),
                                  np.asarray(jax.jit(M.polygon_bits)(scenes[name], pts)))


def _states(fixtures_dir, scene, name, k=48, seed=0):
    _, poses, _, _ = candidate_arrays(_scenario(fixtures_dir, name))
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(poses), size=k)
    scale = np.array([0.3, 0.15, 0.01]) * rng.choice([0.0, 1.0, 3.0, 10.0], size=(k, 1, 1))
    t = (poses[idx] + rng.normal(size=(k, 8, 3)) * scale).astype(np.float32)
    return jax.jit(S.simulate_trajectories)(jnp.asarray(t), scene.ego_state)


@jax.jit
def _fast_and_dense(scene, states):
    co = M.ego_coords(states)
    ar = M.ego_areas(scene, co, rear_axle=states[..., :2])
    ar_d = M.ego_areas_dense(scene, co, rear_axle=states[..., :2])
    rear = M.rear_axle_in_intersection(scene, states)
    return dict(
        areas=(ar, ar_d),
        centre=(M2.centre_in_intersection(scene, co), M2.centre_in_intersection_dense(scene, co)),
        rear=(rear, M.rear_axle_in_intersection_dense(scene, states)),
        nc=(M.no_at_fault_collision(scene, states, co, ar), M.no_at_fault_collision_dense(scene, states, co, ar)),
        ttc=(M.time_to_collision(scene, states, ar, rear), M.time_to_collision_dense(scene, states, ar, rear)),
        ttc32=(M.time_to_collision(scene, states, ar, rear, 32), M.time_to_collision_dense(scene, states, ar, rear, 32)),
        tlc=(M2.traffic_light_compliance(scene, co), M2.traffic_light_compliance_dense(scene, co)),
    )


def test_pruned_metrics_equal_dense(fixtures_dir, scenes):
    seen = {"nc": [], "ttc": [], "tlc": []}
    for name in SCENES:
        scene = scenes[name]
        out = _fast_and_dense(scene, _states(fixtures_dir, scene, name))
        for key, (fast, dense) in out.items():
            if isinstance(fast, dict):
                for k in fast:
                    np.testing.assert_array_equal(np.asarray(fast[k]), np.asarray(dense[k]), err_msg=f"{name} {key}.{k}")
            else:
                np.testing.assert_array_equal(np.asarray(fast), np.asarray(dense), err_msg=f"{name} {key}")
        for key in seen:
            seen[key].append(np.asarray(out[key][0]))
    # the candidates exercise the logic: some collide, some fail TTC / TLC, some do not
    for key, vals in seen.items():
        v = np.concatenate(vals)
        assert (v < 1).any() and (v == 1).any(), key


@pytest.mark.slow  # compile-heavy; test_pdm_v1/v2's batched == looped tests cover the pair loops under vmap
def test_pruned_nc_ttc_batched_equal_looped(fixtures_dir, scenes):
    names = ("pub_002_intersection", "pub_006_intersection")
    scs = [scenes[n] for n in names]
    sts = [_states(fixtures_dir, s, n, k=16, seed=3) for s, n in zip(scs, names)]

    def f(sc, st):
        co = M.ego_coords(st)
        ar = M.ego_areas(sc, co)
        rear = M.rear_axle_in_intersection(sc, st)
        return (M.no_at_fault_collision(sc, st, co, ar), M.time_to_collision(sc, st, ar, rear),
                M2.traffic_light_compliance(sc, co))

    looped = [jax.jit(f)(s, st) for s, st in zip(scs, sts)]
    batched = jax.jit(jax.vmap(f))(stack_scenes(scs), jnp.stack(sts))
    for i in range(3):
        np.testing.assert_array_equal(np.asarray(batched[i]), np.stack([np.asarray(l[i]) for l in looped]))


def test_centerline_distance_chunked_equals_dense(scenes):
    """Same minimum over the segments (to the last float32 ulp: XLA fuses the two loops differently),
    hence the same LK decisions."""
    scene = scenes["pub_009_curved"]
    rng = np.random.default_rng(4)
    cl = np.asarray(scene.centerline)[np.asarray(scene.centerline_mask), :2]
    pts = np.concatenate([cl + rng.normal(scale=0.5, size=cl.shape), rng.uniform(-150, 150, size=(500, 2))])
    pts = jnp.asarray(pts.astype(np.float32))
    fast = np.asarray(jax.jit(M2.centerline_distance)(scene, pts))
    dense = np.asarray(jax.jit(M2.centerline_distance_dense)(scene, pts))
    np.testing.assert_allclose(fast, dense, rtol=1e-6, atol=1e-6)
    clear = np.abs(dense - M2.LK_DEVIATION_LIMIT) > 1e-5
    np.testing.assert_array_equal((fast > M2.LK_DEVIATION_LIMIT)[clear], (dense > M2.LK_DEVIATION_LIMIT)[clear])
    assert (dense < M2.LK_DEVIATION_LIMIT).any() and (dense > M2.LK_DEVIATION_LIMIT).any()
    np.testing.assert_allclose(np.asarray(M2.centerline_distance(scene, pts[:50])), fast[:50], rtol=1e-5, atol=5e-5)  # eager: other rounding


def _np_overlap_distance(a, b):
    """float64 SAT margin of boxes a, b [5] (x, y, heading, length, width; length 0 allowed):
    the largest gap over the 4 axes (> 0: separated by that much, <= 0: overlap / touch)."""
    def corners(x):
        c, s = np.cos(x[2]), np.sin(x[2])
        u, v = np.array([c, s]), np.array([-s, c])
        return np.array([x[:2] + i * x[3] / 2 * u + j * x[4] / 2 * v for i, j in ((1, 1), (-1, 1), (-1, -1), (1, -1))])
    ca, cb = corners(a), corners(b)
    gap = -np.inf
    for h in (a[2], a[2] + np.pi / 2, b[2], b[2] + np.pi / 2):
        ax = np.array([np.cos(h), np.sin(h)])
        pa, pb = ca @ ax, cb @ ax
        gap = max(gap, pb.min() - pa.max(), pa.min() - pb.max())
    return gap


def test_obb_overlap_matches_float64_sat_batched_and_jit():
    """`metrics.obb_overlap` (centre-distance SAT used by NC / TTC, also for the front bumper as a
    zero-length box) against a float64 corner-projection SAT on random boxes (margins > 1e-4 m),
    hand-derived touching cases, batched == looped, jit == eager."""
    rng = np.random.default_rng(0)
    n = 4000
    a = np.stack([rng.uniform(-2.5, 2.5, n), rng.uniform(-2.5, 2.5, n), rng.uniform(-np.pi, np.pi, n),
                  rng.choice([0.0, 1.0, 4.5], n), rng.uniform(0.5, 2.5, n)], -1)
    b = np.stack([rng.uniform(-4, 4, n), rng.uniform(-4, 4, n), rng.uniform(-np.pi, np.pi, n),
                  rng.uniform(0.3, 5.0, n), rng.uniform(0.3, 2.5, n)], -1)
    gap = np.array([_np_overlap_distance(x, y) for x, y in zip(a, b)])
    keep = np.abs(gap) > 1e-4
    assert keep.sum() > 3900 and 0.2 < np.mean(gap[keep] <= 0) < 0.8

    def f(a, b):
        u = lambda x: M.heading_unit(x[..., 2])
        return M.obb_overlap(a[..., :2], u(a), a[..., 3:5] / 2, b[..., :2], u(b), b[..., 3:5] / 2)

    a32, b32 = jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)
    got = np.asarray(jax.jit(f)(a32, b32))
    np.testing.assert_array_equal(got[keep], (gap <= 0)[keep])
    np.testing.assert_array_equal(np.asarray(f(a32, b32)), got)  # eager
    looped = np.array([bool(jax.jit(f)(a32[i], b32[i])) for i in range(0, n, 97)])
    np.testing.assert_array_equal(looped, got[::97])
    # hand-derived: unit squares sharing an edge / a corner touch; 1 mm apart do not; a segment
    # (length 0) ending exactly on a box edge touches it
    sq = lambda x, y, h=0.0, l=1.0, w=1.0: jnp.array([x, y, h, l, w], jnp.float32)
    cases = [(sq(0, 0), sq(1, 0), True), (sq(0, 0), sq(1, 1), True), (sq(0, 0), sq(1.001, 0), False),
             (sq(0, 0, l=0.0, w=2.0), sq(0, 1.5), True), (sq(0, 0, l=0.0, w=2.0), sq(0, 1.51), False),
             (sq(0, 0), sq(0, 0, h=np.pi / 4), True)]
    for x, y, want in cases:
        assert bool(f(x, y)) == want, (x, y)
