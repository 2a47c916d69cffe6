"""Writer for the NAVSIM / OpenScene on-disk format: the exact inverse of `resad_jax.data.navsim`.

Everything `SceneLoader` and `NuPlanMap` read can be produced here (the synthetic world and the tests
use it); reading back what was written gives the same values (JPEG is lossy: the reader returns
the decoded JPEG; write quality=100, subsampling 4:4:4 for a near-exact round trip).

API (all paths are created as needed; existing files are only replaced with overwrite=True):
    write_pcd(path, points)                         float [6, N] (or [N, 6]) -> binary PCD (nuPlan header)
    write_jpeg(path, image, quality=95)             uint8 [H, W, 3] RGB -> JPEG (PIL)
    make_frame(token=..., timestamp=..., ...)       a complete frame dict (every key of the format note)
    sensor_path(log_name, sensor, token, ext)       "<log>/<sensor>/<token>.<ext>" (relative to sensor_blobs/<split>)
    write_log(data_root, split, log_name, frames)   navsim_logs/<split>/<log_name>.pkl
    frame_to_dict(frame, sensor_root) / write_scene(data_root, split, scene)   Scene -> log pickle
    write_map(path, layers, crs="EPSG:32611")      GeoPackage (gpkg_* tables, meta, WKB with GPKG header)
    write_maps(maps_root, {location: layers}, versions=None)  maps/<loc>/<ver>/map.gpkg + nuplan-maps-v1.0.json
                                                    (+ stub maps for the other nuPlan locations, as nuPlan needs)
    write_scene_filter(path, tokens=..., log_names=..., **fields)   NAVSIM scene-filter yaml
"""

from __future__ import annotations

import json
import os
import pickle
import sqlite3
import struct
from pathlib import Path

import numpy as np

from resad_jax.data.crs import utm_to_lonlat, utm_zone
from resad_jax.data.gpkg import MAP_LOCATIONS
from resad_jax.data.navsim import ANNOTATION_KEYS, CAMERA_KEYS, REQUIRED_FRAME_KEYS, PCD_FIELDS
from resad_jax.data.scene import CAMERA_NAMES

# Every key of an OpenScene / NAVSIM frame dict (shared/fixtures/navsim_mini/README.md), `anns` optional.
ALL_FRAME_KEYS = (
    "token", "frame_idx", "timestamp", "log_name", "log_token", "scene_name", "scene_token", "vehicle_name",
    "map_location", "roadblock_ids", "traffic_lights", "driving_command", "can_bus", "lidar_path",
    "lidar2ego_translation", "lidar2ego_rotation", "ego2global_translation", "ego2global_rotation",
    "ego_dynamic_state", "ego2global", "lidar2ego", "lidar2global", "cams", "sample_prev", "sample_next",
)  # fmt: skip

# Real versions of the four nuPlan maps (NAVSIM_FORMAT.md sec. 9).
MAP_VERSIONS = {
    "us-nv-las-vegas-strip": "9.15.1915",
    "us-ma-boston": "9.12.1817",
    "sg-one-north": "9.17.1964",
    "us-pa-pittsburgh-hazelwood": "9.17.1937",
}
# UTM CRS of each location.
MAP_CRS = {
    "us-nv-las-vegas-strip": "EPSG:32611",
    "us-ma-boston": "EPSG:32619",
    "sg-one-north": "EPSG:32648",
    "us-pa-pittsburgh-hazelwood": "EPSG:32617",
}

