"""Transfuser features / targets: official NAVSIM fixtures, hand-built cases, OpenCV raster ports."""

import dataclasses
import math

import numpy as np
import pytest

from resad_jax.data import features as F
from resad_jax.data import raster

# ---------------------------------------------------------------------------------------------
# Official fixtures (navsim_mini: what NAVSIM v2.2 / v1.1 returned for 14 scenes)
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def mini(fixtures_dir):
    from resad_jax.data.navsim import SceneFilter, SceneLoader

    root = fixtures_dir / "navsim_mini"
    loader = SceneLoader(root / "dataset", "test", SceneFilter(frame_interval=1))
    return root, loader


@pytest.fixture(scope="module")
def mini_samples(mini):
    root, loader = mini
    out = {}
    for tok in loader.tokens:
        scene = loader.load(tok)
        s = F.build_features(scene)
        s.update(F.build_targets(scene))
        out[tok] = (s, dict(np.load(root / "official_features" / f"{tok}.npz")))
    return out


def test_same_scene_tokens(mini):
    root, loader = mini
    assert sorted(loader.tokens) == sorted(p.stem for p in (root / "official_features").glob("*.npz"))
    assert len(loader.tokens) == 14


def test_official_exact_arrays(mini_samples):
    for tok, (s, o) in mini_samples.items():
        assert s["lidar_bev"].shape == (256, 256, 1) and s["lidar_bev"].dtype == np.float32
        np.testing.assert_allclose(s["lidar_bev"][..., 0], o["lidar_feature"][0], atol=1e-5, err_msg=tok)
        np.testing.assert_allclose(s["ego_status"], o["status_feature"], atol=1e-5, err_msg=tok)
        assert s["trajectory"].shape == (8, 3) and s["trajectory"].dtype == np.float32
        np.testing.assert_allclose(s["trajectory"], o["trajectory"], atol=1e-5, err_msg=tok)
        np.testing.assert_allclose(s["agent_states"], o["agent_states"], atol=1e-5, err_msg=tok)
        np.testing.assert_array_equal(s["agent_labels"], o["agent_labels"], err_msg=tok)


def test_official_bev_semantic(mini_samples):
    agree = []
    for tok, (s, o) in mini_samples.items():
        assert s["bev_semantic"].shape == (128, 256) and s["bev_semantic"].dtype == np.int32
        agree.append(np.mean(s["bev_semantic"] == o["bev_semantic_map"].astype(np.int32)))
    assert min(agree) >= 0.99, agree
    # The rasteriser is a port of OpenCV's integer algorithms: on these scenes it is exact.
    assert min(agree) == 1.0, agree
    # Every class appears somewhere (so the check is not vacuous).
    classes = set(np.unique(np.concatenate([s["bev_semantic"].ravel() for s, _ in mini_samples.values()])))
    assert classes == set(range(7))


def test_official_camera(mini_samples):
    worst = 0.0
    for tok, (s, o) in mini_samples.items():
        assert s["camera"].shape == (256, 1024, 3) and s["camera"].dtype == np.float32
        ref = np.transpose(o["camera_feature"], (1, 2, 0))  # official CHW -> NHWC
        worst = max(worst, float(np.abs(s["camera"] - ref).max()))
    assert worst <= 2 / 255 + 1e-7, worst * 255


# ---------------------------------------------------------------------------------------------
# LiDAR histogram
# ---------------------------------------------------------------------------------------------


def test_lidar_point_in_known_cell():
    pts = np.array([[10.1, -3.3, 1.0]], np.float32)
    bev = F.lidar_bev_histogram(pts)
    # x = 10.1 -> bin floor((10.1 + 32) / 0.25) = 168; y = -3.3 -> floor(28.7 / 0.25) = 114
    assert bev.shape == (256, 256, 1)
    assert bev[168, 114, 0] == pytest.approx(0.2)
    assert bev.sum() == pytest.approx(0.2)


