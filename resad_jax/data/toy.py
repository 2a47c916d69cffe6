"""A small NAVSIM-format dataset written with `resad_jax.data.writer` (tests and examples).

`toy_map_layers()` is a 4-way junction (origin = its centre, shifted by `ORIGIN` into UTM 11N):
four arms (W, S, E, N), each with an inbound and an outbound one-lane lane group (8 lanes, 8 lane
groups), 12 lane connectors through the junction (left / straight / right from every inbound lane;
each in its own lane-group connector), an intersection, 4 crosswalks, 8 walkways, 4 stop polygons,
boundaries, baseline paths, road segments, a carpark and a generic drivable area.
Lane width 4 m, right-hand traffic; arm lanes span 10..100 m from the centre.

`write_toy_dataset(root)` writes that map plus logs whose ego drives east along the W inbound lane
(frames 0.5 s apart), agents, JPEG cameras (one log at 1920x1080, the others reduced) and PCDs, and
returns what it wrote so tests can compare.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from resad_jax.data import writer
from resad_jax.data.scene import CAMERA_NAMES

ORIGIN = np.array([664430.0, 3997170.0])
LANE_W = 4.0
JUNCTION = 10.0  # half size of the junction box
ARM_LEN = 100.0
ARMS = ("W", "S", "E", "N")  # rotation of the canonical W arm by k * 90 deg CCW


def _rot(k: int) -> np.ndarray:
    a = k * np.pi / 2
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def _tf(pts, k) -> np.ndarray:
    return np.asarray(pts, dtype=np.float64) @ _rot(k).T + ORIGIN


def _box(x0, y0, x1, y1) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]], dtype=np.float64)


def _offset_polygon(line: np.ndarray, half_w: float) -> np.ndarray:
    d = np.gradient(line, axis=0)
    n = np.stack([-d[:, 1], d[:, 0]], axis=1) / np.linalg.norm(d, axis=1, keepdims=True)
    left, right = line + half_w * n, line - half_w * n
    ring = np.concatenate([right, left[::-1]], axis=0)
    return np.concatenate([ring, ring[:1]], axis=0)


def token(*parts) -> str:
    """Deterministic 16-hex token."""
    return hashlib.sha1("/".join(map(str, parts)).encode()).hexdigest()[:16]


def lane_id(arm: int, inbound: bool) -> int:
    return 11000 + 2 * arm + (0 if inbound else 1)


def lane_group_id(arm: int, inbound: bool) -> int:
    return 13000 + 2 * arm + (0 if inbound else 1)


def connector_index(a: int, b: int) -> int:
    """Index 0..11 of the connector from arm a's inbound lane to arm b's outbound lane (b != a)."""
    return 3 * a + (b - a - 1) % 4


def connector_id(a: int, b: int) -> int:
    return 12000 + connector_index(a, b)


def lane_group_connector_id(a: int, b: int) -> int:
    return 14000 + connector_index(a, b)


def toy_map_layers() -> dict:
    """{table: [feature]} of the toy junction, ready for `writer.write_map`."""
    L = {k: [] for k in writer.LAYER_SCHEMAS if k not in ("pudo_zones", "speed_bumps")}
    j, a_len, w = JUNCTION, ARM_LEN, LANE_W
    bnd = 16000
    for k in range(4):
        for inbound in (True, False):
            y0, y1 = (-w, 0.0) if inbound else (0.0, w)
            poly = _tf(_box(-a_len, y0, -j, y1), k)
            yc = (y0 + y1) / 2
            base = np.stack([np.linspace(-a_len, -j, 19), np.full(19, yc)], axis=1)
            if not inbound:
                base = base[::-1]
            lid, gid = lane_id(k, inbound), lane_group_id(k, inbound)
            lb, rb = bnd, bnd + 1
            bnd += 2
            left_edge = np.array([[-a_len, y1], [-j, y1]]) if inbound else np.array([[-j, y0], [-a_len, y0]])
            right_edge = np.array([[-a_len, y0], [-j, y0]]) if inbound else np.array([[-j, y1], [-a_len, y1]])
            L["boundaries"] += [{"fid": lb, "geometry": _tf(left_edge, k), "boundary_type_fid": 0 if inbound else 2},
                                {"fid": rb, "geometry": _tf(right_edge, k), "boundary_type_fid": 2}]
            L["lanes_polygons"].append({
                "fid": lid, "geometry": poly, "lane_fid": lid, "lane_index": 0, "lane_group_fid": gid,
                "lane_type_fid": 0, "speed_limit_mps": 15.65 if k != 3 else 11.18,
                "left_boundary_fid": lb, "right_boundary_fid": rb,
            })
            L["lane_groups_polygons"].append({"fid": gid, "geometry": poly, "left_boundary_fid": lb,
                                              "right_boundary_fid": rb})
            L["baseline_paths"].append({"fid": 17000 + (lid - 11000), "geometry": _tf(base, k), "lane_fid": lid,
                                        "lane_connector_fid": None, "path_type_fid": 0})
        L["road_segments"].append({"fid": 19000 + k, "geometry": _tf(_box(-a_len, -w, -j, w), k)})
        # walkways on both sides of the arm, crosswalk across its mouth, stop line on the inbound lane
        L["walkways"] += [{"fid": 18600 + 2 * k, "geometry": _tf(_box(-a_len, -w - 3, -j, -w), k)},
                          {"fid": 18601 + 2 * k, "geometry": _tf(_box(-a_len, w, -j, w + 3), k)}]
        L["crosswalks"].append({"fid": 18100 + k, "geometry": _tf(_box(-j - 3, -w, -j, w), k)})
        L["stop_polygons"].append({"fid": 18000 + k, "geometry": _tf(_box(-j - 1, -w, -j, 0), k),
                                   "stop_polygon_type_fid": 2, "lane_fids": str(lane_id(k, True)),
                                   "intersection_fid": 15000})
    # connectors
    for a in range(4):
        p0 = _tf([[-j, -w / 2]], a)[0]
        d0 = _rot(a) @ np.array([1.0, 0.0])
        for b in range(4):
            if b == a:
                continue
            p1 = _tf([[-j, w / 2]], b)[0]
            d1 = _rot(b) @ np.array([-1.0, 0.0])
            m = np.array([d0, -d1]).T
            if abs(np.linalg.det(m)) < 1e-9:
                line = np.stack([np.linspace(p0[0], p1[0], 11), np.linspace(p0[1], p1[1], 11)], axis=1)
                turn = 0
            else:
                t = np.linalg.solve(m, p1 - p0)
                c = p0 + t[0] * d0
                s = np.linspace(0, 1, 11)[:, None]
                line = (1 - s) ** 2 * p0 + 2 * s * (1 - s) * c + s**2 * p1
                turn = 1 if d0[0] * d1[1] - d0[1] * d1[0] > 0 else 2
            cid, gcid = connector_id(a, b), lane_group_connector_id(a, b)
            L["lane_connectors"].append({
                "fid": cid, "geometry": line, "exit_lane_fid": lane_id(a, True), "entry_lane_fid": lane_id(b, False),
                "exit_lane_group_fid": lane_group_id(a, True), "entry_lane_group_fid": lane_group_id(b, False),
                "lane_group_connector_fid": gcid, "intersection_fid": 15000,
                "speed_limit_mps": None if (a, b) == (0, 1) else 8.94,
                "traffic_light_stop_line_fids": str(18000 + a), "turn_type_fid": turn,
            })
            poly = _offset_polygon(line, w / 2)
            L["gen_lane_connectors_scaled_width_polygons"].append({
                "fid": 12500 + connector_index(a, b), "geometry": poly, "lane_connector_fid": cid,
                "left_boundary_fid": None, "right_boundary_fid": None})
            L["lane_group_connectors"].append({
                "fid": gcid, "geometry": poly, "from_lane_group_fid": lane_group_id(a, True),
                "to_lane_group_fid": lane_group_id(b, False), "intersection_fid": 15000,
                "left_boundary_fid": None, "right_boundary_fid": None})
            L["baseline_paths"].append({"fid": 17100 + connector_index(a, b), "geometry": line, "lane_fid": None,
                                        "lane_connector_fid": cid, "path_type_fid": 0})
            L["traffic_lights"].append({"fid": 18200 + connector_index(a, b), "geometry": p0,
                                        "lane_connector_fid": cid})
    L["intersections"].append({"fid": 15000, "geometry": _tf(_box(-j, -j, j, j), 0), "intersection_type_fid": 1})
    L["carpark_areas"].append({"fid": 18800, "geometry": _tf(_box(-60, 10, -30, 30), 0)})
    # a generic drivable area with a hole (tests polygon holes)
    L["generic_drivable_areas"].append({"fid": 18900, "geometry": [_tf(_box(30, 10, 60, 40), 0),
                                                                   _tf(_box(40, 20, 50, 30), 0)[::-1]]})
    for k in range(4):
        L["dubins_nodes"].append({"fid": 18300 + k, "geometry": _tf([[-50.0, -2.0]], k)[0],
                                  "lane_fid": lane_id(k, True)})
    return L


_BASE: dict = {}


def _image(h, w, seed) -> np.ndarray:
    """uint8 [h, w, 3]: a horizontal / vertical gradient plus one solid rectangle placed by `seed`."""
    if (h, w) not in _BASE:
        img = np.empty((h, w, 3), dtype=np.uint8)
        img[..., 0] = (np.arange(w) * 255 // max(w - 1, 1)).astype(np.uint8)[None, :]
        img[..., 1] = (np.arange(h) * 255 // max(h - 1, 1)).astype(np.uint8)[:, None]
        img[..., 2] = 128
        _BASE[(h, w)] = img
    rng = np.random.default_rng(seed)
    img = _BASE[(h, w)].copy()
    y0, x0 = int(rng.integers(0, h // 2)), int(rng.integers(0, w // 2))
    img[y0 : y0 + h // 4, x0 : x0 + w // 4] = rng.integers(0, 256, 3).astype(np.uint8)
    return img


def toy_log_frames(log_name: str, num_frames: int, seed: int = 0, speed: float = 8.0, route: bool = True,
                   no_route_frames=(), start_x: float = -90.0) -> list:
    """Frame dicts (no sensor files) of the ego driving east along the W inbound lane (y = -2)."""
    rng = np.random.default_rng(seed)
    frames = []
    route_ids = [str(lane_group_id(0, True)), str(lane_group_connector_id(0, 2)), str(lane_group_id(2, False))]
    t0 = 1_625_000_000_000_000 + seed * 10_000_000_000
    track = [token(log_name, "track", i) for i in range(4)]
    names = ["vehicle", "vehicle", "pedestrian", "traffic_cone"]
    for i in range(num_frames):
        tok = token(log_name, i)
        x = start_x + speed * 0.5 * i
        yaw = 0.01 * np.sin(0.3 * i + seed)
        ego = (ORIGIN[0] + x, ORIGIN[1] - 2.0 + 0.05 * np.sin(0.2 * i), yaw)
        boxes = np.array([[12.0 - 0.2 * i, 0.3, 0.8, 4.8, 1.9, 1.6, 0.02],
                          [-9.0, 4.0, 0.8, 4.5, 1.8, 1.5, np.pi - 0.01],
                          [6.0, -7.0 + 0.1 * i, 0.9, 0.6, 0.6, 1.8, 1.2],
                          [3.0, -4.5, 0.3, 0.4, 0.4, 0.7, 0.0]]) + rng.normal(0, 0.01, (4, 7))
        anns = {"gt_boxes": boxes, "gt_names": np.array(names),
                "gt_velocity_3d": np.array([[7.6, 0.1, 0.0], [-8.0, 0.0, 0.0], [0.0, 0.2, 0.0], [0.0, 0.0, 0.0]]),
                "instance_tokens": [token(log_name, "inst", i, j) for j in range(4)], "track_tokens": track}
        cams = {c: writer.sensor_path(log_name, c, token(log_name, c, i)) for c in CAMERA_NAMES}
        frames.append(writer.make_frame(
            token=tok, timestamp=t0 + i * 500_000, log_name=log_name, ego_pose=ego,
            ego_dynamic_state=(speed + 0.01 * i, 0.0, 0.1, 0.01 * i),
            roadblock_ids=[] if (not route or i in no_route_frames) else route_ids,
            traffic_lights=[(connector_id(0, b), b == 1) for b in (1, 2, 3)],
            driving_command=1, cams=cams, lidar_path=writer.sensor_path(log_name, "MergedPointCloud", tok),
            anns=anns, log_token=token(log_name, "log"), scene_name=f"scene-{seed:04d}",
            scene_token=token(log_name, "scene"), vehicle_name="veh-35", angular_velocity=(0.0, 0.0, 0.001 * i),
        ))
    return writer.link_frames(frames)


FULL_SIZE_CAMERAS = ("CAM_F0", "CAM_L0", "CAM_R0")


def write_toy_dataset(root, split: str = "test", logs=None, full_size_log: int | None = 1, small_size=(96, 170),
                      num_points: int = 300, overwrite: bool = False) -> dict:
    """Write the toy map and logs under `root`; returns {"logs": {name: frames}, "images": {path: array},
    "points": {path: array}, "map_layers": layers, "map_path": path}.

    logs: list of (log_name, num_frames, kwargs for `toy_log_frames`); default: three logs
    (16 frames -> 3 scenes with frame_interval 1; 15 frames with no route at frame 3 -> 1 scene;
    9 frames -> too short, no scene).
    full_size_log: index of the log whose CAM_F0 / CAM_L0 / CAM_R0 images are 1920x1080 (the Transfuser
    cameras); every other image is `small_size` = (H, W).
    """
    root = Path(root)
    if logs is None:
        logs = [("2021.06.03.14.10.45_veh-35_00001_00100", 16, {"seed": 0}),
                ("2021.06.04.10.00.00_veh-36_00200_00300", 15, {"seed": 1, "no_route_frames": (3,)}),
                ("2021.06.05.09.00.00_veh-37_00300_00400", 9, {"seed": 2})]
    layers = toy_map_layers()
    paths = writer.write_maps(root / "maps", {"us-nv-las-vegas-strip": layers}, overwrite=overwrite)
    out = {"logs": {}, "images": {}, "points": {}, "map_layers": layers,
           "map_path": paths["us-nv-las-vegas-strip"]}
    sensor_root = root / "sensor_blobs" / split
    for li, (name, n, kw) in enumerate(logs):
        frames = toy_log_frames(name, n, **kw)
        rng = np.random.default_rng(100 + li)
        for i, f in enumerate(frames):
            for c in CAMERA_NAMES:
                p = sensor_root / f["cams"][c]["data_path"]
                h, w = (1080, 1920) if (li == full_size_log and c in FULL_SIZE_CAMERAS) else small_size
                img = _image(h, w, seed=li * 1000 + i * 10 + CAMERA_NAMES.index(c))
                writer.write_jpeg(p, img, quality=95, overwrite=overwrite)
                out["images"][str(p)] = img
            pts = np.concatenate([rng.uniform(-40, 40, (2, num_points)), rng.uniform(-1, 3, (1, num_points)),
                                  rng.uniform(0, 255, (1, num_points)), rng.integers(0, 64, (1, num_points)),
                                  rng.integers(0, 5, (1, num_points))]).astype(np.float32)
            p = sensor_root / f["lidar_path"]
            writer.write_pcd(p, pts, overwrite=overwrite)
            out["points"][str(p)] = pts
        writer.write_log(root, split, name, frames, overwrite=overwrite)
        out["logs"][name] = frames
    return out
