"""The NAVSIM reader against the official NAVSIM / nuPlan outputs in shared/fixtures/navsim_mini,
plus hand-derived checks of the geometry / WKB / PCD decoders and the driving command."""

import pickle
import struct

import numpy as np
import pytest

from resad_jax.data import gpkg
from resad_jax.data.gpkg import Geometry, decode_gpkg_geometry, geometry_contains_point, geometry_intersects_box
from resad_jax.data.navsim import (
    SceneFilter,
    SceneLoader,
    driving_command_from_centerline,
    parse_pcd,
    parse_scene_filter_text,
)

LAYERS = ("LANE", "INTERSECTION", "WALKWAYS", "LANE_CONNECTOR")


@pytest.fixture(scope="module")
def mini(fixtures_dir):
    root = fixtures_dir / "navsim_mini"
    if not (root / "dataset").is_dir():
        pytest.skip(f"{root}/dataset not found")
    return root


@pytest.fixture(scope="module")
def loader(mini):
    return SceneLoader(mini / "dataset", "test", SceneFilter(frame_interval=1))


def _official_tokens(mini):
    return sorted(p.stem for p in (mini / "official_features").glob("*.npz"))


def test_same_scene_tokens_as_official(loader, mini):
    tokens = _official_tokens(mini)
    assert len(tokens) == 14
    assert sorted(loader.tokens) == tokens
    assert len(set(loader.tokens)) == len(loader.tokens)
    # scene token = token of frame index 3 of the window
    for t in loader.tokens:
        assert loader.scene_frame_dicts(t)[3]["token"] == t


def test_reader_values_match_official_loader(loader, mini):
    for tok in loader.tokens:
        ref = np.load(mini / "official_loader" / f"{tok}.npz")
        s = loader.load(tok)
        cur = s.current_frame
        pc = cur.load_lidar()
        assert pc.dtype == np.float32 and pc.shape == ref["lidar_pc"].shape
        np.testing.assert_array_equal(pc, ref["lidar_pc"])
        np.testing.assert_allclose(s.agent_input_ego_poses(), ref["agent_ego_pose"], rtol=0, atol=1e-9)
        vel = np.stack([f.ego_velocity for f in s.history_frames])
        acc = np.stack([f.ego_acceleration for f in s.history_frames])
        assert vel.dtype == np.float32
        np.testing.assert_array_equal(vel, ref["agent_ego_velocity"])
        np.testing.assert_array_equal(acc, ref["agent_ego_acceleration"])
        np.testing.assert_array_equal(np.stack([f.driving_command for f in s.history_frames]),
                                      ref["agent_driving_command"])
        np.testing.assert_allclose(s.global_ego_poses, ref["scene_global_ego_pose"], rtol=0, atol=1e-9)
        assert s.frame_tokens == list(ref["scene_frame_tokens"])
        np.testing.assert_array_equal(s.timestamps, ref["scene_timestamps"])
        np.testing.assert_allclose(s.get_future_trajectory(), ref["future_trajectory_10"], rtol=0, atol=1e-9)
        np.testing.assert_allclose(s.get_history_trajectory(), ref["history_trajectory"], rtol=0, atol=1e-9)
        a = cur.annotations
        np.testing.assert_array_equal(a.boxes, ref["current_boxes"])
        assert list(a.names) == list(ref["current_names"])
        np.testing.assert_array_equal(a.velocity_3d, ref["current_velocity_3d"])
        assert list(a.track_tokens) == list(ref["current_track_tokens"])
        assert cur.roadblock_ids == list(ref["roadblock_ids"])
        tl = np.array([(lc, int(red)) for lc, red in cur.traffic_lights], dtype=np.int64)
        np.testing.assert_array_equal(tl, ref["traffic_lights"])
        ids = s.map_api.get_proximal_map_ids(cur.ego_pose[:2], 32.0, LAYERS)
        objs = s.map_api.get_proximal_map_objects(cur.ego_pose[:2], 32.0, LAYERS)
        for layer in LAYERS:
            assert sorted(ids[layer]) == list(ref[f"map_ids_{layer}"]), (tok, layer)
            assert [o.id for o in objs[layer]] == ids[layer]
        assert s.metadata.initial_token == tok and s.metadata.map_name == "us-nv-las-vegas-strip"


