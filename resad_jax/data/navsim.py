"""Reader for the NAVSIM / OpenScene on-disk format (numpy + PIL + sqlite3; no navsim / nuplan imports).

Layout (see shared/design/NAVSIM_FORMAT.md):
    <data_root>/navsim_logs/<split>/<log_name>.pkl            list of 2 Hz frame dicts
    <data_root>/sensor_blobs/<split>/<log>/CAM_*/<id>.jpg      cameras (JPEG)
    <data_root>/sensor_blobs/<split>/<log>/MergedPointCloud/<id>.pcd   LiDAR (binary PCD)
    <data_root>/maps/nuplan-maps-v1.0.json, maps/<location>/<version>/map.gpkg

`SceneLoader(data_root, split, scene_filter)` reproduces NAVSIM's `SceneLoader` / `filter_scenes`
(NAVSIM-v1 navsim/common/dataloader.py): windows of num_history + num_future frames with stride
frame_interval (None -> non-overlapping), dropping short windows, windows whose current frame
(index num_history - 1) has no roadblock_ids (has_route), and tokens outside `tokens`; the scene
token is the current frame's token. Deviations: log files are visited in sorted name order (NAVSIM
uses directory order, which only matters with max_scenes), and log pickles are re-read on demand
(a process-wide LRU, `read_log_cached`) instead of keeping every window in memory.

Sensors are lazy: `Frame.load_camera(name)` / `Frame.load_lidar()` read files only when called.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import threading
from pathlib import Path

import numpy as np

from resad_jax.data.gpkg import (  # noqa: F401  (re-exported)
    DataFormatError,
    MapLayerError,
    NuPlanMap,
    get_map,
    resolve_map_path,
)
from resad_jax.data.format import (  # noqa: F401  (re-exported: the schema and codecs)
    ANNOTATION_KEYS,
    CAMERA_KEYS,
    PCD_FIELDS,
    REQUIRED_FRAME_KEYS,
    check_frame_keys,
    parse_pcd,
    read_jpeg,
    read_log,
    read_pcd,
)
from resad_jax.data.scene import (
    CAMERA_NAMES,
    Annotations,
    Camera,
    Frame,
    Scene,
    SceneMetadata,
    quaternion_yaw,
)

# --------------------------------------------------------------------------------------------------
# Frame dict -> Frame
# --------------------------------------------------------------------------------------------------


def frame_from_dict(d: dict, sensor_root, where: str = "") -> Frame:
    """One log frame dict -> `Frame` (paths resolved under `sensor_root` = sensor_blobs/<split>)."""
    check_frame_keys(d, where or f"frame {d.get('token')}")
    sensor_root = Path(sensor_root)
    t = np.asarray(d["ego2global_translation"], dtype=np.float64)
    pose = np.array([t[0], t[1], quaternion_yaw(d["ego2global_rotation"])], dtype=np.float64)
    anns = d.get("anns")
    annotations = None
    if anns is not None:
        annotations = Annotations(
            boxes=np.asarray(anns["gt_boxes"], dtype=np.float64).reshape(-1, 7),
            names=np.asarray(anns["gt_names"]),
            velocity_3d=np.asarray(anns["gt_velocity_3d"], dtype=np.float64).reshape(-1, 3),
            instance_tokens=list(anns["instance_tokens"]),
            track_tokens=list(anns["track_tokens"]),
        )
    cams = {}
    for name, c in d["cams"].items():
        dp = c.get("data_path")
        cams[name] = Camera(
            name=name,
            path=(sensor_root / dp) if dp else None,
            sensor2lidar_rotation=np.asarray(c.get("sensor2lidar_rotation", np.eye(3)), dtype=np.float64),
            sensor2lidar_translation=np.asarray(c.get("sensor2lidar_translation", np.zeros(3)), dtype=np.float64),
            intrinsics=np.asarray(c.get("cam_intrinsic", np.eye(3)), dtype=np.float64),
            distortion=np.asarray(c.get("distortion", np.zeros(5)), dtype=np.float64),
        )
    lp = d.get("lidar_path")
    return Frame(
        token=str(d["token"]),
        timestamp=int(d["timestamp"]),
        ego_pose=pose,
        ego_dynamic_state=np.asarray(d["ego_dynamic_state"], dtype=np.float64),
        driving_command=np.asarray(d["driving_command"], dtype=np.int64),
        traffic_lights=[(int(lc), bool(red)) for lc, red in d["traffic_lights"]],
        roadblock_ids=[str(r) for r in d["roadblock_ids"]],
        annotations=annotations,
        cameras=cams,
        lidar_path=(sensor_root / lp) if lp else None,
        info=d,
    )


# --------------------------------------------------------------------------------------------------
# Scene filter
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class SceneFilter:
    """NAVSIM `SceneFilter` (v1 fields). frame_interval None -> num_frames (non-overlapping windows)."""

    num_history_frames: int = 4
    num_future_frames: int = 10
    frame_interval: int | None = None
    has_route: bool = True
    max_scenes: int | None = None
    log_names: list | None = None
    tokens: list | None = None

    @property
    def num_frames(self) -> int:
        return self.num_history_frames + self.num_future_frames

    @property
    def interval(self) -> int:
        return self.num_frames if self.frame_interval is None else int(self.frame_interval)

    def __post_init__(self):
        if self.num_history_frames < 1:
            raise ValueError(f"SceneFilter.num_history_frames={self.num_history_frames} (expected >= 1)")
        if self.frame_interval is not None and int(self.frame_interval) < 1:
            raise ValueError(f"SceneFilter.frame_interval={self.frame_interval} (expected >= 1 or None)")

    @classmethod
    def from_file(cls, path, **overrides) -> "SceneFilter":
        """Read a scene-filter file: NAVSIM's Hydra yaml (keys + `tokens:` / `log_names:` lists), JSON
        (an object with these keys, or a list of tokens), or plain text (one token per line)."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: scene-filter file not found")
        text = path.read_text()
        fields = parse_scene_filter_text(text, str(path))
        fields.update(overrides)
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in fields.items() if k in known})


