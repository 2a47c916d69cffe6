"""The vectorized ScoringScene build and its measured padding sizes.

* Same scene, bit for bit in every field, and the same corrected route / starting lane / centerline
  lanes as the pre-vectorization build (tests/pdm_scene_reference.py, at the former fixed sizes, which
  are now the first buckets `build.BASE_SIZES`) on every pdm_reference scenario (v1 and v2), on the
  navsim_mini scenes and on a generated synthetic dataset.
* The vectorized polygon-set geometry == the reference's per-pair loops on random polygons (with
  touching, nested and far-apart cases), and the edge grid == the reference's per-cell loop.
* Padding sizes: the buckets; a scene denser than the former defaults (a grid cell with 300+ edge
  slots, which the reference refuses with `grid_cell_capacity`) builds with the default config and
  scores exactly as its polygon tests say; a scene padded to larger sizes (`pad_scene`,
  `stack_scenes` of mixed buckets) scores identically (v1 and v2).
"""

from __future__ import annotations

import copy
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import pdm_scene_reference as REF
from resad_jax import geometry as G
from resad_jax.config import ScoringConfig
from resad_jax.pdm.__main__ import _pad
from resad_jax.pdm import batch as BT
from resad_jax.pdm import build as B
from resad_jax.pdm import metrics as M
from resad_jax.pdm import scene as S
from resad_jax.pdm.score import score_trajectories_jit, score_v2

FIELDS = list(S.ARRAY_FIELDS)  # the built arrays (not the optional cached PDM-Closed reference)
INFO_KEYS = ("route", "route_lanes", "starting_lane", "centerline_lanes", "lane_ids", "agent_tokens")
OLD_SIZES = ScoringConfig(**B.BASE_SIZES)  # the former fixed defaults (the reference pads to these)


def _assert_same_build(d, version, config=None, base_sizes=True):
    """The package's build (measured sizes, default caps) == the reference build padded to the same
    sizes; with `base_sizes`, those are the former fixed defaults (the first buckets)."""
    config = config or ScoringConfig()
    new, new_info = B.scene_from_json(copy.deepcopy(d), config, version=version, return_info=True)
    old, old_info = REF.scene_from_json(copy.deepcopy(d), dataclasses.replace(config, **new_info["sizes"]),
                                        version=version, return_info=True)
    for name in FIELDS:
        a, b = np.asarray(getattr(old, name)), np.asarray(getattr(new, name))
        assert a.shape == b.shape and a.dtype == b.dtype, (name, a.shape, b.shape, a.dtype, b.dtype)
        np.testing.assert_array_equal(a, b, err_msg=name)
    for k in INFO_KEYS:
        assert old_info[k] == new_info[k], k
    if base_sizes:
        assert new_info["sizes"] == dict(B.BASE_SIZES, grid_cells=config.grid_cells)
    assert all(new_info["needs"][k] <= new_info["sizes"][k] for k in S.SIZE_FIELDS)
    return new_info


def _scenario(fixtures_dir, name):
    return json.loads((fixtures_dir / "pdm_reference" / "scenarios" / f"{name}.json").read_text())


def _fixture_names(fixtures_dir):
    return sorted(p.stem for p in (fixtures_dir / "pdm_reference" / "scenarios").glob("*.json"))


# --------------------------------------------------------------------------
# Same results as the reference build
# --------------------------------------------------------------------------


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_fixture_scenes_match_reference(fixtures_dir, version):
    for name in _fixture_names(fixtures_dir):
        _assert_same_build(_scenario(fixtures_dir, name), version)


def test_navsim_mini_scenes_match_reference(fixtures_dir):
    from resad_jax.data import features as F
    from resad_jax.data.navsim import SceneFilter, SceneLoader

    loader = SceneLoader(fixtures_dir / "navsim_mini" / "dataset", "test", SceneFilter(frame_interval=1))
    assert len(loader.tokens) == 14
    larger = 0
    for tok in loader.tokens:
        info = _assert_same_build(F.scene_to_json_dict(loader.load(tok)), "v2", base_sizes=False)
        larger += info["sizes"] != dict(B.BASE_SIZES, grid_cells=1024)
    assert larger > 0  # some of these scenes did not fit the former fixed sizes (a cell with > 256 slots)


@pytest.fixture(scope="module")
def synthetic_loader(tmp_path_factory):
    from resad_jax.data import pipeline, synthetic

    root = tmp_path_factory.mktemp("scenebuild") / "ds"
    synthetic.generate(root, train_logs=2, test_logs=1, seed=3, image_size=(64, 36), num_frames=16, workers=1,
                       progress=False, lidar_cfg=dict(beams=4, azimuth_steps=36))
    from configs import resad_tiny

    cfg = dataclasses.replace(resad_tiny.get_config(), data=dataclasses.replace(
        resad_tiny.get_config().data, data_root=str(root)))
    return pipeline.make_loader(cfg, "train"), cfg


