"""Writer round trip: what resad_jax.data.writer writes, the reader gives back."""

import numpy as np
import pytest

from resad_jax.data import toy, writer
from resad_jax.data.gpkg import MapLayerError, NuPlanMap
from resad_jax.data.navsim import SceneFilter, SceneLoader, read_jpeg, read_log, read_pcd
from resad_jax.data.scene import CAMERA_NAMES, quaternion_yaw


@pytest.fixture(scope="module")
def toy_ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("toy")
    info = toy.write_toy_dataset(root)
    return root, info


def _deep_equal(a, b):
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), (sorted(a), sorted(b))
        for k in a:
            _deep_equal(a[k], b[k])
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b)
        for x, y in zip(a, b):
            _deep_equal(x, y)
    else:
        assert type(a) is type(b) and a == b, (a, b)


def test_log_pickles_round_trip(toy_ds):
    root, info = toy_ds
    for name, frames in info["logs"].items():
        back = read_log(root / "navsim_logs" / "test" / f"{name}.pkl")
        _deep_equal(frames, back)
        assert all(set(writer.ALL_FRAME_KEYS) <= set(f) for f in back)
        assert back[0]["sample_prev"] is None and back[1]["sample_prev"] == back[0]["token"]


def test_scenes_from_written_logs(toy_ds):
    root, info = toy_ds
    loader = SceneLoader(root, "test", SceneFilter(frame_interval=1))
    logs = list(info["logs"])
    # 16 frames -> 3 windows; 15 frames with no route at frame 3 -> window 0 dropped -> 1; 9 frames -> 0
    assert [loader.log_of(t) for t in loader.tokens] == [logs[0]] * 3 + [logs[1]]
    assert len(SceneLoader(root, "test", SceneFilter(frame_interval=1, has_route=False))) == 5
    assert len(SceneLoader(root, "test", SceneFilter())) == 1
    for tok in loader.tokens:
        s = loader.load(tok)
        frames = info["logs"][loader.log_of(tok)]
        start = [f["token"] for f in frames].index(tok) - 3
        assert s.token == tok == s.current_frame.token
        for f, d in zip(s.frames, frames[start : start + 14]):
            assert f.token == d["token"] and f.timestamp == d["timestamp"]
            np.testing.assert_array_equal(f.ego_pose[:2], d["ego2global_translation"][:2])
            assert f.ego_pose[2] == pytest.approx(quaternion_yaw(d["ego2global_rotation"]), abs=1e-15)
            np.testing.assert_array_equal(f.ego_dynamic_state, d["ego_dynamic_state"])
            np.testing.assert_array_equal(f.driving_command, d["driving_command"])
            assert f.traffic_lights == d["traffic_lights"] and f.roadblock_ids == d["roadblock_ids"]
            np.testing.assert_array_equal(f.annotations.boxes, d["anns"]["gt_boxes"])
            np.testing.assert_array_equal(f.annotations.names, d["anns"]["gt_names"])
            assert f.annotations.track_tokens == d["anns"]["track_tokens"]
        assert s.metadata.log_name == loader.log_of(tok) and s.metadata.vehicle_name == "veh-35"


def test_ego_pose_written_from_yaw(toy_ds):
    """make_frame's yaw -> quaternion -> reader yaw is exact to float64 rounding."""
    for yaw in (-3.1, -1.0, 0.0, 0.3, 1.5707963267948966, 3.14):
        f = writer.make_frame(token="0" * 16, timestamp=1, log_name="x", ego_pose=(1.0, 2.0, yaw))
        assert quaternion_yaw(f["ego2global_rotation"]) == pytest.approx(yaw, abs=1e-12)
        c, s = np.cos(yaw), np.sin(yaw)
        np.testing.assert_allclose(f["ego2global"][:2, :2], [[c, -s], [s, c]], atol=1e-12)
        np.testing.assert_allclose(f["lidar2global"], f["ego2global"] @ f["lidar2ego"], atol=0)