def test_lidar_edges_heights_and_saturation():
    pts = np.array(
        [
            [32.0, 32.0, 1.0],  # on the last edge: last bin (histogramdd)
            [-32.0, -32.0, 1.0],  # first bin
            [1.25, -3.5, 1.0],  # interior edges: upper bin
            [0.0, 0.0, 0.2],  # float32(0.2) is not > 0.2: dropped
            [0.0, 0.1, 0.21],  # kept
            [5.0, 5.0, 100.0],  # z >= 100: dropped
            [5.0, 5.2, 99.5],  # kept
            [32.01, 0.0, 1.0],  # outside
        ]
        + [[-10.0, 10.0, 2.0]] * 7,  # 7 points in one cell: clipped at 5
        np.float32,
    )
    bev = F.lidar_bev_histogram(pts)[..., 0]
    assert bev[255, 255] == pytest.approx(0.2)
    assert bev[0, 0] == pytest.approx(0.2)
    assert bev[133, 114] == pytest.approx(0.2)  # (1.25 + 32) / 0.25 = 133, (-3.5 + 32) / 0.25 = 114
    # (0, 0, 0.2) dropped, (0, 0.1, 0.21) kept: both in cell (128, 128)
    assert bev[128, 128] == pytest.approx(0.2)
    assert bev[148, 148] == pytest.approx(0.2)  # (5, 5.2, 99.5) kept, (5, 5, 100) dropped
    assert bev[88, 168] == 1.0  # 7 points, saturated
    assert bev.sum() == pytest.approx(5 * 0.2 + 1.0)


def test_lidar_matches_numpy_histogramdd():
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.uniform(-40, 40, (5000, 2)), rng.uniform(-1, 3, (5000, 1))], 1).astype(np.float32)
    pts[:50, :2] = np.round(pts[:50, :2] * 4) / 4  # many points exactly on edges
    for res, rng_m in ((256, 32.0), (64, 32.0), (100, 20.0)):
        keep = pts[(pts[:, 2] < np.float32(100)) & (pts[:, 2] > np.float32(0.2))]
        edges = np.linspace(-rng_m, rng_m, res + 1)
        h = np.histogramdd(keep[:, :2], bins=(edges, edges))[0]
        h[h > 5] = 5
        np.testing.assert_array_equal(F.lidar_bev_histogram(pts, res, rng_m)[..., 0], (h / 5).astype(np.float32))


# ---------------------------------------------------------------------------------------------
# Camera: crop / stitch order, resize
# ---------------------------------------------------------------------------------------------


def _solid(h, w, value):
    return np.full((h, w, 3), value, np.uint8)


def test_camera_crop_and_stitch_order():
    l0, f0, r0 = _solid(1080, 1920, 10), _solid(1080, 1920, 20), _solid(1080, 1920, 30)
    for img in (l0, f0, r0):  # the regions the crop removes
        img[:28] = 255
        img[-28:] = 255
    l0[:, :416] = 255
    l0[:, -416:] = 255
    r0[:, :416] = 255
    r0[:, -416:] = 255
    st = F.stitch_cameras(l0, f0, r0)
    assert st.shape == (1024, 1088 + 1920 + 1088, 3)
    assert (st[:, :1088] == 10).all() and (st[:, 1088:3008] == 20).all() and (st[:, 3008:] == 30).all()
    cam = F.camera_feature(l0, f0, r0, 256, 1024)
    assert cam.shape == (256, 1024, 3) and cam.dtype == np.float32
    # 4096 -> 1024 columns: l0 -> 0..271, f0 -> 272..751, r0 -> 752..1023
    np.testing.assert_array_equal(cam[:, :272], np.float32(10) / np.float32(255))
    np.testing.assert_array_equal(cam[:, 272:752], np.float32(20) / np.float32(255))
    np.testing.assert_array_equal(cam[:, 752:], np.float32(30) / np.float32(255))