def test_synthetic_scenes_match_reference(synthetic_loader):
    from resad_jax.data import features as F

    loader, cfg = synthetic_loader
    assert len(loader.tokens) >= 4
    for tok in loader.tokens:
        _assert_same_build(F.scene_to_json_dict(loader.load(tok)), cfg.scoring.version, cfg.scoring)


def _random_polygon(rng, centre, radius, n):
    """A star-shaped simple polygon (counter-clockwise) around `centre`."""
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    r = radius * rng.uniform(0.3, 1.0, n)
    return np.stack([centre[0] + r * np.cos(ang), centre[1] + r * np.sin(ang)], -1)


def test_polygon_set_geometry_matches_reference():
    rng = np.random.default_rng(0)
    polys = [_random_polygon(rng, rng.uniform(-20, 20, 2), rng.uniform(0.5, 8), int(rng.integers(3, 40)))
             for _ in range(30)]
    polys += [np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]]),  # shares an edge with the query
              np.array([[2.0, 2.0], [3.0, 2.0], [3.0, 3.0]]),  # touches a corner
              np.array([[0.5, 0.5], [1.0, 0.5], [1.0, 1.0]])]  # inside it
    ps = G.PolygonSet.of(polys)
    queries = [np.array([[2.0, 0.0], [4.0, 0.0], [4.0, 2.0], [2.0, 2.0]]), np.array([[0.0, 0.0], [1.5, 0.0], [1.5, 1.5], [0.0, 1.5]])]
    queries += [_random_polygon(rng, rng.uniform(-10, 10, 2), rng.uniform(1, 6), int(rng.integers(3, 9))) for _ in range(5)]
    for q in queries:
        want = np.array([REF._polygon_polygon_distance(p, q) for p in polys])
        got = G.polygon_set_distance(ps, q)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(got <= G.TOUCH_EPS, want <= REF.TOUCH_EPS if hasattr(REF, "TOUCH_EPS") else want <= 1e-9)
        np.testing.assert_array_equal(G.polygon_set_touches(ps, q), [REF._polygons_touch(p, q) for p in polys])
    for pt in [np.array([1.0, 1.0]), np.array([2.0, 1.0]), np.array([2.0, 2.0])] + list(rng.uniform(-25, 25, (15, 2))):
        want = np.array([REF._point_polygon_distance(pt, p) for p in polys])
        np.testing.assert_allclose(G.point_polygon_set_distance(pt, ps), want, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(G.point_in_polygon_set(pt, ps), [REF._point_in_polygon(pt, p) for p in polys])
    # the subset / bounds helpers
    sub = ps.take([5, 2, 31])
    for got, want in zip(sub.split(), [polys[5], polys[2], polys[31]]):
        np.testing.assert_array_equal(got, want)
    lo, hi = ps.bounds()
    np.testing.assert_array_equal(lo[7], polys[7].min(0))
    np.testing.assert_array_equal(hi[7], polys[7].max(0))


@pytest.mark.parametrize("num_cells, capacity, words", [(1024, 256, 2), (64, 1024, 4), (16, 2048, 2), (1, 4096, 4)])
def test_edge_grid_matches_reference(fixtures_dir, num_cells, capacity, words):
    scene = B.scene_from_json(_scenario(fixtures_dir, "pub_006_intersection"), version="v2", as_numpy=True)
    args = (scene.area_edge_blocks, scene.lane_edge_blocks, scene.area_block_owner, scene.lane_block_owner,
            scene.area_polygons.shape[0], num_cells, capacity, words)
    want, got = REF.edge_grid(*args), B.edge_grid(*args)
    for k in want:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)
        assert got[k].dtype == want[k].dtype, k
    # edges owned in any order (not the contiguous layout of scene_from_json): the general path
    rng = np.random.default_rng(1)
    perm_a, perm_l = rng.permutation(scene.area_edge_blocks.shape[0]), rng.permutation(scene.lane_edge_blocks.shape[0])
    args = (scene.area_edge_blocks[perm_a], scene.lane_edge_blocks[perm_l], scene.area_block_owner[perm_a],
            scene.lane_block_owner[perm_l]) + args[4:]
    want, got = REF.edge_grid(*args), B.edge_grid(*args)
    for k in want:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)


# --------------------------------------------------------------------------
# Padding sizes
# --------------------------------------------------------------------------