def test_sensor_round_trip(toy_ds):
    root, info = toy_ds
    loader = SceneLoader(root, "test", SceneFilter(frame_interval=1))
    sizes = set()
    for tok in (loader.tokens[0], loader.tokens[-1]):
        s = loader.load(tok)
        for f in (s.frames[0], s.current_frame):
            pc = f.load_lidar()
            np.testing.assert_array_equal(pc, info["points"][str(f.lidar_path)])
            for c in CAMERA_NAMES:
                img = f.load_camera(c)
                ref = info["images"][str(f.cameras[c].path)]
                assert img.shape == ref.shape and img.dtype == np.uint8
                assert np.mean(np.abs(img.astype(int) - ref)) < 3.0  # JPEG q95
                sizes.add(img.shape)
    assert (1080, 1920, 3) in sizes and (96, 170, 3) in sizes


def test_jpeg_and_pcd_writers_exact(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.normal(0, 10, (6, 50)).astype(np.float32)
    p = writer.write_pcd(tmp_path / "a.pcd", pts)
    np.testing.assert_array_equal(read_pcd(p), pts)
    np.testing.assert_array_equal(read_pcd(writer.write_pcd(tmp_path / "b.pcd", pts.T)), pts)
    assert p.read_bytes().startswith(b"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n")
    with pytest.raises(FileExistsError, match="overwrite"):
        writer.write_pcd(p, pts)
    writer.write_pcd(p, pts[:, :3], overwrite=True)
    assert read_pcd(p).shape == (6, 3)
    img = np.zeros((32, 48, 3), dtype=np.uint8)
    img[:, :24] = (200, 30, 90)
    q = writer.write_jpeg(tmp_path / "x.jpg", img, quality=100, subsampling=0)
    back = read_jpeg(q)
    assert back.shape == img.shape and np.max(np.abs(back.astype(int) - img)) <= 3
    with pytest.raises(ValueError, match="uint8"):
        writer.write_jpeg(tmp_path / "y.jpg", img.astype(np.float32))


def test_map_round_trip(toy_ds):
    root, info = toy_ds
    m = NuPlanMap(info["map_path"])
    assert m.crs == "EPSG:32611" and m.missing_layers() == []
    for table, feats in info["map_layers"].items():
        lay = m.load_layer(table)
        feats = sorted(feats, key=lambda f: f["fid"])  # GeoPackage rows come back in fid order
        assert [int(f) for f in lay.fids] == [f["fid"] for f in feats], table
        gtype = writer.LAYER_SCHEMAS[table][0]
        for f, g in zip(feats, lay.geometries):
            if gtype == "POLYGON":
                rings = f["geometry"] if isinstance(f["geometry"], list) else [f["geometry"]]
                assert g.kind == "Polygon" and len(g.data) == len(rings)
                for r, back in zip(rings, g.data):
                    np.testing.assert_array_equal(back, writer._ring(r))
            elif gtype == "LINESTRING":
                np.testing.assert_array_equal(g.coords, f["geometry"])
            else:
                np.testing.assert_array_equal(g.data, f["geometry"])
        for name, _ in writer.LAYER_SCHEMAS[table][1]:
            want = [writer._sql_value(f.get(name)) for f in feats]
            assert lay.columns[name] == want, (table, name)


def test_junction_topology_and_queries(toy_ds):
    _, info = toy_ds
    m = NuPlanMap(info["map_path"])
    W, S, E, N = range(4)
    lane = m.get_map_object(str(toy.lane_id(W, True)), "LANE")
    assert lane.roadblock_id == str(toy.lane_group_id(W, True))
    assert sorted(lane.outgoing_edge_ids) == sorted(str(toy.connector_id(W, b)) for b in (S, E, N))
    assert lane.incoming_edge_ids == []
    out_e = m.get_map_object(str(toy.lane_id(E, False)), "LANE")
    assert sorted(out_e.incoming_edge_ids) == sorted(str(toy.connector_id(a, E)) for a in (W, S, N))
    lc = m.get_map_object(str(toy.connector_id(W, S)), "LANE_CONNECTOR")
    assert lc.incoming_edge_ids == [str(toy.lane_id(W, True))] and lc.outgoing_edge_ids == [str(toy.lane_id(S, False))]
    assert lc.speed_limit_mps is None  # NULL on purpose
    assert m.get_map_object(str(toy.connector_id(W, E)), "LANE_CONNECTOR").speed_limit_mps == pytest.approx(8.94)
    assert lc.roadblock_id == str(toy.lane_group_connector_id(W, S)) and lc.stop_line_ids == ["18000"]
    # the connector's baseline joins the two lanes' baselines
    np.testing.assert_allclose(lc.baseline_path[0], lane.baseline_path[-1], atol=1e-9)
    south = m.get_map_object(str(toy.lane_id(S, False)), "LANE")
    np.testing.assert_allclose(lc.baseline_path[-1], south.baseline_path[0], atol=1e-9)
    # queries at the junction centre: all 12 connectors cross the 5 m patch; the intersection too
    c = toy.ORIGIN
    ids = m.get_proximal_map_ids(c, 5.0, ["LANE_CONNECTOR", "INTERSECTION", "LANE", "CROSSWALK"])
    assert len(ids["LANE_CONNECTOR"]) == 12 and ids["INTERSECTION"] == ["15000"] and ids["LANE"] == []
    assert ids["CROSSWALK"] == []
    # at r = 10 the patch touches the lanes' junction-side edges (closed sets) and the crosswalks
    ids = m.get_proximal_map_ids(c, 10.0, ["LANE", "CROSSWALK"])
    assert len(ids["LANE"]) == 8 and len(ids["CROSSWALK"]) == 4
    assert [o.id for o in m.get_all_map_objects(c + [-50.0, -2.0], "LANE")] == [str(toy.lane_id(W, True))]
    # generic drivable area with a hole: the hole is not drivable
    assert m.is_in_layer(c + [35.0, 15.0], "DRIVABLE_AREA") and not m.is_in_layer(c + [45.0, 25.0], "DRIVABLE_AREA")
    # route of the toy logs: W inbound -> connector W->E -> E outbound
    from resad_jax.data.route import driving_command, route_centerline

    route = [str(toy.lane_group_id(W, True)), str(toy.lane_group_connector_id(W, E)), str(toy.lane_group_id(E, False))]
    cl = route_centerline(m, route, np.array([c[0] - 50.0, c[1] - 2.0, 0.0]))
    np.testing.assert_allclose(cl[0, :2], c + [-100.0, -2.0])
    np.testing.assert_allclose(cl[-1, :2], c + [100.0, -2.0])  # through the junction to the end of E outbound
    assert np.all(np.abs(cl[:, 2]) < 1e-9)  # straight east
    np.testing.assert_array_equal(driving_command(m, route, np.array([c[0] - 50.0, c[1] - 2.0, 0.0])), [0, 1, 0, 0])
    left = [str(toy.lane_group_id(W, True)), str(toy.lane_group_connector_id(W, N)), str(toy.lane_group_id(N, False))]
    np.testing.assert_array_equal(driving_command(m, left, np.array([c[0] - 15.0, c[1] - 2.0, 0.0])), [1, 0, 0, 0])
    right = [str(toy.lane_group_id(W, True)), str(toy.lane_group_connector_id(W, S)), str(toy.lane_group_id(S, False))]
    np.testing.assert_array_equal(driving_command(m, right, np.array([c[0] - 15.0, c[1] - 2.0, 0.0])), [0, 0, 1, 0])


def test_maps_json_and_stubs(toy_ds):
    import json

    root, _ = toy_ds
    meta = json.loads((root / "maps" / "nuplan-maps-v1.0.json").read_text())
    assert sorted(meta) == sorted(writer.MAP_VERSIONS)
    for loc, v in writer.MAP_VERSIONS.items():
        assert meta[loc]["version"] == v
        m = NuPlanMap(root / "maps" / loc / v / "map.gpkg")
        assert "lane_connectors" in m.tables and m.crs == writer.MAP_CRS[loc]


def test_write_scene_and_scene_filter_round_trip(toy_ds, tmp_path):
    root, _ = toy_ds
    loader = SceneLoader(root, "test", SceneFilter(frame_interval=1))
    s = loader.load(loader.tokens[1])
    # a Scene written as its own log, with the original sensor tree, reads back identically
    writer.write_scene(tmp_path, "test", s, sensor_root=loader.sensor_root)
    again = SceneLoader(tmp_path, "test", SceneFilter(), sensor_root=loader.sensor_root, maps_root=root / "maps")
    assert again.tokens == [s.token]
    s2 = again.load(s.token)
    for a, b in zip(s.frames, s2.frames):
        _deep_equal(a.info, b.info)
        assert a.lidar_path == b.lidar_path and a.cameras["CAM_F0"].path == b.cameras["CAM_F0"].path
    np.testing.assert_array_equal(s2.get_future_trajectory(), s.get_future_trajectory())
    # scene-filter file
    p = writer.write_scene_filter(tmp_path / "f.yaml", tokens=loader.tokens[:2], frame_interval=1)
    sub = SceneLoader(root, "test", p)
    assert sub.tokens == loader.tokens[:2]
    assert SceneFilter.from_file(p).frame_interval == 1


def test_writer_reproduces_fixture_files(fixtures_dir, tmp_path):
    """The writer re-encodes the official fixture's map layers and point clouds without loss."""
    ds = fixtures_dir / "navsim_mini" / "dataset"
    if not ds.is_dir():
        pytest.skip("navsim_mini fixture not found")
    src = NuPlanMap(ds / "maps/us-nv-las-vegas-strip/9.15.1915/map.gpkg")
    layers = {}
    for t in sorted(src.tables - {"meta"}):
        lay = src.load_layer(t)
        layers[t] = [{"fid": int(lay.fids[i]), "geometry": lay.geometries[i].data,
                      **{k: v[i] for k, v in lay.columns.items() if k != "fid"}} for i in range(len(lay))]
    out = NuPlanMap(writer.write_map(tmp_path / "map.gpkg", layers, crs=src.crs))
    for t in layers:
        a, b = src.load_layer(t), out.load_layer(t)
        np.testing.assert_array_equal(a.fids, b.fids)
        assert a.columns == b.columns, t
        for ga, gb in zip(a.geometries, b.geometries):
            assert ga.kind == gb.kind
            np.testing.assert_array_equal(ga.all_points(), gb.all_points())
    pcd = next((ds / "sensor_blobs").rglob("*.pcd"))
    assert writer.pcd_bytes(read_pcd(pcd)) == pcd.read_bytes()
    # frame dicts: frame_to_dict(parsed frame) == the stored dict
    loader = SceneLoader(ds, "test", SceneFilter(), load_map=False)
    for f in loader.load(loader.tokens[0]).frames:
        _deep_equal(f.info, writer.frame_to_dict(f, loader.sensor_root))


def test_log_pickles_are_numpy1_compatible(toy_ds):
    """Logs name numpy globals numpy.core.* (numpy 1.26 cannot import numpy._core; numpy 2 reads both)."""
    root, info = toy_ds
    for name, frames in info["logs"].items():
        raw = (root / "navsim_logs" / "test" / f"{name}.pkl").read_bytes()
        assert b"numpy._core" not in raw and b"numpy.core.multiarray" in raw
    frames = [dict(f) for f in next(iter(info["logs"].values()))[:2]]
    frames[0]["scalar"] = np.float32(1.5)
    back = __import__("pickle").loads(writer.log_pickle_bytes(frames))
    _deep_equal(frames, back)


def test_write_maps_keeps_other_maps(tmp_path):
    import json

    first = writer.write_maps(tmp_path, {"us-ma-boston": toy.toy_map_layers()})
    assert set(first) == set(writer.MAP_VERSIONS)
    # adding another location later does not touch (or fail on) the existing maps
    second = writer.write_maps(tmp_path, {"sg-one-north": toy.toy_map_layers()}, versions={"sg-one-north": "9.9.9"})
    assert set(second) == {"sg-one-north"}
    meta = json.loads((tmp_path / "nuplan-maps-v1.0.json").read_text())
    assert meta["sg-one-north"]["version"] == "9.9.9" and meta["us-ma-boston"]["version"] == "9.12.1817"
    assert len(NuPlanMap(first["us-ma-boston"]).load_layer("lanes_polygons")) == 8
    with pytest.raises(FileExistsError):
        writer.write_maps(tmp_path, {"us-ma-boston": toy.toy_map_layers()})


def test_utm_projection_against_proj():
    """Reference values from PROJ 9.5.1 (pyproj 3.7.2, EPSG:4326 -> EPSG:326xx, always_xy), computed once."""
    from resad_jax.data.crs import lonlat_to_utm, utm_to_lonlat

    np.testing.assert_allclose(lonlat_to_utm([-115.1728, 36.1147], 32611), [664450.9750620188, 3998216.3353241864],
                               rtol=0, atol=1e-6)
    np.testing.assert_allclose(lonlat_to_utm([103.7865, 1.2990], 32648), [364992.1512791089, 143611.1918190068],
                               rtol=0, atol=1e-6)
    # central meridian on the equator -> false easting / northing exactly
    np.testing.assert_allclose(lonlat_to_utm([-117.0, 0.0], 32611), [500000.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(lonlat_to_utm([-117.0, 0.0], 32711), [500000.0, 10000000.0], atol=1e-9)
    rng = np.random.default_rng(1)
    ll = np.stack([-71.0 + rng.uniform(-2, 2, 200), 42.3 + rng.uniform(-1, 1, 200)], 1)
    np.testing.assert_allclose(utm_to_lonlat(lonlat_to_utm(ll, 32619), 32619), ll, rtol=0, atol=1e-11)
    with pytest.raises(ValueError, match="not a WGS84 / UTM zone"):
        lonlat_to_utm(ll, 3857)


def test_map_stored_in_lonlat_reads_back_in_utm(tmp_path):
    layers = toy.toy_map_layers()
    m_utm = NuPlanMap(writer.write_map(tmp_path / "utm.gpkg", layers))
    m_ll = NuPlanMap(writer.write_map(tmp_path / "ll.gpkg", layers, storage_crs="EPSG:4326"))
    raw = m_ll._connect().execute("SELECT srs_id FROM gpkg_geometry_columns WHERE table_name='lanes_polygons'").fetchone()
    assert raw[0] == 4326 and m_ll.crs == "EPSG:32611"
    for t in ("lanes_polygons", "lane_connectors", "traffic_lights", "generic_drivable_areas"):
        for a, b in zip(m_utm.load_layer(t).geometries, m_ll.load_layer(t).geometries):
            np.testing.assert_allclose(b.all_points(), a.all_points(), rtol=0, atol=1e-6)
    ids = lambda m: m.get_proximal_map_ids(toy.ORIGIN, 20.0, ["LANE", "LANE_CONNECTOR", "WALKWAYS"])  # noqa: E731
    assert ids(m_ll) == ids(m_utm)
    # a layer in any other srs is refused, naming it
    import sqlite3

    con = sqlite3.connect(tmp_path / "ll.gpkg")
    con.execute("UPDATE gpkg_geometry_columns SET srs_id = 3857 WHERE table_name = 'walkways'")
    con.commit()
    con.close()
    with pytest.raises(MapLayerError, match=r"layer 'walkways' is in srs 3857, the map's CRS is EPSG:32611"):
        NuPlanMap(tmp_path / "ll.gpkg").load_layer("walkways")