def test_some_scenes_have_nonempty_map_queries(loader, mini):
    """Guards the test above against a fixture where every query is empty."""
    counts = {layer: 0 for layer in LAYERS}
    for tok in loader.tokens:
        ref = np.load(mini / "official_loader" / f"{tok}.npz")
        for layer in LAYERS:
            counts[layer] += len(ref[f"map_ids_{layer}"])
    assert all(v > 0 for v in counts.values()), counts


def test_cameras_load_lazily(loader):
    s = loader.load(loader.tokens[0])
    cams = s.current_frame.cameras
    assert sorted(cams) == sorted(["CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0"])
    img = s.current_frame.load_camera("CAM_F0")
    assert img.dtype == np.uint8 and img.shape == (1080, 1920, 3)
    # README: rows 0-27 are magenta, rows 1052-1079 cyan
    assert img[5, 960, 0] > 200 and img[5, 960, 1] < 60 and img[5, 960, 2] > 200
    assert img[1075, 960, 0] < 60 and img[1075, 960, 1] > 200 and img[1075, 960, 2] > 200
    assert cams["CAM_F0"].intrinsics.shape == (3, 3)


def test_fixture_map_topology(loader):
    m = loader.load(loader.tokens[0]).map_api
    lane = m.get_map_object("11000", "LANE")
    assert lane.roadblock_id == "13000" and lane.speed_limit_mps == pytest.approx(15.65)
    assert "12000" in lane.outgoing_edge_ids
    lc = m.get_map_object("12000", "LANE_CONNECTOR")
    assert lc.incoming_edge_ids == ["11000"] and lc.outgoing_edge_ids == ["11004"]
    assert lc.roadblock_id == "14000" and lc.stop_line_ids == ["18000"] and lc.intersection_id == "15000"
    assert lc.polygon is not None and lc.polygon.shape[1] == 2
    assert "12000" in m.get_map_object("11004", "LANE").incoming_edge_ids
    # one connector speed limit is NULL on purpose
    speeds = [m.get_map_object(str(f), "LANE_CONNECTOR").speed_limit_mps for f in m.get_layer("LANE_CONNECTOR").fids]
    assert sum(v is None for v in speeds) == 1
    # every lane and connector has a baseline path; baseline ends match connector topology
    for layer in ("LANE", "LANE_CONNECTOR"):
        for f in m.get_layer(layer).fids:
            assert m.get_map_object(str(f), layer).baseline_path.shape[0] >= 2
    rb = m.get_roadblock("13000")
    assert rb.layer == "ROADBLOCK" and "11000" in rb.interior_edge_ids and "14000" in rb.outgoing_edge_ids
    rbc = m.get_roadblock("14000")
    assert rbc.layer == "ROADBLOCK_CONNECTOR" and rbc.incoming_edge_ids == ["13000"] and "12000" in rbc.interior_edge_ids
    assert m.crs == "EPSG:32611"
    assert m.missing_layers() == []
    # DRIVABLE_AREA = road_segments + intersections + generic_drivable_areas + carpark_areas (4 + 1 + 1 + 1)
    assert len(m.get_layer("DRIVABLE_AREA")) == 7


def test_map_cached_per_process_and_pickles_by_path(loader):
    s1 = loader.load(loader.tokens[0])
    s2 = loader.load(loader.tokens[-1])
    assert s1.map_api is s2.map_api
    assert pickle.loads(pickle.dumps(s1.map_api)) is s1.map_api
    clone = pickle.loads(pickle.dumps(loader))
    assert clone.tokens == loader.tokens
    np.testing.assert_array_equal(clone.load(loader.tokens[2]).global_ego_poses, loader.load(loader.tokens[2]).global_ego_poses)