def _yaml_scalar(v: str):
    v = v.strip()
    if v.startswith(("'", '"')) and v.endswith(v[0]) and len(v) >= 2:
        return v[1:-1]
    low = v.lower()
    if low in ("null", "none", "~", ""):
        return None
    if low == "true":
        return True
    if low == "false":
        return False
    try:
        return int(v)
    except ValueError:
        pass
    try:
        return float(v)
    except ValueError:
        return v


def parse_scene_filter_text(text: str, name: str = "<scene filter>") -> dict:
    """The subset of YAML NAVSIM's scene_filter files use; also JSON and one-token-per-line text."""
    s = text.strip()
    if s.startswith("{") or s.startswith("["):
        try:
            obj = json.loads(s)
        except ValueError as e:
            raise DataFormatError(f"{name}: invalid JSON scene filter: {e}") from e
        return {"tokens": [str(t) for t in obj]} if isinstance(obj, list) else dict(obj)
    lines = [ln.split("#", 1)[0].rstrip() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln.strip()]
    if lines and all(":" not in ln and not ln.strip().startswith("-") for ln in lines):
        return {"tokens": [ln.strip() for ln in lines]}
    out: dict = {}
    key = None
    for ln in lines:
        st = ln.strip()
        if st.startswith("- ") or st == "-":
            if key is None:
                raise DataFormatError(f"{name}: list item {st!r} outside a key (expected 'tokens:' or 'log_names:')")
            if out.get(key) is None:
                out[key] = []
            out[key].append(str(_yaml_scalar(st[1:])))
            continue
        if ":" not in st:
            raise DataFormatError(f"{name}: cannot parse line {st!r} (expected 'key: value' or '- item')")
        k, v = st.split(":", 1)
        key = k.strip()
        v = v.strip()
        if v.startswith("[") and v.endswith("]"):
            out[key] = [str(_yaml_scalar(x)) for x in v[1:-1].split(",") if x.strip()]
        else:
            out[key] = _yaml_scalar(v)
    return out