def test_camera_crop_scales_with_image_size():
    assert F.camera_crop_box(1080, 1920, True) == (28, 1052, 416, 1504)
    assert F.camera_crop_box(1080, 1920, False) == (28, 1052, 0, 1920)
    assert F.camera_crop_box(540, 960, True) == (14, 526, 208, 752)
    small = [np.random.default_rng(i).integers(0, 256, (540, 960, 3), dtype=np.uint8) for i in range(3)]
    # 2x (half-pixel fast path), 1.5x / 7.3x (generic fixed-point path): all equal the generic resize
    # of the explicit stitch.
    for h, w in ((256, 1024), (340, 1360), (70, 280)):
        cam = F.camera_feature(*small, height=h, width=w)
        ref = F.resize_bilinear_u8(F.stitch_cameras(*small), h, w).astype(np.float32) / 255
        np.testing.assert_array_equal(cam, ref)


def _bilinear_float(img, out_h, out_w):
    """float64 half-pixel bilinear with edge clamping (what cv2 INTER_LINEAR approximates)."""
    def coords(src, dst):
        f = (np.arange(dst) + 0.5) * src / dst - 0.5
        f = np.clip(f, 0, src - 1)
        i0 = np.floor(f).astype(int)
        i1 = np.minimum(i0 + 1, src - 1)
        return i0, i1, f - i0
    r0, r1, fy = coords(img.shape[0], out_h)
    c0, c1, fx = coords(img.shape[1], out_w)
    x = img.astype(np.float64)
    top = x[r0][:, c0] * (1 - fx)[None, :, None] + x[r0][:, c1] * fx[None, :, None]
    bot = x[r1][:, c0] * (1 - fx)[None, :, None] + x[r1][:, c1] * fx[None, :, None]
    return top * (1 - fy)[:, None, None] + bot * fy[:, None, None]


@pytest.mark.parametrize("shape,out", [((64, 256), (16, 64)), ((50, 70), (31, 33)), ((40, 60), (80, 90)),
                                       ((1024, 4096), (64, 256))])
def test_resize_matches_float_bilinear(shape, out):
    img = np.random.default_rng(1).integers(0, 256, shape + (3,), dtype=np.uint8)
    got = F.resize_bilinear_u8(img, *out).astype(np.float64)
    ref = _bilinear_float(img, *out)
    assert np.abs(got - ref).max() <= 1.0


