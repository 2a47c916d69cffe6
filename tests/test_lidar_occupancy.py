"""The ranker's LiDAR occupancy at its waypoints (`ranker.lidar_at_waypoints`): the pooled grid and the
per-pose lookup against float64 numpy references and hand values (batched vs looped, jit vs eager), the
model wiring, and a ranker that learns a LiDAR-only obstacle with the option and cannot without it."""

import dataclasses
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from configs import resad_tiny  # noqa: E402
from resad_jax import training as T  # noqa: E402
from resad_jax.model import ranker as rk  # noqa: E402
from resad_jax.model import resad  # noqa: E402
from test_planner_learning import _collision_batch, clear_ranked_first_with_and_without  # noqa: E402


def grid_reference(lidar, range_m=32.0, cell=1.0):
    """float64 loop: max over channels and over each cell's block of input pixels."""
    b, r = lidar.shape[:2]
    g = int(2 * range_m / cell)
    out = np.zeros((b, g, g, 1))
    px = 2 * range_m / r
    for i in range(g):
        for j in range(g):
            # the input pixels that overlap the cell (a coarser input: the one that holds it)
            rows = [a for a in range(r) if a * px < (i + 1) * cell and (a + 1) * px > i * cell]
            cols = [a for a in range(r) if a * px < (j + 1) * cell and (a + 1) * px > j * cell]
            out[:, i, j, 0] = lidar[:, rows][:, :, cols].astype(np.float64).max(axis=(1, 2, 3))
    return out


def points_reference(points, occ, range_m, substeps, dilation):
    """float64 loop over every pose, sub-step and dilation: nearest cell, max over the +-d window."""
    b, k, t = points.shape[:3]
    g = occ.shape[1]
    cell = 2 * range_m / g
    out = np.zeros((b, k, t, len(dilation)))
    for bi in range(b):
        for ki in range(k):
            prev = np.zeros(2)
            for ti in range(t):
                p = points[bi, ki, ti].astype(np.float64)
                for s in range(1, substeps + 1):
                    q = prev + (p - prev) * s / substeps
                    i, j = int(np.floor((q[0] + range_m) / cell)), int(np.floor((q[1] + range_m) / cell))
                    if not (0 <= i < g and 0 <= j < g):
                        continue
                    for di, d in enumerate(dilation):
                        win = occ[bi, max(i - d, 0):i + d + 1, max(j - d, 0):j + d + 1, 0]
                        out[bi, ki, ti, di] = max(out[bi, ki, ti, di], float(win.max()))
                prev = p
    return out


def test_occupancy_grid_pools_any_resolution_to_one_metre():
    r = np.random.default_rng(0)
    for res in (256, 64, 32):
        lidar = ((r.random((2, res, res, 1)) < 0.02) * r.integers(1, 6, (2, res, res, 1)) / 5).astype(np.float32)
        got = np.asarray(rk.lidar_occupancy_grid(jnp.asarray(lidar), 32.0))
        assert got.shape == (2, 64, 64, 1)
        np.testing.assert_array_equal(got, grid_reference(lidar))
    two = np.zeros((1, 256, 256, 2), np.float32)
    two[0, 8, 200, 1] = 0.6  # x in [-30, -29.75), y in [18, 18.25): channel 1 counts too
    g = np.asarray(jax.jit(rk.lidar_occupancy_grid, static_argnums=1)(jnp.asarray(two), 32.0))
    assert g[0, 2, 50, 0] == pytest.approx(0.6) and g.sum() == pytest.approx(0.6)
    with pytest.raises(ValueError, match="a 100 x 100 LiDAR map cannot be pooled to 64 x 64"):
        rk.lidar_occupancy_grid(jnp.zeros((1, 100, 100, 1)), 32.0)