def test_bucket_sizes():
    ladder = [B.bucket_size(n, "max_lanes", 10_000) for n in (1, 64, 65, 96, 97, 128, 129, 300, 1000)]
    assert ladder == [64, 64, 96, 96, 128, 128, 192, 384, 1024]
    assert [B.bucket_size(n, "grid_local_words", 64) for n in (1, 2, 3, 5, 9)] == [2, 2, 4, 8, 16]
    assert B.bucket_size(300, "grid_cell_capacity", 16384) == 384
    assert B.bucket_size(70, "max_agents", 80) == 80  # clipped to the cap
    assert B.bucket_size(3, "max_agents", 4) == 4  # a cap below the base is the size
    with pytest.raises(S.SceneError, match=r"max_agents: the scene needs 81; raise scoring.max_agents to at least 81"):
        B.bucket_size(81, "max_agents", 80)


def _comb(x0, y0, teeth, width=0.2, gap=0.2, height=3.0):
    """A comb-shaped polygon: `teeth` teeth of `width` m every `width + gap` m, pointing up from a
    0.5 m base at y0: 2 * teeth near-vertical edges spanning [y0 + 0.5, y0 + height]."""
    pts = [[x0, y0]]
    x = x0
    for _ in range(teeth):
        pts += [[x, y0 + height], [x + width, y0 + height], [x + width, y0 + 0.5], [x + width + gap, y0 + 0.5]]
        x += width + gap
    pts[-1] = [x - gap, y0 + 0.5]
    pts.append([x - gap, y0])
    return pts


@pytest.fixture(scope="module")
def dense_scenario(fixtures_dir):
    """pub_001_curved plus ten comb-shaped car parks side by side 30 m behind the ego: 320 edges cross
    one horizontal band, so a grid cell left of them needs more than the former 256 slots."""
    d = _scenario(fixtures_dir, "pub_001_curved")
    e = d["ego"]
    c, s = np.cos(e["heading"]), np.sin(e["heading"])
    parks = []
    for k in range(10):
        local = np.asarray(_comb(-60.0 + 6.5 * k, 20.0, 16))  # ego frame: behind-left of the ego
        glob = np.stack([e["x"] + c * local[:, 0] - s * local[:, 1], e["y"] + s * local[:, 0] + c * local[:, 1]], -1)
        parks.append({"id": f"comb{k}", "polygon": glob.tolist()})
    dense = copy.deepcopy(d)
    dense["map"]["carparks"] = list(dense["map"].get("carparks", []) or []) + parks
    return d, dense


def test_dense_scene_builds_without_config_change(dense_scenario):
    plain, dense = dense_scenario
    with pytest.raises(REF.SceneError, match="grid_cell_capacity"):  # what the former fixed sizes gave
        REF.scene_from_json(copy.deepcopy(dense), OLD_SIZES)
    scene, info = B.scene_from_json(dense, return_info=True)
    assert info["needs"]["grid_cell_capacity"] > 300
    assert info["sizes"]["grid_cell_capacity"] > 256 and S.scene_sizes(scene) == info["sizes"]
    assert info["sizes"]["grid_cell_capacity"] % info["sizes"]["grid_local_words"] == 0
    cells = np.asarray(scene.grid_cells)
    E = (scene.area_edge_blocks.shape[0] + scene.lane_edge_blocks.shape[0]) * S.EDGE_BLOCK
    assert (cells < E).sum(axis=1).max() > 300  # one cell lists 300+ edges
    # the grid's point-in-polygon answers == the dense even-odd count on every polygon
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.uniform([-70, 15], [10, 30], (3000, 2)), rng.uniform(-60, 60, (2000, 2))]).astype(np.float32)
    bits = np.asarray(jax.jit(M.polygon_bits)(scene, jnp.asarray(pts)))
    P, L = scene.area_polygons.shape[0], scene.lane_polygons.shape[0]
    inside = ((bits[:, :, None] >> np.arange(32, dtype=np.uint32)) & 1).astype(bool).reshape(len(pts), -1)[:, :P + L]
    want_a = np.asarray(M.points_in_edge_blocks(jnp.asarray(pts), scene.area_edge_blocks, scene.area_block_owner, P))
    want_l = np.asarray(M.points_in_edge_blocks(jnp.asarray(pts), scene.lane_edge_blocks, scene.lane_block_owner, L))
    np.testing.assert_array_equal(inside, np.concatenate([want_a, want_l], axis=1))
    n_areas = int(np.asarray(scene.area_valid).sum())
    assert inside[:, n_areas - 10:n_areas].any()  # points inside the combs (the last area polygons)


