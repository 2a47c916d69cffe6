"""Synthetic world: determinism, NAVSIM-format validity, expert safety, camera and LiDAR geometry."""

import math
from pathlib import Path

import numpy as np
import pytest

from resad_jax import geometry as geo
from resad_jax.data import synthetic as syn
from resad_jax.data.synthetic import stats as synthetic_stats
from resad_jax.data.synthetic.render import CameraRenderer, CameraRig, Lidar, GroundPainter
from resad_jax.data.synthetic.sim import EGO_LENGTH, EGO_REAR_TO_CENTER, EGO_WIDTH
from resad_jax.data.synthetic.world import WorldMap

FRAMES = 16  # 3 scenes per log
SIZE = (96, 54)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("syn")
    out = root / "a"
    metas = syn.generate(out, train_logs=1, test_logs=1, seed=5, image_size=SIZE, num_frames=FRAMES, workers=1,
                         lidar_cfg=dict(beams=16, azimuth_steps=180), progress=False)
    return out, metas


def _files(root: Path) -> dict:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
            and ".maplocks" not in p.parts}


def test_same_seed_gives_identical_bytes(dataset, tmp_path):
    out, _ = dataset
    b = tmp_path / "b"
    syn.generate(b, train_logs=1, test_logs=1, seed=5, image_size=SIZE, num_frames=FRAMES, workers=2,
                 lidar_cfg=dict(beams=16, azimuth_steps=180), progress=False)
    fa, fb = _files(out), _files(b)
    assert sorted(fa) == sorted(fb)
    diff = [k for k in fa if fa[k] != fb[k]]
    assert not diff, f"files differ: {diff[:5]}"
    assert any(k.endswith(".pkl") for k in fa) and any(k.endswith(".pcd") for k in fa)


def test_refuses_to_overwrite(dataset):
    out, _ = dataset
    with pytest.raises(FileExistsError):
        syn.generate(out, train_logs=1, test_logs=0, seed=5, image_size=SIZE, num_frames=FRAMES, workers=1,
                     progress=False)
    with pytest.raises(ValueError, match="14 frames"):
        syn.generate(out.parent / "c", train_logs=1, test_logs=0, num_frames=10, workers=1, progress=False)


def test_verify_and_loader(dataset):
    from resad_jax.data.navsim import SceneFilter, SceneLoader
    from resad_jax.data.verify import verify_split

    out, _ = dataset
    for split, name in (("train", "navtrain"), ("test", "navtest")):
        sf = SceneFilter.from_file(out / "scene_filters" / f"{name}.yaml")
        rep = verify_split(out, split, sf, sensor_frames="all")
        assert rep.ok, rep.summary()
        loader = SceneLoader(out, split, sf)
        assert len(loader) == FRAMES - 13
        for tok in loader.tokens:
            sc = loader.load(tok)
            assert len(sc.frames) == 14
            assert sc.frames[3].token == tok
            img = sc.frames[3].load_camera("CAM_F0")
            assert img.shape == (SIZE[1], SIZE[0], 3)
            pc = sc.frames[3].load_lidar()
            assert pc.shape[0] == 6 and pc.shape[1] > 100
    # map topology as the reader sees it
    from resad_jax.data.gpkg import get_map, resolve_map_path

    m = get_map(resolve_map_path(out / "maps", syn.LOCATION))
    lanes = m.get_layer("LANE")
    conns = m.get_layer("LANE_CONNECTOR")
    assert len(lanes) > 50 and len(conns) > 50
    assert len(m.get_layer("INTERSECTION")) == 9 and len(m.get_layer("STOP_LINE")) == 36
    assert len(m.get_layer("CROSSWALK")) > 0 and len(m.get_layer("WALKWAYS")) > 0
    assert len(m.get_layer("CARPARK_AREA")) > 0