# --------------------------------------------------------------------------------------------------
# Scene loader
LOG_CACHE_BYTES = 256 << 20  # process-wide LRU of parsed log pickles, bounded by their file size


_LOG_CACHE: collections.OrderedDict = collections.OrderedDict()  # (path, size, mtime_ns) -> frames
_LOG_CACHE_LOCK = threading.Lock()
LOG_READS = collections.Counter()  # path -> times read from disk in this process (tests, benchmarks)


def read_log_cached(path, min_entries: int = 4) -> list:
    """`read_log` through a small process-wide LRU (at most LOG_CACHE_BYTES of pickle files, at least
    `min_entries` logs), keyed by the file's (path, size, mtime): every loader and thread of a
    process shares it, so a log is read once per process while its scenes are being visited, and a
    rewritten log is read again. The frames are shared: do not modify them."""
    path = Path(path)
    try:
        st = path.stat()
        key = (str(path), st.st_size, st.st_mtime_ns)
    except OSError:
        return read_log(path)  # raises naming the file
    with _LOG_CACHE_LOCK:
        if key in _LOG_CACHE:
            _LOG_CACHE.move_to_end(key)
            return _LOG_CACHE[key]
    frames = read_log(path)
    with _LOG_CACHE_LOCK:
        LOG_READS[str(path)] += 1
        _LOG_CACHE[key] = frames
        while len(_LOG_CACHE) > max(1, min_entries) and sum(k[1] for k in _LOG_CACHE) > LOG_CACHE_BYTES:
            _LOG_CACHE.popitem(last=False)
    return frames


# --------------------------------------------------------------------------------------------------