def test_resize_integer_factor_is_rounded_block_mean():
    img = np.random.default_rng(2).integers(0, 256, (16, 32, 3), dtype=np.uint8)
    got = F.resize_bilinear_u8(img, 4, 8)  # factor 4: rows 4i+1, 4i+2 and columns 4j+1, 4j+2
    s = img.astype(int)
    blk = s[1::4][:, 1::4] + s[1::4][:, 2::4] + s[2::4][:, 1::4] + s[2::4][:, 2::4]
    np.testing.assert_array_equal(got, (blk + 2) // 4)


# ---------------------------------------------------------------------------------------------
# Targets: trajectory, agents, BEV boxes
# ---------------------------------------------------------------------------------------------


def test_trajectory_target_known_motion():
    # Ego drives at 10 m/s along heading 0.7 rad from (100, 200), turning at 0.1 rad per frame
    # after the current frame (index 3).
    h0, v, dt = 0.7, 10.0, 0.5
    poses = [np.array([100.0, 200.0, h0])]
    for k in range(13):
        x, y, h = poses[-1]
        turn = 0.1 if k >= 3 else 0.0
        poses.append(np.array([x + v * dt * math.cos(h), y + v * dt * math.sin(h), h + turn]))
    poses = np.stack(poses)
    traj = F.trajectory_target(poses, current_index=3, num_poses=8)
    assert traj.shape == (8, 3) and traj.dtype == np.float32
    # Hand-derived in the ego frame of frame 3: heading increments 0.1 per frame, first step straight.
    exp = [np.zeros(3)]
    for k in range(8):
        x, y, h = exp[-1]
        exp.append(np.array([x + v * dt * math.cos(h), y + v * dt * math.sin(h), h + 0.1]))
    exp = np.stack(exp[1:])
    np.testing.assert_allclose(traj, exp, atol=1e-5)


def test_agent_targets_filter_and_order():
    boxes = np.array([
        [10, 0, 0, 4, 2, 1.5, 0.1],  # vehicle d=10
        [3, 4, 0, 4.5, 1.9, 1.5, -0.2],  # vehicle d=5
        [32, 32, 0, 4, 2, 1.5, 0],  # vehicle on the range corner: kept
        [32.5, 0, 0, 4, 2, 1.5, 0],  # vehicle outside: dropped
        [1, 1, 0, 0.6, 0.6, 1.7, 0],  # pedestrian: dropped
    ], np.float64)
    names = np.array(["vehicle", "vehicle", "vehicle", "vehicle", "pedestrian"])
    states, labels = F.agent_targets(boxes, names, num_agents=4)
    assert states.shape == (4, 5) and labels.tolist() == [True, True, True, False]
    np.testing.assert_allclose(states[0], [3, 4, -0.2, 4.5, 1.9], rtol=1e-6)
    np.testing.assert_allclose(states[1], [10, 0, 0.1, 4, 2], rtol=1e-6)
    np.testing.assert_allclose(states[2], [32, 32, 0, 4, 2])
    assert (states[3] == 0).all()
    s2, l2 = F.agent_targets(boxes, names, num_agents=1)
    assert l2.tolist() == [True] and s2[0, 0] == 3
    # data.agent_classes with "pedestrian": the pedestrian (d = 1.4) joins the detections, nearest first.
    s3, l3 = F.agent_targets(boxes, names, num_agents=4, classes=("vehicle", "pedestrian"))
    assert l3.tolist() == [True, True, True, True]
    np.testing.assert_allclose(s3[0], [1, 1, 0, 0.6, 0.6])
    np.testing.assert_allclose(s3[1:], states[:3])
    s4, l4 = F.agent_targets(boxes, names, num_agents=4, classes=("pedestrian",))
    assert l4.tolist() == [True, False, False, False] and s4[0, 0] == 1
    for bad in ((), ("pedestrains",)):  # empty, or a typo that would silently keep nothing
        with pytest.raises(F.FeatureError, match="data.agent_classes"):
            F.agent_targets(boxes, names, classes=bad)


def test_build_targets_agent_classes_from_config(mini):
    """build_targets reads data.agent_classes on real NAVSIM scenes: the default keeps the official
    vehicle-only agents; with pedestrians the targets are the in-range vehicle and pedestrian boxes,
    nearest first, and nothing else of the sample changes."""
    from resad_jax.config import DataConfig
    _, loader = mini
    d = DataConfig()
    ped = dataclasses.replace(d, agent_classes=("vehicle", "pedestrian"))
    more = 0
    for tok in loader.tokens:
        scene = loader.load(tok)
        base, with_ped = F.build_targets(scene, d), F.build_targets(scene, ped)
        ann = scene.frames[scene.current_index].annotations
        b, n = np.asarray(ann.boxes).reshape(-1, 7), np.asarray(ann.names)
        inside = (np.abs(b[:, 0]) <= d.lidar_range_m) & (np.abs(b[:, 1]) <= d.lidar_range_m)
        n_veh = int(((n == "vehicle") & inside).sum())
        n_ped = int(((n == "pedestrian") & inside).sum())
        assert base["agent_labels"].sum() == min(n_veh, d.num_agents), tok
        assert with_ped["agent_labels"].sum() == min(n_veh + n_ped, d.num_agents), tok
        dist = np.hypot(*with_ped["agent_states"][with_ped["agent_labels"], :2].T)
        assert (np.diff(dist) >= -1e-6).all(), tok
        for k in ("trajectory", "bev_semantic"):
            np.testing.assert_array_equal(base[k], with_ped[k], err_msg=tok)
        more += int(with_ped["agent_labels"].sum() - base["agent_labels"].sum())
    assert more > 0  # the fixture's scenes hold pedestrians in range


def test_box_paints_right_bev_pixels():
    # Vehicle box centred at x = 10 m, y = 0, heading 0, 4 m x 2 m -> x in [8, 12], y in [-1, 1]
    # -> x_px = x / 0.25 in [32, 48], y_px = y / 0.25 + 128 in [124, 132]; OpenCV fills the closed
    # pixel rectangle including its outline.
    boxes = np.array([[10.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
    bev = F.bev_semantic_map(boxes=boxes, names=["vehicle"])
    exp = np.zeros((128, 256), np.int32)
    exp[32:49, 124:133] = 5
    np.testing.assert_array_equal(bev, exp)
    # Later classes overwrite earlier ones; a box behind the ego (x < 0) is outside the target.
    boxes2 = np.array([[10.0, 0.0, 0.0, 1.0, 1.0, 1.5, 0.0], [-10.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
    bev2 = F.bev_semantic_map(boxes=np.concatenate([boxes, boxes2]), names=["vehicle", "pedestrian", "vehicle"])
    assert (bev2[38:43, 126:131] == 6).all() and (bev2 == 6).sum() == 25 and (bev2 == 5).sum() == 17 * 9 - 25


def test_bev_road_polygon_and_centerline_pixels():
    road = [np.array([[0.0, -2.0], [20.0, -2.0], [20.0, 2.0], [0.0, 2.0], [0.0, -2.0]])]
    line = [np.array([[2.5, 0.0], [7.5, 0.0]])]
    bev = F.bev_semantic_map(road_polygons=road, centerlines=line)
    exp = np.zeros((128, 256), np.int32)
    exp[0:81, 120:137] = 1  # x_px 0..80, y_px 120..136
    # thickness-2 polyline (10, 128) -> (30, 128): rows y 127..129 over x 10..30, plus round caps.
    exp[10:31, 127:130] = 3
    exp[9, 128] = 3
    exp[31, 128] = 3
    np.testing.assert_array_equal(bev, exp)


def test_to_local_coords_and_pixels():
    ego = (100.0, 50.0, math.pi / 2)  # facing +y (north)
    pts = np.array([[100.0, 60.0], [95.0, 50.0]])  # 10 m ahead, 5 m to the left
    np.testing.assert_allclose(F.to_local_coords(pts, ego), [[10.0, 0.0], [0.0, 5.0]], atol=1e-12)
    # truncation toward zero, as numpy's astype(int32)
    np.testing.assert_array_equal(F.coords_to_pixel(np.array([[-0.1, -0.1], [0.3, 0.3]]), 0.25, 256),
                                  [[0, 127], [1, 129]])


# ---------------------------------------------------------------------------------------------
# Rasteriser internals
# ---------------------------------------------------------------------------------------------


def test_line8_closed_form_matches_reference_iterator():
    rng = np.random.default_rng(0)
    for _ in range(3000):
        x1, y1, x2, y2 = (int(v) for v in rng.integers(-30, 70, 4))
        xs, ys = raster.line8_pixels(40, 30, x1, y1, x2, y2)
        rx, ry = raster.line8_pixels_reference(40, 30, x1, y1, x2, y2)
        assert xs.tolist() == rx and ys.tolist() == ry, (x1, y1, x2, y2)


def test_fill_poly_triangle_and_even_odd():
    m = np.zeros((20, 20), np.uint8)
    raster.fill_poly(m, [np.array([[2, 2], [12, 2], [2, 12]])], 1)
    # right triangle: row y covers x in [2, 14 - y] (outline included)
    exp = np.zeros_like(m)
    for y in range(2, 13):
        exp[y, 2 : 15 - y] = 1
    np.testing.assert_array_equal(m, exp)
    # Two nested squares in ONE call: even-odd leaves a hole (outlines still drawn).
    m2 = np.zeros((20, 20), np.uint8)
    raster.fill_poly(m2, [np.array([[0, 0], [15, 0], [15, 15], [0, 15]]), np.array([[5, 5], [10, 5], [10, 10], [5, 10]])], 1)
    assert m2[7, 7] == 0 and m2[2, 2] == 1 and m2[5, 7] == 1 and m2[15, 15] == 1


def test_scene_wrappers_error_names_token(mini):
    _, loader = mini
    scene = loader.load(loader.tokens[0])
    frame = scene.current_frame
    bad = dataclasses.replace(frame, cameras={k: v for k, v in frame.cameras.items() if k != "CAM_F0"})
    scene2 = dataclasses.replace(scene, frames=[bad if f is frame else f for f in scene.frames])
    with pytest.raises(F.FeatureError, match=f"scene {scene.token}.*CAM_F0"):
        F.build_features(scene2)


# ---------------------------------------------------------------------------------------------
# Scoring scene (PDM scenario JSON)
# ---------------------------------------------------------------------------------------------


def test_scene_to_json_dict_against_official_loader(mini):
    root, loader = mini
    tok = loader.tokens[3]
    scene = loader.load(tok)
    ref = np.load(root / "official_loader" / f"{tok}.npz")
    d = F.scene_to_json_dict(scene)
    g = ref["scene_global_ego_pose"]
    assert d["name"] == tok
    np.testing.assert_allclose([d["ego"][k] for k in ("x", "y", "heading")], g[3], atol=1e-9)
    np.testing.assert_allclose([[e[k] for k in ("x", "y", "heading")] for e in d["ego_history"]], g[:3], atol=1e-9)
    np.testing.assert_allclose(d["ego"]["vx"], ref["agent_ego_velocity"][3, 0], rtol=1e-6)
    np.testing.assert_allclose(d["human_trajectory"], ref["future_trajectory_10"][:8], atol=1e-9)
    assert d["route_roadblock_ids"] == [str(r) for r in ref["roadblock_ids"]]
    # Agents: t = 0 state = the current box moved to the global frame (box centre).
    agents = {a["token"]: a for a in d["agents"]}
    x0, y0, h0 = g[3]
    for box, name, tok_a, vel in zip(ref["current_boxes"], ref["current_names"], ref["current_track_tokens"],
                                     ref["current_velocity_3d"]):
        a = agents[str(tok_a)]
        assert a["type"] == name and len(a["states"]) == 11
        gx = x0 + math.cos(h0) * box[0] - math.sin(h0) * box[1]
        gy = y0 + math.sin(h0) * box[0] + math.cos(h0) * box[1]
        gvx = math.cos(h0) * vel[0] - math.sin(h0) * vel[1]
        np.testing.assert_allclose(a["states"][0][:2], [gx, gy], atol=1e-6)
        np.testing.assert_allclose(a["states"][0][3], gvx, atol=1e-6)
        assert abs(math.remainder(a["states"][0][2] - (box[6] + h0), 2 * math.pi)) < 1e-9
    # Traffic lights: the current frame's red flags are entry 0.
    lights = {t["lane_connector_id"]: t["red"] for t in d["traffic_lights"]}
    for lc, red in ref["traffic_lights"]:
        assert lights[str(lc)][0] == bool(red) and len(lights[str(lc)]) == 9
    # Map: every lane the BEV query found is there, successors point to known lanes.
    lane_ids = {ln["id"] for ln in d["map"]["lanes"]}
    assert set(ref["map_ids_LANE"]) <= lane_ids
    assert all(s in lane_ids for ln in d["map"]["lanes"] for s in ln["successors"])
    assert any(rb["is_connector"] for rb in d["map"]["roadblocks"]) and d["map"]["intersections"]
    import json

    json.dumps(d)  # plain JSON types only


def test_build_scoring_scene(mini):
    pytest.importorskip("resad_jax.pdm.scene", reason="the PDM scene module (branch pdm) is not merged")
    from resad_jax.config import ScoringConfig

    _, loader = mini
    scene = loader.load(loader.tokens[0])
    s = F.build_scoring_scene(scene, ScoringConfig(max_polygon_vertices=128))
    assert bool(np.asarray(s.has_human)) and int(np.asarray(s.centerline_mask).sum()) > 10
    np.testing.assert_allclose(np.asarray(s.human_trajectory), scene.get_future_trajectory(8), atol=1e-4)
    assert int(np.asarray(s.agent_exists).sum()) == len(F.scene_to_json_dict(scene)["agents"])