def _drivable_polys(m, xy):
    objs = m.get_proximal_map_objects(xy, 30.0, ["ROADBLOCK", "ROADBLOCK_CONNECTOR", "INTERSECTION",
                                                  "CARPARK_AREA"])
    polys = [o.polygon for v in objs.values() for o in v if o.polygon is not None]
    V = max(len(p) for p in polys)
    P = np.zeros((len(polys), V, 2))
    M = np.zeros((len(polys), V), bool)
    for i, p in enumerate(polys):
        P[i, : len(p)] = p
        M[i, : len(p)] = True
    return P, M


def test_expert_never_collides_and_stays_on_road(dataset):
    """Over every written frame: the ego box overlaps no annotated box and all four footprint
    corners lie in the drivable area of the written map."""
    from resad_jax.data.gpkg import get_map, resolve_map_path
    from resad_jax.data.navsim import read_log
    from resad_jax.data.scene import quaternion_yaw

    out, _ = dataset
    m = get_map(resolve_map_path(out / "maps", syn.LOCATION))
    n = 0
    for lp in sorted((out / "navsim_logs").rglob("*.pkl")):
        for f in read_log(lp):
            ego = np.array([EGO_REAR_TO_CENTER, 0.0, 0.0, EGO_LENGTH, EGO_WIDTH])
            b = f["anns"]["gt_boxes"]
            if len(b):
                boxes = b[:, [0, 1, 6, 3, 4]]
                assert not np.any(geo.boxes_overlap(ego[None], boxes)), f"{lp.name} frame {f['frame_idx']}"
            xy = f["ego2global_translation"][:2]
            yaw = quaternion_yaw(f["ego2global_rotation"])
            corners = geo.box_corners(np.array([xy[0] + EGO_REAR_TO_CENTER * math.cos(yaw),
                                                xy[1] + EGO_REAR_TO_CENTER * math.sin(yaw), yaw,
                                                EGO_LENGTH, EGO_WIDTH]))
            P, M = _drivable_polys(m, xy)
            inside = geo.points_in_polygon(np.broadcast_to(corners, (len(P), 4, 2)), P, M)
            assert inside.any(axis=0).all(), f"{lp.name} frame {f['frame_idx']}: corner off road"
            n += 1
    assert n == 2 * FRAMES


def test_frames_consistent(dataset):
    """Route ids exist in the map, the driving command is one-hot, velocities match positions."""
    from resad_jax.data.navsim import read_log
    from resad_jax.data.scene import quaternion_yaw

    out, _ = dataset
    world = WorldMap(5)
    rb = set(world.groups) | set(world.group_connectors)
    for lp in sorted((out / "navsim_logs").rglob("*.pkl")):
        fr = read_log(lp)
        for f in fr:
            assert f["roadblock_ids"] and all(int(r) in rb for r in f["roadblock_ids"])
            assert f["driving_command"].sum() == 1 and f["driving_command"][3] == 0
            lc = {c for c, _ in f["traffic_lights"]}
            assert lc <= set(world.connectors)
        xy = np.array([f["ego2global_translation"][:2] for f in fr])
        v = np.array([f["ego_dynamic_state"][0] for f in fr])
        disp = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        # displacement over 0.5 s vs the mean of the end speeds (trapezoid; accelerations are smooth)
        np.testing.assert_allclose(disp, 0.25 * (v[1:] + v[:-1]), atol=0.35)
        yaw = np.array([quaternion_yaw(f["ego2global_rotation"]) for f in fr])
        moving = disp > 0.5
        head = np.arctan2(np.diff(xy[:, 1]), np.diff(xy[:, 0]))
        mid = np.angle(np.exp(1j * (yaw[:-1] + np.angle(np.exp(1j * (yaw[1:] - yaw[:-1]))) / 2)))
        assert np.all(np.abs(np.angle(np.exp(1j * (head - mid))))[moving] < 0.1)