BIG = dict(max_polygons=96, max_polygon_vertices=192, max_lanes=96, max_agents=96, max_centerline_points=384,
           max_area_edge_blocks=192, max_lane_edge_blocks=384, grid_cell_capacity=1536, grid_local_words=4)


def _k(a):
    """Candidates padded to 16 (the CLI's PAD_CANDIDATES): one compiled scorer per padding size, and
    at the base sizes the v1 one is the program test_pdm_v1 and test_baselines compile too."""
    return _pad(a, len(a))


def _score_v1(scene, poses, ref):
    out = score_trajectories_jit(scene, jnp.asarray(_k(poses)), pdm_closed_states=jnp.asarray(ref))
    return {k: np.asarray(v) for k, v in out.items()}


def _assert_scores_equal(a, b):
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=0, atol=1e-6, equal_nan=True, err_msg=k)


def test_dense_scene_scores_as_without_the_far_polygons(fixtures_dir, dense_scenario):
    """The combs lie behind the ego, out of every candidate's reach: the dense scene (larger buckets;
    built at least at BIG so that it shares its compiled scorer with the padding test) scores every
    candidate exactly as the plain one (base sizes)."""
    plain, dense = dense_scenario
    ref = json.loads((fixtures_dir / "pdm_reference" / "reference_v1.json").read_text())["scenarios"]
    pdm = np.asarray(ref["pub_001_curved"]["pdm_closed"]["poses_10hz"], np.float32)
    _, poses, _, _ = B.candidate_arrays(plain)
    dense_scene = B.scene_from_json(dense, min_sizes=BIG)
    assert S.scene_sizes(dense_scene) == dict(BIG, grid_cells=1024)
    _assert_scores_equal(_score_v1(B.scene_from_json(plain), poses, pdm), _score_v1(dense_scene, poses, pdm))


def test_padded_scene_scores_identically_v1(fixtures_dir):
    name = "pub_002_intersection"
    d = _scenario(fixtures_dir, name)
    ref = json.loads((fixtures_dir / "pdm_reference" / "reference_v1.json").read_text())["scenarios"]
    pdm = np.asarray(ref[name]["pdm_closed"]["poses_10hz"], np.float32)
    _, poses, _, _ = B.candidate_arrays(d)
    scene = B.scene_from_json(d)
    padded = BT.pad_scene(scene, BIG)
    assert S.scene_sizes(padded) == dict(BIG, grid_cells=1024)
    padded.validate()
    _assert_scores_equal(_score_v1(scene, poses, pdm), _score_v1(padded, poses, pdm))
    # building with min_sizes gives the same arrays as padding afterwards
    built = B.scene_from_json(d, min_sizes=BIG)
    for f in FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(built, f)), np.asarray(getattr(padded, f)), err_msg=f)


def test_padded_scene_scores_identically_v2_and_mixed_stack(fixtures_dir):
    """Scored unpadded: the rows of test_pdm_v2's batched program over all v2 fixture scenes (computed
    once per session, `v2_fixture_batch`); here the same program on a stack of mixed buckets."""
    from test_pdm_v2 import score_v2_batch, v2_fixture_batch

    fx = v2_fixture_batch(fixtures_dir)
    rows = [fx["names"].index(n) for n in ("pub_003_carpark", "pub_006_intersection")]
    scenes = [fx["scenes"][i] for i in rows]
    assert all(S.scene_sizes(s) == dict(B.BASE_SIZES, grid_cells=1024) for s in scenes)
    # one scene padded to a larger bucket, then both stacked (the other is padded to match)
    mixed = [BT.pad_scene(scenes[0], BIG), scenes[1]]
    batch = BT.stack_scenes(mixed)
    assert S.scene_sizes(batch) == dict(BIG, grid_cells=1024)
    out = score_v2_batch(batch, *[jnp.asarray(x[np.asarray(rows)]) for x in fx["inputs"]])
    for i, r in enumerate(rows):
        for k in fx["out"]:
            np.testing.assert_allclose(np.asarray(out[k][i]), fx["out"][k][r], rtol=0, atol=1e-6, equal_nan=True,
                                       err_msg=k)
    # numpy scenes stack to a numpy batch
    npb = BT.stack_scenes([jax.tree.map(np.asarray, s) for s in mixed])
    assert isinstance(npb.grid_cells, np.ndarray)
    for f in FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(npb, f)), np.asarray(getattr(batch, f)), err_msg=f)


def test_pad_scene_errors():
    d = {"name": "x"}
    with pytest.raises(S.SceneError, match="min_sizes: unknown"):
        B.scene_from_json(dict(d, map={}, route_roadblock_ids=[], ego={}), min_sizes={"max_widgets": 3})