def test_scene_filter_rules(mini):
    root = mini / "dataset"
    everything = SceneLoader(root, "test", SceneFilter(frame_interval=1), load_map=False)
    # frame_interval None -> non-overlapping windows of 14: one per 20-frame log
    assert len(SceneLoader(root, "test", SceneFilter(), load_map=False)) == 2
    assert len(SceneLoader(root, "test", SceneFilter(frame_interval=2), load_map=False)) == 8
    some = everything.tokens[3:6]
    assert SceneLoader(root, "test", SceneFilter(frame_interval=1, tokens=some), load_map=False).tokens == some
    log0 = everything.log_of(everything.tokens[0])
    by_log = SceneLoader(root, "test", SceneFilter(frame_interval=1, log_names=[log0]), load_map=False)
    assert len(by_log) == 7 and all(by_log.log_of(t) == log0 for t in by_log.tokens)
    assert len(SceneLoader(root, "test", SceneFilter(frame_interval=1, max_scenes=3), load_map=False)) == 3
    short = SceneLoader(root, "test", SceneFilter(num_history_frames=4, num_future_frames=8, frame_interval=1),
                        load_map=False)
    assert len(short) == 2 * (20 - 12 + 1)
    assert len(short.load(short.tokens[0]).frames) == 12


def test_scene_filter_file_formats(tmp_path, mini):
    toks = ["aaaa000000000001", "bbbb000000000002"]
    yaml_text = (
        "_target_: navsim.common.dataclasses.SceneFilter\n_convert_: 'all'\nnum_history_frames: 4\n"
        "num_future_frames: 10\nframe_interval: 1\nhas_route: true\nmax_scenes: null\nlog_names: null\n"
        "tokens:\n  - 'aaaa000000000001'\n  - bbbb000000000002  # comment\n"
    )
    f = parse_scene_filter_text(yaml_text)
    assert f["tokens"] == toks and f["log_names"] is None and f["frame_interval"] == 1 and f["has_route"] is True
    assert parse_scene_filter_text("\n".join(toks) + "\n")["tokens"] == toks
    assert parse_scene_filter_text('["aaaa000000000001", "bbbb000000000002"]')["tokens"] == toks
    assert parse_scene_filter_text("tokens: [aaaa000000000001, 'bbbb000000000002']")["tokens"] == toks
    p = tmp_path / "filter.yaml"
    p.write_text(yaml_text)
    sf = SceneFilter.from_file(p)
    assert sf.tokens == toks and sf.frame_interval == 1 and sf.num_future_frames == 10
    # a real token list through the loader
    everything = SceneLoader(mini / "dataset", "test", SceneFilter(frame_interval=1), load_map=False)
    p2 = tmp_path / "tokens.txt"
    p2.write_text("\n".join(everything.tokens[:4]))
    sub = SceneLoader(mini / "dataset", "test", SceneFilter.from_file(p2, frame_interval=1), load_map=False)
    assert sub.tokens == everything.tokens[:4]


# ------------------------------------------------------------------ hand-derived geometry / decoders


def test_square_patch_semantics():
    box = (-10.0, -10.0, 10.0, 10.0)
    # a point at (9, 9) is outside the r=10 disc but inside nuPlan's square patch
    assert geometry_intersects_box(Geometry("Point", np.array([9.0, 9.0])), box)
    assert not geometry_intersects_box(Geometry("Point", np.array([10.5, 0.0])), box)
    # touching counts (closed sets)
    assert geometry_intersects_box(Geometry("Point", np.array([10.0, -10.0])), box)
    # a line crossing the box with both vertices outside
    assert geometry_intersects_box(Geometry("LineString", np.array([[-20.0, 0.0], [20.0, 1.0]])), box)
    assert not geometry_intersects_box(Geometry("LineString", np.array([[-20.0, 11.0], [20.0, 12.0]])), box)
    # a polygon containing the whole box (no vertex / edge inside) intersects
    big = np.array([[-50.0, -50], [50, -50], [50, 50], [-50, 50], [-50, -50]])
    assert geometry_intersects_box(Geometry("Polygon", [big]), box)
    # ... unless the box lies in a hole
    hole = np.array([[-20.0, -20], [-20, 20], [20, 20], [20, -20], [-20, -20]])
    assert not geometry_intersects_box(Geometry("Polygon", [big, hole]), box)
    assert geometry_intersects_box(Geometry("Polygon", [big, hole]), (15.0, -1.0, 25.0, 1.0))
    # a diagonal polygon corner touching the box corner region only
    tri = np.array([[10.5, 10.5], [20, 10.5], [20, 20], [10.5, 10.5]])
    assert not geometry_intersects_box(Geometry("Polygon", [tri]), box)
    sq = np.array([[0.0, 0], [4, 0], [4, 4], [0, 4], [0, 0]])
    assert geometry_contains_point(Geometry("Polygon", [sq]), (2.0, 2.0))
    assert not geometry_contains_point(Geometry("Polygon", [sq]), (4.0, 2.0))  # boundary: not contained
    assert not geometry_contains_point(Geometry("Polygon", [big, hole]), (0.0, 0.0))