def test_box_in_front_shows_in_cam_f0():
    rig = CameraRig(320, 180)
    r = CameraRenderer(rig, ("CAM_F0",))
    tex = np.zeros((int((130 + 60) / 0.2), int(220 / 0.2), 3), np.uint8) + 80
    box = dict(center=(15.0, 1.0, 0.0), yaw=0.2, l=4.5, w=1.9, h=1.6, color=(255, 0, 255))
    img = r.render("CAM_F0", tex, [box])
    # project the box's rear face centre (facing the camera)
    c = np.array([15.0 - 2.25 * math.cos(0.2), 1.0 - 2.25 * math.sin(0.2), 0.8])
    uv, z = rig.project("CAM_F0", c[None])
    u, v = int(uv[0, 0]), int(uv[0, 1])
    assert 0 < u < 320 and 0 < v < 180 and z[0] > 0
    px = img[v, u].astype(int)
    assert px[0] > 100 and px[2] > 100 and px[1] < 40, px
    # the silhouette matches the projected corners' bounding box
    ys, xs = np.nonzero((img[..., 0] > 100) & (img[..., 2] > 100) & (img[..., 1] < 40))
    from resad_jax.data.synthetic.render import _cuboid

    corners, _, _ = _cuboid(box)
    uvc, _ = rig.project("CAM_F0", corners)
    assert abs(xs.min() - uvc[:, 0].min()) <= 1.5 and abs(xs.max() - uvc[:, 0].max()) <= 1.5
    assert abs(ys.min() - uvc[:, 1].min()) <= 1.5 and abs(ys.max() - uvc[:, 1].max()) <= 1.5
    # without the box the pixel is not magenta; a box behind the camera does not appear
    img0 = r.render("CAM_F0", tex, [dict(box, center=(-15.0, 1.0, 0.0))])
    assert not ((img0[..., 0] > 100) & (img0[..., 2] > 100) & (img0[..., 1] < 40)).any()


def test_box_in_written_cam_f0(tmp_path):
    """Through JPEG: a box 12 m ahead renders where the written intrinsics/extrinsics project it."""
    from resad_jax.data.navsim import read_jpeg
    from resad_jax.data.writer import write_jpeg

    rig = CameraRig(192, 108)
    r = CameraRenderer(rig, ("CAM_F0",))
    tex = GroundPainter(WorldMap(0)).texture(np.array([500.0, 500.0]), 0.0)  # far from any road
    img = r.render("CAM_F0", tex, [dict(center=(12.0, 0.0, 0.0), yaw=0.0, l=4.0, w=2.0, h=1.5,
                                        color=(255, 0, 255))])
    p = write_jpeg(tmp_path / "f0.jpg", img, quality=95)
    dec = read_jpeg(p)
    cal = rig.calibration("CAM_F0")
    K, R, t = cal["cam_intrinsic"], cal["sensor2lidar_rotation"], cal["sensor2lidar_translation"]
    pt_ego = np.array([10.0, 0.0, 0.75])  # rear face centre
    pc = R.T @ (pt_ego - np.array([1.55, 0.0, 1.87]) - t)
    uv = K @ (pc / pc[2])
    px = dec[int(uv[1]), int(uv[0])].astype(int)
    assert px[0] > 100 and px[2] > 100 and px[1] < 60, px  # shaded rear face: 0.55 x 255


def test_lidar_returns_lie_on_box_surface():
    lid = Lidar(beams=32, azimuth_steps=720, noise_m=0.02)
    box = dict(center=(9.0, 3.0, 0.0), yaw=0.4, l=4.5, w=2.0, h=1.6)
    pts = lid.scan([box], np.random.default_rng(0))
    assert pts.dtype == np.float32 and pts.shape[0] == 6
    x, y, z = pts[0].astype(float), pts[1].astype(float), pts[2].astype(float)
    c, s = math.cos(0.4), math.sin(0.4)
    lx = (x - 9.0) * c + (y - 3.0) * s
    ly = -(x - 9.0) * s + (y - 3.0) * c
    near = (np.abs(lx) < 2.25 + 0.3) & (np.abs(ly) < 1.0 + 0.3) & (z > 0.05) & (z < 1.9)
    assert near.sum() > 50
    # distance to the box surface (outside: positive, inside: negative)
    dx, dy, dz = np.abs(lx) - 2.25, np.abs(ly) - 1.0, np.abs(z - 0.8) - 0.8
    out = np.sqrt(np.maximum(dx, 0) ** 2 + np.maximum(dy, 0) ** 2 + np.maximum(dz, 0) ** 2)
    inside = np.minimum(np.maximum(np.maximum(dx, dy), dz), 0)
    dist = (out + inside)[near]
    assert np.abs(dist).max() < 5 * 0.02 + 1e-3
    # ground returns at z ~ 0 within the noise, nothing beyond the range limit
    ground = ~near
    assert np.abs(z[ground]).max() < 0.2
    r = np.linalg.norm(pts[:3].T - np.array([1.55, 0.0, 1.87]), axis=1)
    assert r.max() <= 80.0 + 0.1