class SceneLoader:
    """NAVSIM scenes of one split.

    data_root: folder with navsim_logs/, sensor_blobs/, maps/. split: e.g. "test", "trainval", "mini".
    scene_filter: `SceneFilter`, or a path to a scene-filter file (yaml / json / token list).
    sensor_root / maps_root override <data_root>/sensor_blobs/<split> and <data_root>/maps.
    load_map: attach the location's `NuPlanMap` (process-wide cache, lazy layers) to each Scene.
    index_cache: optional JSON file caching each log's windows (keyed by log size + mtime and the
    window parameters), so large splits are not re-read on every start; rewritten when stale.

    `.tokens` (list, log-name order then window order), `.load(token) -> Scene`, `len()`, `[i]`.
    Pickle-able: workers get the index and re-read logs / maps themselves.
    """

    def __init__(
        self,
        data_root,
        split: str,
        scene_filter: SceneFilter | str | Path | None = None,
        *,
        sensor_root=None,
        maps_root=None,
        map_version: str = "nuplan-maps-v1.0",
        load_map: bool = True,
        log_cache_size: int = 4,
        index_cache=None,
    ):
        self.data_root = Path(data_root)
        self.split = split
        if scene_filter is None:
            scene_filter = SceneFilter()
        elif isinstance(scene_filter, (str, Path)):
            scene_filter = SceneFilter.from_file(scene_filter)
        self.scene_filter = scene_filter
        self.logs_dir = self.data_root / "navsim_logs" / split
        self.sensor_root = Path(sensor_root) if sensor_root is not None else self.data_root / "sensor_blobs" / split
        self.maps_root = Path(maps_root) if maps_root is not None else self.data_root / "maps"
        self.map_version = map_version
        self.load_map = load_map
        self.log_cache_size = log_cache_size
        self.index_cache = Path(index_cache) if index_cache is not None else None
        if not self.logs_dir.is_dir():
            raise FileNotFoundError(f"{self.logs_dir}: log folder not found (expected navsim_logs/{split}/*.pkl)")
        self.log_paths = sorted(self.logs_dir.glob("*.pkl"))
        if scene_filter.log_names is not None:
            wanted = set(scene_filter.log_names)
            self.log_paths = [p for p in self.log_paths if p.stem in wanted]
        self._index: dict = {}  # token -> (log path, start index)
        self._build_index()
        self.tokens = list(self._index)

    @classmethod
    def from_config(cls, data_config, which: str = "train", **kwargs) -> "SceneLoader":
        """From `Config.data` (resad_jax.config.DataConfig): which = "train" | "val" | "test" picks
        `<which>_split` and (train / test) `<which>_scene_filter` (a file; "" = all scenes)."""
        split = getattr(data_config, f"{which}_split")
        filt_file = getattr(data_config, f"{which}_scene_filter", "") or ""
        fields = dict(num_history_frames=data_config.num_history_frames,
                      num_future_frames=data_config.num_future_frames,
                      frame_interval=data_config.frame_interval, has_route=data_config.has_route)
        sf = SceneFilter.from_file(filt_file, **fields) if filt_file else SceneFilter(**fields)
        return cls(data_config.data_root, split, sf, **kwargs)

    def _log_windows(self, path: Path) -> list:
        """[(token, start, has_route)] of every full-length window of one log (before token filters)."""
        sf = self.scene_filter
        n, step, cur = sf.num_frames, sf.interval, sf.num_history_frames - 1
        frames = self._log(path)
        out = []
        for start in range(0, len(frames), step):
            if len(frames) - start < n:
                continue
            current = frames[start + cur]
            if "roadblock_ids" not in current or "token" not in current:
                check_frame_keys(current, f"{path} frame {start + cur}")
            out.append((str(current["token"]), start, len(current["roadblock_ids"]) > 0))
        return out

    def _read_index_cache(self) -> dict:
        sf = self.scene_filter
        params = [sf.num_frames, sf.interval, sf.num_history_frames - 1]
        if self.index_cache is None or not self.index_cache.is_file():
            return {"version": 1, "params": params, "logs": {}}
        try:
            data = json.loads(self.index_cache.read_text())
        except ValueError:
            return {"version": 1, "params": params, "logs": {}}
        if data.get("version") != 1 or data.get("params") != params:
            return {"version": 1, "params": params, "logs": {}}
        return data

    def _build_index(self) -> None:
        sf = self.scene_filter
        wanted = set(sf.tokens) if sf.tokens is not None else None
        cache = self._read_index_cache()
        dirty = False
        for path in self.log_paths:
            st = path.stat()
            entry = cache["logs"].get(path.name)
            if entry is not None and entry["size"] == st.st_size and entry["mtime_ns"] == st.st_mtime_ns:
                windows = entry["windows"]
            else:
                windows = self._log_windows(path)
                cache["logs"][path.name] = {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "windows": windows}
                dirty = True
            done = False
            for token, start, routed in windows:
                if sf.has_route and not routed:
                    continue
                if wanted is not None and token not in wanted:
                    continue
                self._index[token] = (path, int(start))
                if sf.max_scenes is not None and len(self._index) >= sf.max_scenes:
                    done = True
                    break
            if done:
                break
        if dirty and self.index_cache is not None:
            self.index_cache.parent.mkdir(parents=True, exist_ok=True)
            tmp = self.index_cache.with_name(self.index_cache.name + ".tmp")
            tmp.write_text(json.dumps(cache))
            tmp.replace(self.index_cache)

    def _log(self, path: Path) -> list:
        return read_log_cached(path, min_entries=self.log_cache_size)

    def __len__(self) -> int:
        return len(self.tokens)

    def __getitem__(self, i: int) -> Scene:
        return self.load(self.tokens[i])

    def __contains__(self, token) -> bool:
        return token in self._index

    def log_of(self, token: str) -> str:
        return self._index[token][0].stem

    def scene_frame_dicts(self, token: str) -> list:
        """The raw frame dicts of the scene's window (as stored in the log pickle)."""
        if token not in self._index:
            raise KeyError(f"scene token {token!r} is not in split {self.split!r} of {self.data_root} "
                           f"(with this scene filter; {len(self.tokens)} scenes)")
        path, start = self._index[token]
        return self._log(path)[start : start + self.scene_filter.num_frames]

    def source_files(self, token: str, frames: str = "current") -> list:
        """Files a scene is built from: the log pickle, the map GeoPackage (when load_map) and the sensor
        files (cameras + lidar) of `frames` = "current" | "history" | "all" frames of the window.
        For cache keys (e.g. hash of paths + sizes + mtimes)."""
        path, start = self._index[token]
        dicts = self.scene_frame_dicts(token)
        nh = self.scene_filter.num_history_frames
        pick = {"current": dicts[nh - 1 : nh], "history": dicts[:nh], "all": dicts}[frames]
        out = [path]
        if self.load_map:
            out.append(resolve_map_path(self.maps_root, str(dicts[nh - 1]["map_location"]), self.map_version))
        for d in pick:
            out += [self.sensor_root / c["data_path"] for c in d.get("cams", {}).values() if c.get("data_path")]
            if d.get("lidar_path"):
                out.append(self.sensor_root / d["lidar_path"])
        return out

    def get_map(self, location: str) -> NuPlanMap:
        return get_map(resolve_map_path(self.maps_root, location, self.map_version), location)

    def load(self, token: str) -> Scene:
        """The `Scene` of `token` (frames parsed, sensors lazy, map attached when load_map)."""
        dicts = self.scene_frame_dicts(token)
        path, start = self._index[token]
        frames = [frame_from_dict(d, self.sensor_root, f"{path} frame {start + i}") for i, d in enumerate(dicts)]
        cur = dicts[self.scene_filter.num_history_frames - 1]
        meta = SceneMetadata(
            log_name=str(cur["log_name"]),
            scene_token=str(cur["scene_token"]),
            map_name=str(cur["map_location"]),
            initial_token=str(cur["token"]),
            num_history_frames=self.scene_filter.num_history_frames,
            num_future_frames=self.scene_filter.num_future_frames,
            log_token=str(cur.get("log_token", "")),
            scene_name=str(cur.get("scene_name", "")),
            vehicle_name=str(cur.get("vehicle_name", "")),
            split=self.split,
        )
        map_api = self.get_map(meta.map_name) if self.load_map else None
        return Scene(token=str(token), frames=frames, metadata=meta, map_api=map_api)

    get_scene_from_token = load