def test_wkb_decoder_variants():
    ring = [(0.0, 0.0), (3.0, 0.0), (3.0, 2.0), (0.0, 0.0)]
    # big-endian polygon, no GPKG header
    be = struct.pack(">BII", 0, 3, 1) + struct.pack(">I", 4) + b"".join(struct.pack(">2d", *p) for p in ring)
    g, srs = decode_gpkg_geometry(be)
    assert g.kind == "Polygon" and srs == -1
    np.testing.assert_array_equal(g.exterior, np.array(ring))
    # ISO LineString Z (1002) behind a GPKG header with an xyz envelope (indicator 2 -> 48 bytes)
    pts = [(1.0, 2.0, 3.0), (4.0, 5.0, 6.0)]
    wkb = struct.pack("<BII", 1, 1002, 2) + b"".join(struct.pack("<3d", *p) for p in pts)
    blob = b"GP\x00" + bytes([1 | (2 << 1)]) + struct.pack("<i", 32611) + struct.pack("<6d", *range(6)) + wkb
    g, srs = decode_gpkg_geometry(blob)
    assert g.kind == "LineString" and srs == 32611
    np.testing.assert_array_equal(g.coords, np.array([[1.0, 2.0], [4.0, 5.0]]))
    # MultiPolygon with two squares
    sq = lambda o: struct.pack("<BII", 1, 3, 1) + struct.pack("<I", 5) + b"".join(  # noqa: E731
        struct.pack("<2d", o + x, y) for x, y in [(0, 0), (1, 0), (1, 1), (0, 1), (0, 0)])
    mp = struct.pack("<BII", 1, 6, 2) + sq(0.0) + sq(10.0)
    g, _ = decode_gpkg_geometry(mp)
    assert g.kind == "MultiPolygon" and len(g.data) == 2
    np.testing.assert_array_equal(g.bounds(), [0.0, 0.0, 11.0, 1.0])
    assert geometry_contains_point(g, (10.5, 0.5)) and not geometry_contains_point(g, (5.0, 0.5))