PDM_LOGS, PDM_SEED = 4, 0


@pytest.fixture(scope="module")
def pdm_sample(tmp_path_factory):
    """A fixed sample for the expert-PDMS test: 4 logs x 16 frames (12 scenes), tiny sensors (the
    trajectories and agents do not depend on them)."""
    out = tmp_path_factory.mktemp("synpdm") / "d"
    syn.generate(out, train_logs=PDM_LOGS, test_logs=0, seed=PDM_SEED, image_size=(16, 16), num_frames=FRAMES,
                 workers=1, lidar_cfg=dict(beams=2, azimuth_steps=16), progress=False)
    return out


def test_expert_pdm_share(pdm_sample):
    """Issue target: the logged expert scores PDMS >= 0.9 (project scorer, v1, PDM-Closed as the EP
    reference) on >= 95 % of scenes. On this 12-scene sample every scene must pass NC and DAC and at
    least 11 of 12 reach 0.9 (now 12/12; the expert before the PDM-Closed-like retune reached 7/12
    here, ~70 % of the default train split); the dataset-size numbers are in resad_jax/data/synthetic/README.md."""
    pytest.importorskip("jax")
    st = synthetic_stats.expert_pdm_scores(pdm_sample, "train", max_scenes=100, rows_out=True)
    assert st["scenes"] == PDM_LOGS * (FRAMES - 13), st  # none skipped for the scorer's padded sizes
    assert st["failures"]["nc"] == 0 and st["failures"]["dac"] == 0, st
    ok = sum(r["pdms"] >= 0.9 for r in st["rows"])
    assert ok >= st["scenes"] - 1, [(r["behaviour"], round(r["pdms"], 3), r["ep"], r["ttc"], r["c"]) for r in st["rows"]]
    assert abs(st["share_pdms_ge_0_9"] - ok / st["scenes"]) < 1e-9
    # the breakdown adds up
    assert sum(b["scenes"] for b in st["by_behaviour"].values()) == st["scenes"]
    assert sum(b["ok"] for b in st["by_behaviour"].values()) == ok


def test_map_polygons_contain_their_centrelines():
    """Each lane's centreline lies inside its own lane polygon and its roadblock polygon, not in the
    opposite direction's; connectors inside their polygons; polygons fit the PDM padding."""
    w = WorldMap(2)
    for lane in w.lanes.values():
        mid = lane.path.xy[1:-1]
        assert geo.points_in_polygon(mid, lane.polygon).all(), lane.id
        assert geo.points_in_polygon(mid, w.groups[lane.group].polygon).all(), lane.id
        other = [g for g in w.edges[lane.edge].groups if g != lane.group][0]
        assert not geo.points_in_polygon(mid, w.groups[other].polygon).any(), lane.id
        # travel direction: the polygon is counter-clockwise (right boundary first, in travel order)
        p = lane.polygon
        area = 0.5 * np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1])
        assert area > 0, lane.id
    for c in w.connectors.values():
        assert geo.points_in_polygon(c.path.xy[1:-1], c.polygon).all(), c.id
    for tab in w.layer_tables().values():
        if tab["geometry_type"] == "POLYGON":
            assert all(len(r["geometry"]) <= 60 for r in tab["rows"])