# nuPlan GeoPackage tables: geometry type and attribute columns (name, SQL type), as in real maps.
LAYER_SCHEMAS = {
    "lanes_polygons": ("POLYGON", [("lane_fid", "INTEGER"), ("lane_index", "INTEGER"), ("lane_group_fid", "INTEGER"),
                                   ("lane_type_fid", "INTEGER"), ("speed_limit_mps", "REAL"),
                                   ("left_boundary_fid", "INTEGER"), ("right_boundary_fid", "INTEGER")]),
    "lane_groups_polygons": ("POLYGON", [("left_boundary_fid", "INTEGER"), ("right_boundary_fid", "INTEGER")]),
    "lane_connectors": ("LINESTRING", [("exit_lane_fid", "INTEGER"), ("entry_lane_fid", "INTEGER"),
                                       ("exit_lane_group_fid", "INTEGER"), ("entry_lane_group_fid", "INTEGER"),
                                       ("lane_group_connector_fid", "INTEGER"), ("intersection_fid", "INTEGER"),
                                       ("speed_limit_mps", "REAL"), ("traffic_light_stop_line_fids", "TEXT"),
                                       ("turn_type_fid", "INTEGER")]),
    "gen_lane_connectors_scaled_width_polygons": ("POLYGON", [("lane_connector_fid", "INTEGER"),
                                                              ("left_boundary_fid", "INTEGER"),
                                                              ("right_boundary_fid", "INTEGER")]),
    "lane_group_connectors": ("POLYGON", [("from_lane_group_fid", "INTEGER"), ("to_lane_group_fid", "INTEGER"),
                                          ("intersection_fid", "INTEGER"), ("left_boundary_fid", "INTEGER"),
                                          ("right_boundary_fid", "INTEGER")]),
    "baseline_paths": ("LINESTRING", [("lane_fid", "INTEGER"), ("lane_connector_fid", "INTEGER"),
                                      ("path_type_fid", "INTEGER")]),
    "boundaries": ("LINESTRING", [("boundary_type_fid", "INTEGER")]),
    "intersections": ("POLYGON", [("intersection_type_fid", "INTEGER")]),
    "stop_polygons": ("POLYGON", [("stop_polygon_type_fid", "INTEGER"), ("lane_fids", "TEXT"),
                                  ("intersection_fid", "INTEGER")]),
    "crosswalks": ("POLYGON", []),
    "walkways": ("POLYGON", []),
    "carpark_areas": ("POLYGON", []),
    "generic_drivable_areas": ("POLYGON", []),
    "road_segments": ("POLYGON", []),
    "pudo_zones": ("POLYGON", []),
    "speed_bumps": ("POLYGON", []),
    "traffic_lights": ("POINT", [("lane_connector_fid", "INTEGER")]),
    "dubins_nodes": ("POINT", [("lane_fid", "INTEGER")]),
}  # fmt: skip


def _prepare(path, overwrite: bool) -> Path:
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: exists (pass overwrite=True to replace it)")
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


# --------------------------------------------------------------------------------------------------
# Sensors
# --------------------------------------------------------------------------------------------------


def pcd_bytes(points) -> bytes:
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or 6 not in pts.shape:
        raise ValueError(f"points: shape {pts.shape} (expected [6, N] or [N, 6] with rows {' '.join(PCD_FIELDS)})")
    if pts.shape[0] != 6:
        pts = pts.T
    n = pts.shape[1]
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
        f"FIELDS {' '.join(PCD_FIELDS)}\nSIZE 4 4 4 4 4 4\nTYPE F F F F F F\nCOUNT 1 1 1 1 1 1\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n"
    )
    return header.encode("ascii") + np.ascontiguousarray(pts.T).astype("<f4").tobytes()


def write_pcd(path, points, overwrite: bool = False) -> Path:
    """float [6, N] (x, y, z, intensity, ring, lidar_info; ego frame) -> binary PCD, nuPlan's header."""
    path = _prepare(path, overwrite)
    path.write_bytes(pcd_bytes(points))
    return path


def write_jpeg(path, image, quality: int = 95, subsampling: int | None = None, overwrite: bool = False) -> Path:
    """uint8 [H, W, 3] RGB -> JPEG via PIL (`subsampling=0` = 4:4:4). NAVSIM cameras are 1920x1080."""
    from PIL import Image

    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image: {img.dtype} {img.shape} (expected uint8 [H, W, 3] RGB)")
    path = _prepare(path, overwrite)
    kw = {"quality": int(quality)}
    if subsampling is not None:
        kw["subsampling"] = subsampling
    Image.fromarray(img, "RGB").save(path, format="JPEG", **kw)
    return path


def sensor_path(log_name: str, sensor: str, token: str, ext: str | None = None) -> str:
    """Relative sensor path '<log>/<sensor>/<token>.<ext>' (ext: 'pcd' for MergedPointCloud, else 'jpg')."""
    ext = ext or ("pcd" if sensor == "MergedPointCloud" else "jpg")
    return f"{log_name}/{sensor}/{token}.{ext}"


# --------------------------------------------------------------------------------------------------
# Frames and logs
# --------------------------------------------------------------------------------------------------


def yaw_quaternion(yaw: float) -> np.ndarray:
    """(w, x, y, z) of a rotation by `yaw` about z."""
    return np.array([np.cos(yaw / 2.0), 0.0, 0.0, np.sin(yaw / 2.0)], dtype=np.float64)