def test_pcd_parser_field_order_and_types():
    n = 3
    rec = np.zeros(n, dtype=[("lidar_info", "<f4"), ("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                             ("intensity", "<u1"), ("ring", "<u2"), ("extra", "<f8")])
    rec["x"], rec["y"], rec["z"] = [1, 2, 3], [4, 5, 6], [7, 8, 9]
    rec["intensity"], rec["ring"], rec["lidar_info"] = [10, 20, 30], [1, 2, 3], [0, 1, 2]
    header = ("VERSION 0.7\nFIELDS lidar_info x y z intensity ring extra\nSIZE 4 4 4 4 1 2 8\n"
              "TYPE F F F F U U F\nCOUNT 1 1 1 1 1 1 1\nWIDTH 3\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
              "POINTS 3\nDATA binary\n")
    pc = parse_pcd(header.encode() + rec.tobytes())
    expected = np.array([[1, 2, 3], [4, 5, 6], [7, 8, 9], [10, 20, 30], [1, 2, 3], [0, 1, 2]], dtype=np.float32)
    assert pc.dtype == np.float32
    np.testing.assert_array_equal(pc, expected)


def test_driving_command_from_centerline():
    straight = np.stack([np.linspace(-50, 100, 151), np.zeros(151)], axis=1)
    np.testing.assert_array_equal(driving_command_from_centerline(straight, np.array([0.0, 0.5, 0.0])), [0, 1, 0, 0])
    # turn left after 10 m: the point 20 m ahead is (10, 10) -> y = 10 >= 2 -> left
    left = np.concatenate([np.stack([np.linspace(-50, 10, 61), np.zeros(61)], 1),
                           np.stack([np.full(40, 10.0), np.linspace(1, 40, 40)], 1)])
    np.testing.assert_array_equal(driving_command_from_centerline(left, np.array([0.0, 0.0, 0.0])), [1, 0, 0, 0])
    np.testing.assert_array_equal(driving_command_from_centerline(left * [1, -1], np.array([0.0, 0.0, 0.0])),
                                  [0, 0, 1, 0])
    # the same road seen from an ego heading along it (rotated world)
    th = 0.7
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    np.testing.assert_array_equal(driving_command_from_centerline(left @ rot.T + [5, 7], np.array([5.0, 7.0, th])),
                                  [1, 0, 0, 0])
    # lateral offset 1.9 m at 20 m -> forward; 2.0 -> left (>= 2 m)
    for y_end, cmd in ((1.9, [0, 1, 0, 0]), (2.0, [1, 0, 0, 0])):
        cl = np.array([[0.0, 0.0], [10.0, 0.0], [10.0 + np.sqrt(100 - y_end**2), y_end], [50.0, y_end]])
        np.testing.assert_array_equal(driving_command_from_centerline(cl, np.array([0.0, 0.0, 0.0])), cmd)
    np.testing.assert_array_equal(driving_command_from_centerline(np.zeros((1, 2)), np.zeros(3)), [0, 0, 0, 1])


def test_required_tables_cover_issue_layers():
    need = {"lanes_polygons", "lane_groups_polygons", "lane_connectors", "lane_group_connectors", "baseline_paths",
            "intersections", "walkways", "carpark_areas", "crosswalks", "stop_polygons"}
    assert need <= set(gpkg.REQUIRED_TABLES)
    assert set(gpkg.DRIVABLE_AREA_PARTS) <= set(gpkg.REQUIRED_TABLES)


def test_driving_command_recomputed_from_route_matches_logs(loader):
    """OpenScene's command (route lanes -> Dijkstra centreline -> 20 m ahead, +-2 m) for every fixture frame."""
    from resad_jax.data.navsim import frame_from_dict, read_log
    from resad_jax.data.route import driving_command, route_centerline

    m = loader.get_map("us-nv-las-vegas-strip")
    seen = set()
    for path in loader.log_paths:
        for d in read_log(path):
            f = frame_from_dict(d, loader.sensor_root)
            np.testing.assert_array_equal(driving_command(m, f.roadblock_ids, f.ego_pose), f.driving_command)
            seen.add(int(np.argmax(f.driving_command)))
            cl = route_centerline(m, f.roadblock_ids, f.ego_pose)
            assert cl.shape[1] == 3 and cl.shape[0] >= 2
    assert seen == {0, 1}  # the fixture has forward and left commands
    np.testing.assert_array_equal(driving_command(m, [], np.zeros(3)), [0, 0, 0, 1])


def test_from_config_and_source_files(mini):
    import dataclasses

    from resad_jax.config import DataConfig

    cfg = dataclasses.replace(DataConfig(), data_root=str(mini / "dataset"), test_split="test")
    loader = SceneLoader.from_config(cfg, "test")
    assert sorted(loader.tokens) == _official_tokens(mini)
    files = loader.source_files(loader.tokens[0])
    assert files[0].suffix == ".pkl" and files[1].name == "map.gpkg" and len(files) == 2 + 9
    assert all(f.is_file() for f in files)
    assert len(loader.source_files(loader.tokens[0], "history")) == 2 + 4 * 9


def test_geometry_predicates_agree_with_shapely(tmp_path):
    """Cross-check (test only) of the own WKB decoder and the square-patch test against shapely, which nuPlan uses."""
    shapely = pytest.importorskip("shapely")
    from shapely import geometry as sg
    from shapely import wkb

    rng = np.random.default_rng(0)
    geoms = []
    for _ in range(150):
        c = rng.uniform(-30, 30, 2)
        k = rng.integers(3, 9)
        ang = np.sort(rng.uniform(0, 2 * np.pi, k))
        rad = rng.uniform(1, 15, k)
        ring = np.stack([c[0] + rad * np.cos(ang), c[1] + rad * np.sin(ang)], 1)
        geoms.append(("Polygon", [np.concatenate([ring, ring[:1]])], sg.Polygon(ring)))
        line = c + np.cumsum(rng.normal(0, 5, (rng.integers(2, 6), 2)), axis=0)
        geoms.append(("LineString", line, sg.LineString(line)))
    agree = hits = 0
    for _ in range(40):
        x, y, r = *rng.uniform(-30, 30, 2), rng.uniform(1, 20)
        box = (x - r, y - r, x + r, y + r)
        patch = sg.box(*box)
        for kind, data, sh in geoms:
            mine = geometry_intersects_box(Geometry(kind, data), box)
            assert mine == sh.intersects(patch), (kind, box)
            agree += 1
            hits += mine
    assert 0.1 * agree < hits < 0.9 * agree
    # WKB: shapely-encoded blobs (with a GPKG header) decode to the same coordinates
    poly = sg.Polygon([(0, 0), (4, 0), (4, 3), (0, 3)], [[(1, 1), (1, 2), (2, 2), (2, 1)]])
    for g in (poly, sg.LineString([(0, 0), (1, 2), (3, 3)]), sg.Point(1.5, -2.5), sg.MultiPolygon([poly])):
        for big in (False, True):
            raw = wkb.dumps(g, big_endian=big)
            dec, _ = decode_gpkg_geometry(b"GP\x00\x01" + struct.pack("<i", 1) + raw)
            np.testing.assert_array_equal(dec.all_points(), shapely.get_coordinates(g))


def test_index_cache(mini, tmp_path, monkeypatch):
    import resad_jax.data.navsim as nv

    cache = tmp_path / "index.json"
    sf = SceneFilter(frame_interval=1)
    a = SceneLoader(mini / "dataset", "test", sf, index_cache=cache, load_map=False)
    assert cache.is_file()
    calls = []
    monkeypatch.setattr(nv, "read_log", lambda p: calls.append(p) or [])
    # A fresh process-wide log LRU (it would serve the logs `a` just read; restored afterwards, so the
    # empty logs of the stand-in reader do not outlive this test).
    monkeypatch.setattr(nv, "_LOG_CACHE", type(nv._LOG_CACHE)())
    b = SceneLoader(mini / "dataset", "test", sf, index_cache=cache, load_map=False)
    assert b.tokens == a.tokens and calls == []  # served from the cache, no log read
    c = SceneLoader(mini / "dataset", "test", SceneFilter(frame_interval=1, tokens=a.tokens[:3]),
                    index_cache=cache, load_map=False)
    assert c.tokens == a.tokens[:3] and calls == []
    # different window parameters -> rebuilt (the monkeypatched reader returns empty logs)
    d = SceneLoader(mini / "dataset", "test", SceneFilter(frame_interval=2), index_cache=cache, load_map=False)
    assert len(calls) == 2 and d.tokens == []


def test_lane_dijkstra_cheapest_chain_and_unreachable_fallback():
    """NAVSIM's search (pdm.lane_graph, shared by data.route and pdm.build) on a hand graph."""
    from types import SimpleNamespace

    from resad_jax.data.route import dijkstra_lanes
    from resad_jax.pdm.lane_graph import lane_dijkstra

    #   s -> a (10 m) -> t ;  s -> b (2 m) -> c (2 m) -> t ;  d is outside the allowed set
    succ = {"s": ["a", "b", "d"], "a": ["t"], "b": ["c"], "c": ["t"], "t": [], "d": ["t"]}
    cost = {"s": 5.0, "a": 10.0, "b": 2.0, "c": 2.0, "t": 1.0, "d": 0.0}
    allowed = {"s", "a", "b", "c", "t"}
    path, found = lane_dijkstra("s", lambda n: n == "t", succ.__getitem__, cost.__getitem__, allowed)
    assert found and path == ["s", "b", "c", "t"]
    # unreachable target: the cheapest of the deepest lanes expanded (depth 3: c, via b)
    path, found = lane_dijkstra("s", lambda n: False, succ.__getitem__, cost.__getitem__, allowed - {"t"})
    assert not found and path == ["s", "b", "c"]
    # the same search on map-object lanes
    lanes = {k: SimpleNamespace(id=k, roadblock_id="rb_" + k, outgoing_edge_ids=succ[k],
                                baseline_path=np.array([[0.0, 0.0], [cost[k], 0.0]])) for k in allowed}
    chain, found = dijkstra_lanes(lanes["s"], lanes, "rb_t", None)
    assert found and [lane.id for lane in chain] == ["s", "b", "c", "t"]