def test_occupancy_at_points_hand_values_reference_jit_and_batched():
    occ = np.zeros((2, 64, 64, 1), np.float32)
    occ[0, 42, 40, 0] = 1.0  # x in [10, 11), y in [8, 9)
    occ[1, 20, 10, 0] = 0.4  # x in [-12, -11), y in [-22, -21)
    pts = jnp.asarray([[[[10.5, 8.5], [10.5, 9.5], [10.5, 10.5], [40.0, 0.0]]],
                       [[[-11.5, -21.5], [-11.5, -19.5], [-11.5, -18.5], [0.0, 0.0]]]], jnp.float32)  # [2, 1, 4, 2]
    out = np.asarray(rk.occupancy_at_points(pts, jnp.asarray(occ), 32.0, substeps=1))
    np.testing.assert_allclose(out[0, 0, 0], [1.0, 1.0, 1.0])  # in the cell
    np.testing.assert_allclose(out[0, 0, 1], [0.0, 1.0, 1.0])  # the next cell: within +-1
    np.testing.assert_allclose(out[0, 0, 2], [0.0, 0.0, 1.0])  # two cells over: only within +-2
    np.testing.assert_allclose(out[0, 0, 3], [0.0, 0.0, 0.0])  # beyond the grid
    np.testing.assert_allclose(out[1, 0, 1], [0.0, 0.0, 0.4])
    for sub in (1, 4):
        for dil in ((0,), (0, 1, 2), (3,)):
            got = np.asarray(rk.occupancy_at_points(pts, jnp.asarray(occ), 32.0, substeps=sub, dilation=dil))
            np.testing.assert_allclose(got, points_reference(np.asarray(pts), occ, 32.0, sub, dil), atol=0)
    rng = np.random.default_rng(3)
    occ_r = (rng.random((3, 64, 64, 1)) < 0.05).astype(np.float32)
    pts_r = jnp.asarray(rng.uniform(-40, 40, (3, 5, 8, 2)), jnp.float32)
    full = np.asarray(rk.occupancy_at_points(pts_r, jnp.asarray(occ_r), 32.0))
    np.testing.assert_allclose(full, points_reference(np.asarray(pts_r), occ_r, 32.0, 4, rk.OCCUPANCY_DILATION))
    jitted = jax.jit(rk.occupancy_at_points, static_argnums=(2, 3, 4))(pts_r, jnp.asarray(occ_r), 32.0, 4, (0, 1, 2))
    np.testing.assert_array_equal(np.asarray(jitted), full)
    for b in range(3):
        np.testing.assert_array_equal(np.asarray(rk.occupancy_at_points(pts_r[b:b + 1], jnp.asarray(occ_r[b:b + 1]),
                                                                        32.0)), full[b:b + 1])


def test_model_wiring():
    c = resad_tiny.get_config()
    on = dataclasses.replace(c, ranker=dataclasses.replace(c.ranker, lidar_at_waypoints=True))
    assert "lidar_occupancy" in T.ranker_context_keys(on) and "lidar_occupancy" not in T.ranker_context_keys(c)
    v = resad.init(on, jax.random.PRNGKey(0))
    feats = resad.encoder_lib.example_features(on, batch_size=2)
    ctx = resad.encode(v, feats)
    assert ctx["lidar_occupancy"].shape == (2, 64, 64, 1)
    np.testing.assert_array_equal(np.asarray(ctx["lidar_occupancy"]),
                                  np.asarray(rk.lidar_occupancy_grid(feats["lidar_bev"], 32.0)))
    out = resad.plan(v, feats, jax.random.PRNGKey(1), num_modes=3, num_steps=2)
    assert out["candidates"].shape[:2] == (2, 3) and np.all(np.isfinite(np.asarray(out["logits"]["nc"])))
    bad = dataclasses.replace(on, ranker=dataclasses.replace(on.ranker, context="scene"))
    with pytest.raises(ValueError, match="needs ranker.context='perception'"):
        resad.init(bad, jax.random.PRNGKey(0))


def _occupancy(config, xy):
    """LiDAR occupancy [B, 64, 64, 1] with one occupied 1 m cell at each of the points xy [B, 2]."""
    occ = np.zeros((len(xy), 64, 64, 1), np.float32)
    for i, (x, y) in enumerate(np.asarray(xy)):
        occ[i, int(np.floor(x + 32)), int(np.floor(y + 32)), 0] = 1.0
    return jnp.asarray(occ)


def _lidar_only_batch(config, n, k, seed):
    """`_collision_batch` with the obstacle in the LiDAR only: no detection, nothing in the BEV semantics."""
    cand, ctx, nc = _collision_batch(config, n, k, seed)
    xy = np.asarray(ctx["agent_states"])[:, 0, :2]
    return cand, dict(ctx, agent_logits=jnp.full_like(ctx["agent_logits"], -8.0),
                      lidar_occupancy=_occupancy(config, xy)), nc


def test_ranker_sees_a_lidar_only_obstacle_only_with_the_option():
    """An obstacle the agent head does not detect (a pedestrian, a parked car it misses) is in the LiDAR;
    with ranker.lidar_at_waypoints the ranker learns that the candidate through it collides and ranks
    the clear one first on unseen scenes; without the option it cannot."""
    frac = clear_ranked_first_with_and_without(
        resad_tiny.get_config(), "lidar_at_waypoints", _lidar_only_batch,
        lambda cfg, ctx, xy: dict(ctx, lidar_occupancy=_occupancy(cfg, xy)))
    assert frac[True] > 0.9 and frac[False] < 0.75, frac