def _quat_matrix(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


def _transform(q, t) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = _quat_matrix(q)
    m[:3, 3] = t
    return m


def make_frame(
    *,
    token: str,
    timestamp: int,
    log_name: str,
    ego_pose,
    ego_dynamic_state=(0.0, 0.0, 0.0, 0.0),
    roadblock_ids=(),
    traffic_lights=(),
    driving_command=(0, 1, 0, 0),
    cams: dict | None = None,
    lidar_path: str | None = None,
    anns: dict | None = None,
    frame_idx: int = 0,
    map_location: str = "us-nv-las-vegas-strip",
    log_token: str = "",
    scene_name: str = "",
    scene_token: str = "",
    vehicle_name: str = "",
    sample_prev: str | None = None,
    sample_next: str | None = None,
    z: float = 0.0,
    angular_velocity=(0.0, 0.0, 0.0),
    lidar2ego_translation=(1.55, 0.0, 1.87),
    lidar2ego_rotation=(1.0, 0.0, 0.0, 0.0),
) -> dict:
    """A complete OpenScene frame dict (every key of the format note, types as OpenScene stores them).

    ego_pose: global (x, y, heading) of the rear axle; ego_dynamic_state: (vx, vy, ax, ay), ego frame.
    driving_command: one-hot (left, forward, right, unknown) or an int index.
    cams: {camera name: relative jpg path, or a dict with `data_path` and optional calibration keys};
    missing cameras get data_path None. (The reader / NAVSIM need all 8 for training frames.)
    lidar_path: relative .pcd path. anns: {gt_boxes [N, 7], gt_names [N], gt_velocity_3d [N, 3],
    instance_tokens [N], track_tokens [N]} in the ego frame, or None (test data).
    """
    x, y, yaw = (float(v) for v in ego_pose)
    q = yaw_quaternion(yaw)
    t = np.array([x, y, float(z)], dtype=np.float64)
    vx, vy, ax, ay = (float(v) for v in ego_dynamic_state)
    dc = np.zeros(4, dtype=np.int64)
    if np.ndim(driving_command) == 0:
        dc[int(driving_command)] = 1
    else:
        dc[:] = np.asarray(driving_command, dtype=np.int64)
    l2e_t = np.asarray(lidar2ego_translation, dtype=np.float64)
    l2e_r = np.asarray(lidar2ego_rotation, dtype=np.float64)
    cam_dicts = {}
    for name in CAMERA_NAMES:
        c = (cams or {}).get(name)
        if c is None or isinstance(c, str):
            c = {"data_path": c}
        full = {
            "data_path": c.get("data_path"),
            "sensor2lidar_rotation": np.asarray(c.get("sensor2lidar_rotation", np.eye(3)), dtype=np.float64),
            "sensor2lidar_translation": np.asarray(c.get("sensor2lidar_translation", np.zeros(3)), dtype=np.float64),
            "cam_intrinsic": np.asarray(c.get("cam_intrinsic", np.eye(3)), dtype=np.float64),
            "distortion": np.asarray(c.get("distortion", np.zeros(5)), dtype=np.float64),
        }
        cam_dicts[name] = full
    for name in (cams or {}):
        if name not in CAMERA_NAMES:
            raise ValueError(f"cams: unknown camera {name!r} (expected {CAMERA_NAMES})")
    ego2global = _transform(q, t)
    lidar2ego = _transform(l2e_r, l2e_t)
    frame = {
        "token": str(token),
        "frame_idx": int(frame_idx),
        "timestamp": int(timestamp),
        "log_name": str(log_name),
        "log_token": str(log_token),
        "scene_name": str(scene_name),
        "scene_token": str(scene_token),
        "vehicle_name": str(vehicle_name),
        "map_location": str(map_location),
        "roadblock_ids": [str(r) for r in roadblock_ids],
        "traffic_lights": [(int(lc), bool(red)) for lc, red in traffic_lights],
        "driving_command": dc,
        "can_bus": np.array([x, y, float(z), *q, ax, ay, 0.0, vx, vy, 0.0, *map(float, angular_velocity), 0.0, 0.0]),
        "lidar_path": lidar_path,
        "lidar2ego_translation": l2e_t,
        "lidar2ego_rotation": l2e_r,
        "ego2global_translation": t,
        "ego2global_rotation": q,
        "ego_dynamic_state": [vx, vy, ax, ay],
        "ego2global": ego2global,
        "lidar2ego": lidar2ego,
        "lidar2global": ego2global @ lidar2ego,
        "cams": cam_dicts,
        "sample_prev": sample_prev,
        "sample_next": sample_next,
    }
    if anns is not None:
        missing = [k for k in ANNOTATION_KEYS if k not in anns]
        if missing:
            raise ValueError(f"anns lacks {missing} (expected {list(ANNOTATION_KEYS)})")
        n = len(anns["gt_names"])
        frame["anns"] = {
            "gt_boxes": np.asarray(anns["gt_boxes"], dtype=np.float64).reshape(n, 7),
            "gt_names": np.asarray(anns["gt_names"], dtype=str) if n else np.zeros((0,), dtype="<U1"),
            "gt_velocity_3d": np.asarray(anns["gt_velocity_3d"], dtype=np.float64).reshape(n, 3),
            "instance_tokens": [str(s) for s in anns["instance_tokens"]],
            "track_tokens": [str(s) for s in anns["track_tokens"]],
        }
    return frame


def link_frames(frames: list) -> list:
    """Set frame_idx, sample_prev and sample_next of a log's frames from their order (in place)."""
    for i, f in enumerate(frames):
        f["frame_idx"] = i
        f["sample_prev"] = frames[i - 1]["token"] if i > 0 else None
        f["sample_next"] = frames[i + 1]["token"] if i + 1 < len(frames) else None
    return frames


class _Numpy1Pickler(pickle._Pickler):
    """Pickler that names numpy globals by their numpy-1 module (`numpy.core...` instead of numpy 2's
    `numpy._core...`), so logs written here load with NAVSIM's numpy 1.26 as well as with numpy 2
    (numpy 1.x cannot import `numpy._core`, numpy/numpy#28340; numpy 2 maps `numpy.core` to `numpy._core`,
    as it does for the official OpenScene pickles)."""

    def save_global(self, obj, name=None):
        mod = getattr(obj, "__module__", None) or ""
        if mod == "numpy._core" or mod.startswith("numpy._core."):
            self.save("numpy.core" + mod[len("numpy._core"):])
            self.save(name or obj.__qualname__)
            self.write(pickle.STACK_GLOBAL)
            self.memoize(obj)
            return
        super().save_global(obj, name)


def log_pickle_bytes(frames: list) -> bytes:
    """Pickle (protocol 4) of a list of frame dicts, numpy-1 compatible module names."""
    import io

    buf = io.BytesIO()
    _Numpy1Pickler(buf, protocol=4).dump(list(frames))
    return buf.getvalue()


def write_log(data_root, split: str, log_name: str, frames: list, overwrite: bool = False, strict: bool = True) -> Path:
    """Pickle `frames` (list of frame dicts, time order, 2 Hz) to navsim_logs/<split>/<log_name>.pkl.

    strict: require every key of the format note (ALL_FRAME_KEYS); otherwise only the keys NAVSIM reads.
    The pickle names numpy globals `numpy.core.*` (readable by numpy 1.26 and 2.x, like OpenScene's logs).
    """
    keys = ALL_FRAME_KEYS if strict else REQUIRED_FRAME_KEYS
    for i, f in enumerate(frames):
        missing = [k for k in keys if k not in f]
        if missing:
            raise ValueError(f"log {log_name} frame {i}: missing keys {missing}")
        if f["log_name"] != log_name:
            raise ValueError(f"log {log_name} frame {i}: log_name is {f['log_name']!r}")
        for name, c in f["cams"].items():
            m = [k for k in CAMERA_KEYS if k not in c]
            if m:
                raise ValueError(f"log {log_name} frame {i}: cams[{name!r}] lacks {m}")
    ts = [int(f["timestamp"]) for f in frames]
    if any(b <= a for a, b in zip(ts, ts[1:])):
        raise ValueError(f"log {log_name}: timestamps are not strictly increasing")
    path = _prepare(Path(data_root) / "navsim_logs" / split / f"{log_name}.pkl", overwrite)
    tmp = path.with_suffix(".pkl.tmp")
    tmp.write_bytes(log_pickle_bytes(frames))
    os.replace(tmp, path)
    return path


def frame_to_dict(frame, sensor_root) -> dict:
    """A `Frame` back to its frame dict: `frame.info` updated from the typed fields.

    sensor_root: the sensor_blobs/<split> folder the frame's absolute sensor paths are relative to.
    The ego pose is written with a yaw-only quaternion (z of the translation kept).
    """
    sensor_root = Path(sensor_root)
    d = dict(frame.info) if frame.info else {}
    rel = lambda p: None if p is None else str(Path(p).relative_to(sensor_root))  # noqa: E731
    z = float(np.asarray(d.get("ego2global_translation", [0, 0, 0]))[2])
    base = make_frame(
        token=frame.token,
        timestamp=frame.timestamp,
        log_name=d.get("log_name", ""),
        ego_pose=frame.ego_pose,
        ego_dynamic_state=frame.ego_dynamic_state,
        roadblock_ids=frame.roadblock_ids,
        traffic_lights=frame.traffic_lights,
        driving_command=frame.driving_command,
        cams={
            n: {"data_path": rel(c.path), "sensor2lidar_rotation": c.sensor2lidar_rotation,
                "sensor2lidar_translation": c.sensor2lidar_translation, "cam_intrinsic": c.intrinsics,
                "distortion": c.distortion}
            for n, c in frame.cameras.items()
        },
        lidar_path=rel(frame.lidar_path),
        anns=None if frame.annotations is None else {
            "gt_boxes": frame.annotations.boxes, "gt_names": frame.annotations.names,
            "gt_velocity_3d": frame.annotations.velocity_3d, "instance_tokens": frame.annotations.instance_tokens,
            "track_tokens": frame.annotations.track_tokens,
        },
        z=z,
        **{k: d[k] for k in ("frame_idx", "map_location", "log_token", "scene_name", "scene_token", "vehicle_name",
                             "sample_prev", "sample_next", "lidar2ego_translation", "lidar2ego_rotation") if k in d},
    )  # fmt: skip
    keep_pose = d and np.allclose(np.asarray(d.get("ego2global_translation"))[:2], frame.ego_pose[:2], rtol=0, atol=0)
    if keep_pose:  # unchanged pose: keep the original quaternion / matrices / can_bus bit for bit
        base.update({k: d[k] for k in ("ego2global_rotation", "ego2global", "lidar2global", "can_bus") if k in d})
    for k, v in d.items():
        base.setdefault(k, v)
    return base


def write_scene(data_root, split: str, scene, sensor_root=None, overwrite: bool = False) -> Path:
    """Write a `Scene`'s frames as one log (named scene.metadata.log_name) under data_root/split."""
    sensor_root = sensor_root or Path(data_root) / "sensor_blobs" / split
    frames = [frame_to_dict(f, sensor_root) for f in scene.frames]
    return write_log(data_root, split, scene.metadata.log_name, frames, overwrite=overwrite)


# --------------------------------------------------------------------------------------------------
# GeoPackage
# --------------------------------------------------------------------------------------------------


def _utm_wkt(code: int) -> str:
    zone, north = code % 100, code // 100 == 326
    return (
        f'PROJCS["WGS 84 / UTM zone {zone}{"N" if north else "S"}",GEOGCS["WGS 84",DATUM["WGS_1984",'
        'SPHEROID["WGS 84",6378137,298.257223563,AUTHORITY["EPSG","7030"]],AUTHORITY["EPSG","6326"]],'
        'PRIMEM["Greenwich",0,AUTHORITY["EPSG","8901"]],UNIT["degree",0.0174532925199433,AUTHORITY["EPSG","9122"]],'
        'AUTHORITY["EPSG","4326"]],PROJECTION["Transverse_Mercator"],PARAMETER["latitude_of_origin",0],'
        f'PARAMETER["central_meridian",{zone * 6 - 183}],PARAMETER["scale_factor",0.9996],'
        f'PARAMETER["false_easting",500000],PARAMETER["false_northing",{0 if north else 10000000}],'
        'UNIT["metre",1,AUTHORITY["EPSG","9001"]],AXIS["Easting",EAST],AXIS["Northing",NORTH],'
        f'AUTHORITY["EPSG","{code}"]]'
    )


def _ring(r) -> np.ndarray:
    r = np.asarray(r, dtype=np.float64).reshape(-1, 2)
    if len(r) < 3:
        raise ValueError(f"polygon ring with {len(r)} vertices (expected >= 3)")
    if not np.array_equal(r[0], r[-1]):
        r = np.concatenate([r, r[:1]], axis=0)
    return r


def _wkb(gtype: str, geom) -> tuple[bytes, np.ndarray | None]:
    """(little-endian WKB, [V, 2] all points) of a geometry given as numpy arrays."""
    if gtype == "POINT":
        p = np.asarray(geom, dtype=np.float64).reshape(2)
        return struct.pack("<BI2d", 1, 1, *p), p[None]
    if gtype == "LINESTRING":
        p = np.asarray(geom, dtype=np.float64).reshape(-1, 2)
        if len(p) < 2:
            raise ValueError(f"linestring with {len(p)} vertices (expected >= 2)")
        return struct.pack("<BII", 1, 2, len(p)) + p.astype("<f8").tobytes(), p
    if gtype == "POLYGON":
        rings = [geom] if np.ndim(geom) == 2 and not isinstance(geom, list) else list(geom)
        if rings and np.ndim(rings[0]) == 1:  # a flat list of vertices
            rings = [np.asarray(rings)]
        rings = [_ring(r) for r in rings]
        out = struct.pack("<BII", 1, 3, len(rings))
        for r in rings:
            out += struct.pack("<I", len(r)) + r.astype("<f8").tobytes()
        return out, np.concatenate(rings)
    raise ValueError(f"unsupported geometry type {gtype}")


def gpkg_geometry(gtype: str, geom, srs_id: int) -> tuple[bytes, np.ndarray]:
    """GeoPackage binary: 'GP', version 0, flags (little endian, xy envelope except for points), srs, WKB."""
    wkb, pts = _wkb(gtype, geom)
    if gtype == "POINT":
        return b"GP\x00\x01" + struct.pack("<i", srs_id) + wkb, pts
    mn, mx = pts.min(axis=0), pts.max(axis=0)
    env = struct.pack("<4d", mn[0], mx[0], mn[1], mx[1])
    return b"GP\x00\x03" + struct.pack("<i", srs_id) + env + wkb, pts


def write_map(path, layers: dict, crs: str = "EPSG:32611", meta: dict | None = None, overwrite: bool = False,
              storage_crs: str | None = None) -> Path:
    """Write a nuPlan-style GeoPackage.

    layers: {table name: [feature dict]}; a feature is {"geometry": ..., "fid": int (optional; ids
    must be unique over the map, as in nuPlan), <column>: value ...}. Geometry: POLYGON -> [V, 2]
    exterior (closed automatically) or a list of rings (exterior first); LINESTRING -> [V, 2];
    POINT -> [2]. Known nuPlan tables (LAYER_SCHEMAS) get all their columns (missing values NULL);
    other tables get the columns found in their features and the geometry type in
    feature["geometry_type"] (default POLYGON). `meta` adds key/value rows to the `meta` table
    (projectedCoordSystem = crs is always written). Coordinates are given in `crs`; with
    storage_crs="EPSG:4326" they are stored as (lon, lat) (the reader projects them back to `crs`).
    """
    if not crs.upper().startswith("EPSG:"):
        raise ValueError(f"crs {crs!r} (expected 'EPSG:<code>')")
    code = int(crs.split(":")[1])
    store = code
    if storage_crs not in (None, crs):
        if storage_crs.upper() != "EPSG:4326":
            raise ValueError(f"storage_crs {storage_crs!r} (expected None or 'EPSG:4326')")
        utm_zone(code)  # raises unless crs is a UTM zone
        store = 4326
    path = _prepare(path, overwrite)
    if path.exists():
        path.unlink()
    tmp = path.with_suffix(".gpkg.tmp")
    if tmp.exists():
        tmp.unlink()
    con = sqlite3.connect(tmp)
    try:
        c = con.cursor()
        c.execute("PRAGMA application_id = 1196444487")
        c.execute("PRAGMA user_version = 10200")
        c.execute("CREATE TABLE gpkg_spatial_ref_sys (srs_name TEXT NOT NULL, srs_id INTEGER NOT NULL PRIMARY KEY, "
                  "organization TEXT NOT NULL, organization_coordsys_id INTEGER NOT NULL, definition TEXT NOT NULL, "
                  "description TEXT)")
        c.execute("CREATE TABLE gpkg_contents (table_name TEXT NOT NULL PRIMARY KEY, data_type TEXT NOT NULL, "
                  "identifier TEXT UNIQUE, description TEXT DEFAULT '', last_change DATETIME NOT NULL DEFAULT "
                  "(strftime('%Y-%m-%dT%H:%M:%fZ','now')), min_x DOUBLE, min_y DOUBLE, max_x DOUBLE, max_y DOUBLE, "
                  "srs_id INTEGER, CONSTRAINT fk_gc_r_srs_id FOREIGN KEY (srs_id) REFERENCES gpkg_spatial_ref_sys(srs_id))")
        c.execute("CREATE TABLE gpkg_geometry_columns (table_name TEXT NOT NULL, column_name TEXT NOT NULL, "
                  "geometry_type_name TEXT NOT NULL, srs_id INTEGER NOT NULL, z TINYINT NOT NULL, m TINYINT NOT NULL, "
                  "CONSTRAINT pk_geom_cols PRIMARY KEY (table_name, column_name), "
                  "CONSTRAINT uk_gc_table_name UNIQUE (table_name))")
        c.execute("CREATE TABLE gpkg_ogr_contents (table_name TEXT NOT NULL PRIMARY KEY, feature_count INTEGER DEFAULT NULL)")
        srs = [
            ("Undefined Cartesian SRS", -1, "NONE", -1, "undefined", "undefined Cartesian coordinate reference system"),
            ("Undefined geographic SRS", 0, "NONE", 0, "undefined", "undefined geographic coordinate reference system"),
            ("WGS 84 geodetic", 4326, "EPSG", 4326, 'GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,'
             '298.257223563,AUTHORITY["EPSG","7030"]],AUTHORITY["EPSG","6326"]],PRIMEM["Greenwich",0,'
             'AUTHORITY["EPSG","8901"]],UNIT["degree",0.0174532925199433,AUTHORITY["EPSG","9122"]],'
             'AXIS["Latitude",NORTH],AXIS["Longitude",EAST],AUTHORITY["EPSG","4326"]]', "WGS 84"),
        ]
        if code != 4326:
            wkt = _utm_wkt(code) if code // 100 in (326, 327) else "undefined"
            srs.append((crs, code, "EPSG", code, wkt, None))
        c.executemany("INSERT INTO gpkg_spatial_ref_sys VALUES (?,?,?,?,?,?)", srs)
        stamp = "2021-06-01T00:00:00.000Z"
        # meta (attribute table)
        c.execute('CREATE TABLE "meta" ("fid" INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, "key" TEXT, "value" TEXT)')
        rows = {"projectedCoordSystem": crs, **(meta or {})}
        c.executemany('INSERT INTO "meta" ("key", "value") VALUES (?, ?)', [(k, str(v)) for k, v in rows.items()])
        c.execute("INSERT INTO gpkg_contents VALUES ('meta','attributes','meta','',?,NULL,NULL,NULL,NULL,0)", (stamp,))
        c.execute("INSERT INTO gpkg_ogr_contents VALUES ('meta', ?)", (len(rows),))
        for table, feats in layers.items():
            if table == "meta":
                raise ValueError("layers: 'meta' is written from the `meta` argument")
            feats = list(feats)
            if table in LAYER_SCHEMAS:
                gtype, cols = LAYER_SCHEMAS[table]
                known = {n for n, _ in cols}
                extra = sorted({k for f in feats for k in f} - known - {"geometry", "fid", "geometry_type"})
                if extra:
                    raise ValueError(f"layer {table!r}: unknown columns {extra} (nuPlan columns: {sorted(known)})")
            else:
                gtype = (feats[0].get("geometry_type", "POLYGON") if feats else "POLYGON").upper()
                names = sorted({k for f in feats for k in f} - {"geometry", "fid", "geometry_type"})
                cols = [(n, _sql_type([f.get(n) for f in feats])) for n in names]
            coldef = "".join(f', "{n}" {t}' for n, t in cols)
            c.execute(f'CREATE TABLE "{table}" ("fid" INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, "geom" {gtype}{coldef})')
            allpts = []
            for f in feats:
                if "geometry" not in f:
                    raise ValueError(f"layer {table!r}: feature {f.get('fid')} has no 'geometry'")
                geom = f["geometry"]
                if store != code:
                    geom = _project_geometry(gtype, geom, lambda xy: utm_to_lonlat(xy, code))
                blob, pts = gpkg_geometry(gtype, geom, store)
                allpts.append(pts)
                names = ["fid", "geom"] + [n for n, _ in cols]
                vals = [None if f.get("fid") is None else int(f["fid"]), blob] + [_sql_value(f.get(n)) for n, _ in cols]
                c.execute(f'INSERT INTO "{table}" ({", ".join(chr(34) + n + chr(34) for n in names)}) '
                          f'VALUES ({", ".join("?" * len(names))})', vals)
            if allpts:
                p = np.concatenate(allpts)
                bbox = (*p.min(axis=0), *p.max(axis=0))
            else:
                bbox = (None, None, None, None)
            c.execute("INSERT INTO gpkg_contents VALUES (?, 'features', ?, '', ?, ?, ?, ?, ?, ?)",
                      (table, table, stamp, bbox[0], bbox[1], bbox[2], bbox[3], store))
            c.execute("INSERT INTO gpkg_geometry_columns VALUES (?, 'geom', ?, ?, 0, 0)", (table, gtype, store))
            c.execute("INSERT INTO gpkg_ogr_contents VALUES (?, ?)", (table, len(feats)))
        con.commit()
    finally:
        con.close()
    os.replace(tmp, path)
    return path


def _project_geometry(gtype: str, geom, fn):
    if gtype == "POINT":
        return fn(np.asarray(geom, dtype=np.float64).reshape(1, 2))[0]
    if gtype == "LINESTRING":
        return fn(np.asarray(geom, dtype=np.float64).reshape(-1, 2))
    rings = [geom] if np.ndim(geom) == 2 and not isinstance(geom, list) else list(geom)
    if rings and np.ndim(rings[0]) == 1:
        rings = [np.asarray(rings)]
    return [fn(np.asarray(r, dtype=np.float64).reshape(-1, 2)) for r in rings]


def _sql_type(values) -> str:
    vals = [v for v in values if v is not None]
    if vals and all(isinstance(v, (bool, int, np.integer)) for v in vals):
        return "INTEGER"
    if vals and all(isinstance(v, (int, float, np.integer, np.floating)) for v in vals):
        return "REAL"
    return "TEXT"


def _sql_value(v):
    if v is None:
        return None
    if isinstance(v, (np.integer, bool)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return None if np.isnan(v) else float(v)
    if isinstance(v, (list, tuple)):  # e.g. traffic_light_stop_line_fids / lane_fids
        return ",".join(str(x) for x in v)
    return v


def write_maps(maps_root, maps: dict, versions: dict | None = None, map_version: str = "nuplan-maps-v1.0",
               overwrite: bool = False) -> dict:
    """Write maps/<location>/<version>/map.gpkg for each {location: layers}, stub maps (meta + empty
    lane_connectors, which nuPlan's GPKGMapsDB opens on start-up) for the other nuPlan locations that have
    no map yet, and maps/<map_version>.json listing all of them (entries of an existing json are kept
    unless a written map replaces them). Returns {location: path} of the files written."""
    maps_root = Path(maps_root)
    meta_path = maps_root / f"{map_version}.json"
    listing = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
    versions = {**MAP_VERSIONS, **{k: v["version"] for k, v in listing.items()}, **(versions or {})}
    out = {}
    for loc in sorted(set(MAP_LOCATIONS) | set(maps)):
        p = maps_root / loc / versions.get(loc, "1.0") / "map.gpkg"
        if loc not in maps and p.exists():
            continue  # an existing map of another location is left alone
        layers = maps.get(loc, {"lane_connectors": []})
        out[loc] = write_map(p, layers, crs=MAP_CRS.get(loc, "EPSG:32611"), meta={"location": loc},
                             overwrite=overwrite)
    for loc in set(out) | set(MAP_LOCATIONS):
        listing[loc] = {"layers": listing.get(loc, {}).get("layers", {}), "version": versions.get(loc, "1.0")}
    maps_root.mkdir(parents=True, exist_ok=True)
    meta_path.write_text(json.dumps(listing, indent=2, sort_keys=True))
    return out


def write_scene_filter(path, tokens=None, log_names=None, num_history_frames: int = 4, num_future_frames: int = 10,
                       frame_interval: int | None = 1, has_route: bool = True, max_scenes: int | None = None,
                       overwrite: bool = False) -> Path:
    """NAVSIM scene-filter yaml (config/common/train_test_split/scene_filter/*.yaml style)."""
    def lst(name, v):
        if v is None:
            return f"{name}: null\n"
        return f"{name}:\n" + "".join(f"  - '{x}'\n" for x in v)

    text = (
        "_target_: navsim.common.dataclasses.SceneFilter\n_convert_: 'all'\n"
        f"num_history_frames: {int(num_history_frames)}\nnum_future_frames: {int(num_future_frames)}\n"
        f"frame_interval: {'null' if frame_interval is None else int(frame_interval)}\n"
        f"has_route: {'true' if has_route else 'false'}\nmax_scenes: {'null' if max_scenes is None else int(max_scenes)}\n"
        + lst("log_names", log_names) + lst("tokens", tokens)
    )
    path = _prepare(path, overwrite)
    path.write_text(text)
    return path