def loader_from_config(config, split: str | None = None, train: bool = True) -> SceneLoader:
    """SceneLoader for `split` (default data.train_split / data.test_split) with the config's scene
    filter (data.train_scene_filter when `train`; data.val_scene_filter for the val split when it is
    not the test split; else data.test_scene_filter; frame settings)."""
    d = config.data if hasattr(config, "data") else config
    split = split or (d.train_split if train else d.test_split)
    overrides = dict(num_history_frames=d.num_history_frames, num_future_frames=d.num_future_frames,
                     frame_interval=d.frame_interval, has_route=d.has_route)
    if train:
        filt_file = d.train_scene_filter
    elif split == d.val_split and split != d.test_split:
        filt_file = getattr(d, "val_scene_filter", "")
    else:
        filt_file = d.test_scene_filter
    sf = SceneFilter.from_file(filt_file, **overrides) if filt_file else SceneFilter(**overrides)
    return SceneLoader(d.data_root, split, sf)


# --------------------------------------------------------------------------------------------------
# Driving command: resad_jax.data.route (OpenScene semantics); re-exported here.
# --------------------------------------------------------------------------------------------------

from resad_jax.data.route import driving_command, driving_command_from_path, route_centerline  # noqa: E402,F401

driving_command_from_centerline = driving_command_from_path
