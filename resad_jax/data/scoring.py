"""Scene -> ScoringScene: the one door from the data package to the jnp PDM scorer, and its disk cache.

Building (`build_scoring_scene(scene, config)`): the NAVSIM `Scene` is written in the PDM
scenario-JSON schema (`scene_to_json_dict`, ../shared/fixtures/pdm_reference/README.md sec. 1) and
fed to `resad_jax.pdm.build.scene_from_json`. This is NAVSIM's "metric caching" step: model
independent, paid once per scene.

Cache (`ScoringCache`): one uncompressed `.npz` per scene under
`<cache root>/scoring/<scoring key>/<token>.npz`, next to the feature cache (data.cache_dir). The key
hashes every ScoringConfig field (padding caps, version), the data window (history / future
frames), the map radius of the JSON export, SCORING_CACHE_VERSION and the bytes of the files
that compute a scene (this module, resad_jax/pdm/build.py, edge_grid.py, route.py, scene.py, constants.py,
lane_graph.py and resad_jax/geometry.py), so a change of any of them selects a new folder. Each entry records its source files (log pickle and map GeoPackage) with a hash of
their (path, size, mtime) and is rebuilt when one changed; an entry that cannot be read (truncated,
foreign, missing fields) is rebuilt too, with a `ScoringCacheWarning` naming the file: a stale
entry is never used. Entries are written atomically (temporary file + rename), so a killed build
leaves no half-written entry behind. Each entry also stores the scene's padded sizes (`sizes`), which
`resad_jax.pdm.build` may choose per scene; `pdm.batch.stack_scenes` pads scenes of different sizes.

PDM-Closed references (`build_references`, `ScoringStore`): PDM-Closed's trajectory does not
depend on the model, so, like NAVSIM's metric cache, the store computes its 41 poses once per scene
and metric version (`reference_versions(config)`: scoring.version and evaluation.version) with one
batched jitted program and keeps them beside the entry (`<token>.pdm_closed_<version>.npz`, valid
while that entry and the bytes of resad_jax/pdm and geometry are unchanged; stale or unreadable ones
are recomputed with a `ScoringCacheWarning`). Scenes handed out carry them (`ScoringScene.pdm_closed`)
and `pdm.score.score_trajectories` uses them, so the training, validation, evaluation and baseline
scoring programs no longer contain PDM-Closed: it compiles once, in the reference program, instead
of once per scoring program (each K_infer, batch shape and stage).

Cache root: the `cache_dir` argument, else data.cache_dir, else $RESAD_CACHE_DIR, else
$XDG_CACHE_HOME/resad_jax (~/.cache/resad_jax).

Build a split ahead of time (parallel worker processes, one log per task so every log pickle is
read once per worker, a progress bar on stderr):

    python -m resad_jax.data.pipeline --config configs/resad_tiny.py --split train --scoring-only

`ScoringStore` (used by training, validation and evaluate.py) reads entries with a small bounded
in-memory LRU and builds missing ones (in parallel when many are missing). For other code (e.g. the
benchmark baselines): `scoring_scenes(config, split, tokens)` -> a stacked ScoringScene.
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import json
import math
import multiprocessing as mp
import os
import sys
import tempfile
import threading
import time
import warnings
import zipfile
from pathlib import Path
from typing import Sequence

import jax
import numpy as np

from resad_jax import geometry as geo
from resad_jax.progress import ProgressLine
from resad_jax.data.features import FeatureError, relative_poses
from resad_jax.data.navsim import loader_from_config
from resad_jax.pdm import build as pdm_build
from resad_jax.pdm import constants as pdm_constants
from resad_jax.pdm import edge_grid as pdm_edge_grid
from resad_jax.pdm import lane_graph as pdm_lane_graph
from resad_jax.pdm import pdm_closed as pdm_closed_lib
from resad_jax.pdm import route as pdm_route
from resad_jax.pdm import scene as pdm_scene
from resad_jax.pdm.batch import align_pdm_closed, stack_scenes, with_pdm_closed
from resad_jax.pdm.build import scene_from_json
from resad_jax.pdm.scene import ARRAY_FIELDS, NUM_REFERENCE_POSES, ScoringScene

SCORING_CACHE_VERSION = "scoring-v1"  # bump when the entry layout changes

# =============================================================================================
# Scene -> scenario JSON -> ScoringScene
# =============================================================================================

SCORING_MAP_RADIUS_M = 150.0  # map objects within this square half-size around the ego enter the JSON


def _poly_list(poly) -> list:
    return np.asarray(poly, dtype=np.float64)[:, :2].tolist()  # the same Python floats as float(x), ~20x faster


def _local_to_global(xy, yaw, ego_pose):
    """Ego-frame (x, y, yaw) of one frame -> global (x, y, heading) with that frame's ego pose."""
    ex, ey, eh = (float(v) for v in ego_pose)
    c, s = math.cos(eh), math.sin(eh)
    x, y = float(xy[0]), float(xy[1])
    h = math.atan2(math.sin(yaw + eh), math.cos(yaw + eh))
    return ex + c * x - s * y, ey + s * x + c * y, h


def _ego_dict(frame) -> dict:
    x, y, h = (float(v) for v in frame.ego_pose)
    vx, vy, ax, ay = (float(v) for v in frame.ego_dynamic_state[:4])
    return {"x": x, "y": y, "heading": h, "vx": vx, "vy": vy, "ax": ax, "ay": ay}


def scoring_map_dict(map_api, ego_pose, radius: float = SCORING_MAP_RADIUS_M) -> dict:
    """The `map` object of the scenario JSON: roadblocks / connectors, lanes / lane connectors,
    intersections and car parks whose geometry touches the square of half-size `radius` around the
    ego (global frame). Successor lists keep only lanes that are in the dict."""
    xy = (float(ego_pose[0]), float(ego_pose[1]))
    objs = map_api.get_proximal_map_objects(
        xy, radius, ["ROADBLOCK", "ROADBLOCK_CONNECTOR", "INTERSECTION", "CARPARK_AREA"]
    )
    roadblocks, lanes = [], []
    for layer, lane_layer in (("ROADBLOCK", "LANE"), ("ROADBLOCK_CONNECTOR", "LANE_CONNECTOR")):
        for rb in objs[layer]:
            if rb.polygon is None:
                continue
            roadblocks.append({"id": rb.id, "polygon": _poly_list(rb.polygon), "is_connector": layer != "ROADBLOCK"})
            for lid in rb.interior_edge_ids:
                ln = map_api.get_map_object(lid, lane_layer)
                if ln.polygon is None or ln.baseline_path is None or len(ln.baseline_path) < 2:
                    continue
                lanes.append({
                    "id": ln.id, "roadblock": rb.id, "polygon": _poly_list(ln.polygon),
                    "centerline": _poly_list(ln.baseline_path), "successors": list(ln.outgoing_edge_ids),
                    "speed_limit_mps": None if ln.speed_limit_mps is None else float(ln.speed_limit_mps),
                })
    known = {ln["id"] for ln in lanes}
    for ln in lanes:
        ln["successors"] = [s for s in ln["successors"] if s in known]
    return {
        "roadblocks": roadblocks,
        "lanes": lanes,
        "intersections": [{"id": o.id, "polygon": _poly_list(o.polygon)} for o in objs["INTERSECTION"] if o.polygon is not None],
        "carparks": [{"id": o.id, "polygon": _poly_list(o.polygon)} for o in objs["CARPARK_AREA"] if o.polygon is not None],
    }


def scoring_agents(scene, num_entries: int = 11) -> list:
    """Agents of the scenario JSON: every track seen in frames current .. current + num_entries - 1
    (2 Hz), box-centre global states [x, y, heading, vx, vy] (velocity rotated from the frame's ego
    frame to global, as NAVSIM builds tracks), None where the track is not annotated. Size and type
    come from the first frame that observes the track."""
    start = scene.current_index
    frames = scene.frames[start : start + num_entries]
    agents: dict = {}
    for j, fr in enumerate(frames):
        ann = fr.annotations
        if ann is None:
            continue
        eh = float(fr.ego_pose[2])
        c, s = math.cos(eh), math.sin(eh)
        for k in range(len(ann)):
            tok = str(ann.track_tokens[k])
            b = ann.boxes[k]
            if tok not in agents:
                agents[tok] = {
                    "token": tok, "type": str(ann.names[k]), "length": float(b[3]), "width": float(b[4]),
                    "height": float(b[5]), "states": [None] * num_entries,
                }
            x, y, h = _local_to_global(b[:2], float(b[6]), fr.ego_pose)
            v = ann.velocity_3d[k]
            vx, vy = float(v[0]), float(v[1])
            agents[tok]["states"][j] = [x, y, h, c * vx - s * vy, s * vx + c * vy]
    return list(agents.values())


def scene_to_json_dict(scene, map_radius: float = SCORING_MAP_RADIUS_M) -> dict:
    """The scene in the PDM scenario-JSON schema (../shared/fixtures/pdm_reference/README.md sec. 1).

    Global frame = the map's CRS. `ego` / `ego_history` = rear-axle states of the current / three
    previous frames; `agents` = 11 box-centre states at 2 Hz (t = 0 .. 5 s, None where unobserved);
    `traffic_lights` = per lane connector 9 red flags (frames t = 0 .. 4 s); `route_roadblock_ids` =
    the current frame's route, restricted to roadblocks inside the exported map (deviation: NAVSIM
    keeps ids of far-away roadblocks); `human_trajectory` = the logged 8 future poses (ego frame).
    `trajectories` is empty (add candidates before using the PDM CLI).
    """
    cur = scene.current_frame
    if scene.map_api is None:
        raise FeatureError(f"scene {scene.token}: no map (map_api is None); a scoring scene needs the map")
    m = scoring_map_dict(scene.map_api, cur.ego_pose, map_radius)
    ids = {rb["id"] for rb in m["roadblocks"]}
    route = [str(r) for r in cur.roadblock_ids if str(r) in ids]
    if not route:
        raise FeatureError(
            f"scene {scene.token}: none of the route roadblocks {list(cur.roadblock_ids)} is within {map_radius} m"
        )
    hist = [scene.frames[i] for i in range(max(0, scene.current_index - 3), scene.current_index)]
    lights: dict = {}
    start = scene.current_index
    light_frames = scene.frames[start : start + 9]
    for j, fr in enumerate(light_frames):
        for lc, red in fr.traffic_lights:
            lights.setdefault(str(int(lc)), [False] * 9)[j] = bool(red)
    out = {
        "name": str(scene.token),
        "map": m,
        "route_roadblock_ids": route,
        "ego": _ego_dict(cur),
        "agents": scoring_agents(scene),
        "traffic_lights": [{"lane_connector_id": k, "red": v} for k, v in lights.items()],
        "trajectories": [],
    }
    if len(hist) == 3:
        out["ego_history"] = [_ego_dict(f) for f in hist]
    if len(scene.frames) >= start + 9:
        g = scene.global_ego_poses
        out["human_trajectory"] = [[float(v) for v in p] for p in relative_poses(g[start], g[start + 1 : start + 9])]
    return out


def build_scoring_scene(scene, config=None, version: str | None = None, **kwargs):
    """`ScoringScene` of `scene` for the jnp PDM scorer: `scene_from_json(scene_to_json_dict(scene))`.

    `config` is the full `Config` (its `.scoring` is used) or a `ScoringConfig`. When the scene has
    more agents than `max_agents` (a cap; the padding is measured), the nearest ones (closest
    observed state to the ego at t = 0) are kept (deviation: NAVSIM keeps all). `kwargs` go to
    `scene_from_json` (`min_sizes=`, `as_numpy=`, `return_info=`).
    """
    scoring = getattr(config, "scoring", config)
    d = scene_to_json_dict(scene)
    max_agents = getattr(scoring, "max_agents", None)
    if max_agents is not None and len(d["agents"]) > max_agents:
        ex, ey = d["ego"]["x"], d["ego"]["y"]

        def dist(a):
            return min(math.hypot(s[0] - ex, s[1] - ey) for s in a["states"] if s is not None)

        d["agents"] = sorted(d["agents"], key=dist)[:max_agents]
    return scene_from_json(d, scoring, version=version, **kwargs)


# =============================================================================================
# Disk cache
# =============================================================================================

_DATA_FIELDS = ("num_history_frames", "num_future_frames")  # the scene window a token stands for


class ScoringCacheWarning(UserWarning):
    """A cache entry was stale or unreadable and is rebuilt (the message names the file)."""


class ScoringSceneError(RuntimeError):
    """A scene could not be turned into a ScoringScene; the message names the token and its log file."""


def default_cache_root(config=None, cache_dir=None) -> Path:
    """The cache root: `cache_dir`, else data.cache_dir, else $RESAD_CACHE_DIR, else
    $XDG_CACHE_HOME/resad_jax (default ~/.cache/resad_jax)."""
    d = getattr(config, "data", None)
    for c in (cache_dir, getattr(d, "cache_dir", "") if d is not None else ""):
        if c:
            return Path(c)
    if os.environ.get("RESAD_CACHE_DIR"):
        return Path(os.environ["RESAD_CACHE_DIR"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "resad_jax"


_CODE_HASH: list = []


def _hash_files(files, with_names: bool = False) -> str:
    h = hashlib.sha256()
    for f in files:
        if with_names:
            h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def _code_hash() -> str:
    """Hash of the bytes of the code that computes a ScoringScene (this module, pdm/build.py and its
    pdm/edge_grid.py and pdm/route.py, the pytree in pdm/scene.py, the constants and lane search they use
    and resad_jax/geometry.py)."""
    if not _CODE_HASH:
        _CODE_HASH.append(_hash_files((Path(__file__), Path(pdm_build.__file__), Path(pdm_edge_grid.__file__),
                                       Path(pdm_route.__file__), Path(pdm_scene.__file__), Path(pdm_constants.__file__),
                                       Path(pdm_lane_graph.__file__), Path(geo.__file__))))
    return _CODE_HASH[0]


def scoring_key_fields(config) -> dict:
    """What a cached ScoringScene depends on besides its source files (hashed into the folder name)."""
    return {
        "format": SCORING_CACHE_VERSION,
        "scoring": dataclasses.asdict(config.scoring),
        "data": {k: getattr(config.data, k) for k in _DATA_FIELDS},
        "map_radius_m": SCORING_MAP_RADIUS_M,
        "code": _code_hash(),
    }


def _file_stats(files) -> list:
    """[real path, size, mtime_ns] per file ([path, -1, -1] when missing). Real paths: an entry built
    through a relative or symlinked data root stays valid from another working directory (recorded
    relative, it was checked against whatever that path meant from the reader's directory, and
    rebuilt: the "another log" rebuilds of an earlier session)."""
    out = []
    for f in files:
        try:
            st = os.stat(f)
            out.append([os.path.realpath(f), int(st.st_size), int(st.st_mtime_ns)])
        except OSError:
            out.append([str(f), -1, -1])
    return out


def scene_sizes(scene: ScoringScene) -> dict:
    """The padded sizes of a ScoringScene (P, V, L, A, C polygons / vertices / lanes / agents /
    centerline points; BA, BL edge blocks; NC grid cells, CAP cell capacity, W grid-map width)."""
    sh = np.shape
    return {"P": sh(scene.area_polygons)[-3], "V": sh(scene.area_polygons)[-2], "L": sh(scene.lane_polygons)[-3],
            "A": sh(scene.agent_boxes)[-2], "C": sh(scene.centerline)[-2], "BA": sh(scene.area_edge_blocks)[-3],
            "BL": sh(scene.lane_edge_blocks)[-3], "NC": sh(scene.grid_cells)[-2], "CAP": sh(scene.grid_cells)[-1],
            "W": sh(scene.grid_map)[-1]}


_FIELDS = ARRAY_FIELDS


def to_numpy(scene: ScoringScene) -> ScoringScene:
    refs = None if scene.pdm_closed is None else {v: np.asarray(p) for v, p in scene.pdm_closed.items()}
    return ScoringScene(**{k: np.asarray(getattr(scene, k)) for k in _FIELDS}, pdm_closed=refs)


def _atomic_write(path: Path, write) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


class ScoringCache:
    """Per-scene ScoringScenes in `<root>/scoring/<key>/<token>.npz` (see the module docstring)."""

    def __init__(self, root, config, fields: dict | None = None):
        self.config = config
        self.fields = scoring_key_fields(config) if fields is None else fields  # workers get the parent's
        self.key = hashlib.sha256(json.dumps(self.fields, sort_keys=True).encode()).hexdigest()[:16]
        self.dir = Path(root) / "scoring" / self.key
        self.dir.mkdir(parents=True, exist_ok=True)
        meta = self.dir / "config.json"
        if not meta.exists():
            _atomic_write(meta, lambda f: f.write(json.dumps(self.fields, indent=2, sort_keys=True).encode()))

    def path(self, token: str) -> Path:
        return self.dir / f"{token}.npz"

    def check(self, token: str, log_path=None) -> tuple[str, str]:
        """(status, reason) without reading the arrays: 'missing', 'stale' (a source file changed,
        another log, another key), 'corrupt' (unreadable / truncated) or 'valid'."""
        p = self.path(token)
        if not p.exists():
            return "missing", ""
        try:
            with np.load(p, allow_pickle=False) as z:
                meta = json.loads(str(z["__meta__"]))
        except Exception as e:  # noqa: BLE001 - a corrupt entry is rebuilt
            return "corrupt", f"unreadable ({type(e).__name__}: {e})"
        return self._check_meta(meta, token, log_path)

    def _check_meta(self, meta, token, log_path) -> tuple[str, str]:
        if meta.get("key") != self.key or meta.get("token") != token:
            return "stale", "built for another config or scene"
        files = meta.get("files", [])
        # The same log reached through another path (a symlinked or relative data root) is the same
        # source: compared as real paths, so two checkouts sharing a cache do not rebuild each other's.
        if log_path is not None and os.path.realpath(log_path) not in {os.path.realpath(f[0]) for f in files}:
            return "stale", f"built from another log than {log_path}"
        for old, new in zip(files, _file_stats([f[0] for f in files])):
            if old != new:
                return "stale", f"source file {old[0]} changed"
        return "valid", ""

    def load(self, token: str, log_path=None, warn: bool = True) -> tuple[ScoringScene | None, str]:
        """(scene with numpy arrays, 'valid') or (None, 'missing' / 'stale' / 'corrupt'); a stale or
        corrupt entry warns (ScoringCacheWarning naming the file) unless warn=False."""
        p = self.path(token)
        if not p.exists():
            return None, "missing"
        try:
            with np.load(p, allow_pickle=False) as z:
                meta = json.loads(str(z["__meta__"]))
                status, reason = self._check_meta(meta, token, log_path)
                scene = None
                if status == "valid":
                    scene = ScoringScene(**{k: z[k] for k in _FIELDS})
        except Exception as e:  # noqa: BLE001 - a corrupt entry is rebuilt
            status, reason, scene = "corrupt", f"unreadable ({type(e).__name__}: {e})", None
        if status != "valid" and warn:
            warnings.warn(f"scoring cache entry {p} is {status}: {reason}; rebuilding it", ScoringCacheWarning,
                          stacklevel=2)
        return scene, status

    def save(self, token: str, files: Sequence, scene: ScoringScene, build_s: float = 0.0) -> None:
        scene = to_numpy(scene)
        meta = {"key": self.key, "token": token, "files": _file_stats(files), "sizes": scene_sizes(scene),
                "build_s": round(float(build_s), 4)}
        arrays = {k: getattr(scene, k) for k in _FIELDS}
        arrays["__meta__"] = np.asarray(json.dumps(meta))
        _atomic_write(self.path(token), lambda f: np.savez(f, **arrays))

    def sizes(self, token: str) -> dict:
        with np.load(self.path(token), allow_pickle=False) as z:
            return json.loads(str(z["__meta__"]))["sizes"]

    # PDM-Closed references: `<token>.pdm_closed_<version>.npz` beside the scene entry, valid while
    # the scene entry (size, mtime) and the bytes of the PDM code are those it was computed from.
    def reference_path(self, token: str, version: str) -> Path:
        return self.dir / f"{token}.pdm_closed_{version}.npz"

    def _reference_meta(self, token: str, version: str) -> dict:
        st = os.stat(self.path(token))
        return {"key": self.key, "token": token, "version": version, "code": _pdm_code_hash(),
                "entry": [int(st.st_size), int(st.st_mtime_ns)]}

    def load_reference(self, token: str, version: str, warn: bool = True) -> np.ndarray | None:
        """PDM-Closed's poses `[41, 3]` of `token` for `version`, or None when missing, stale (the scene
        entry or the PDM code changed since) or unreadable (those warn, naming the file)."""
        p = self.reference_path(token, version)
        if not p.exists():
            return None
        reason = ""
        try:
            with np.load(p, allow_pickle=False) as z:
                meta, poses = json.loads(str(z["__meta__"])), np.asarray(z["poses"])
            if meta != self._reference_meta(token, version):
                reason = "stale: computed for another scene entry, config or PDM code"
            elif poses.shape != (NUM_REFERENCE_POSES, 3) or not np.all(np.isfinite(poses)):
                reason = f"corrupt: poses of shape {poses.shape} (expected ({NUM_REFERENCE_POSES}, 3), finite)"
        except Exception as e:  # noqa: BLE001 - a corrupt reference is recomputed
            reason = f"unreadable ({type(e).__name__}: {e})"
        if reason:
            if warn:
                warnings.warn(f"PDM-Closed reference {p} is {reason}; recomputing it", ScoringCacheWarning,
                              stacklevel=2)
            return None
        return poses

    def save_reference(self, token: str, version: str, poses) -> None:
        poses = np.asarray(poses, np.float32)
        if poses.shape != (NUM_REFERENCE_POSES, 3) or not np.all(np.isfinite(poses)):
            raise ScoringSceneError(f"scene {token}: PDM-Closed ({version}) gave poses of shape {poses.shape} "
                                    f"with non-finite values; not cached")
        meta = json.dumps(self._reference_meta(token, version))
        _atomic_write(self.reference_path(token, version),
                      lambda f: np.savez(f, poses=poses, __meta__=np.asarray(meta)))


def _log_path(loader, token) -> Path | None:
    idx = getattr(loader, "_index", {})
    return Path(idx[token][0]) if token in idx else None


def scoring_source_files(loader, scene) -> list:
    """The files a ScoringScene is built from: the scene's log pickle and its map GeoPackage."""
    files = []
    log = _log_path(loader, scene.token)
    if log is not None:
        files.append(log)
    mpath = getattr(scene.map_api, "path", None)
    if mpath is not None:
        files.append(Path(mpath))
    return files


def build_entry(cache: ScoringCache, loader, token: str) -> ScoringScene:
    """Builds one scene's ScoringScene from the dataset and stores it; raises ScoringSceneError."""
    t0 = time.perf_counter()
    try:
        scene = loader.load(token)
        ss = to_numpy(build_scoring_scene(scene, cache.config, version=cache.config.scoring.version, as_numpy=True))
    except Exception as e:  # noqa: BLE001 - re-raised with the token and file
        raise ScoringSceneError(f"scene {token} (log {_log_path(loader, token)}): {type(e).__name__}: {e}") from e
    cache.save(token, scoring_source_files(loader, scene), ss, time.perf_counter() - t0)
    return ss


# ---------------------------------------------------------------------------------- parallel build


@dataclasses.dataclass
class CacheReport:
    """What a cache build did (the feature cache's and the scoring cache's reports extend it)."""

    total: int = 0
    built: int = 0
    reused: int = 0
    rebuilt: int = 0
    failed: int = 0
    failures: list = dataclasses.field(default_factory=list)
    seconds: float = 0.0  # wall time of the whole call
    directory: str = ""

    def _failure_lines(self) -> str:
        return "".join(f"\n  failed {tok}: {err}" for tok, err in self.failures[:10])


@dataclasses.dataclass
class ScoringCacheReport(CacheReport):
    build_seconds: float = 0.0  # summed per-scene build time (load + JSON + scene_from_json + write)
    workers: int = 0

    @property
    def per_scene_ms(self) -> float:
        n = self.built + self.rebuilt
        return 1e3 * self.build_seconds / n if n else 0.0

    def __str__(self) -> str:
        s = (f"scoring cache {self.directory}: {self.total} scenes, {self.built} built, {self.reused} reused, "
             f"{self.rebuilt} rebuilt (stale or unreadable), {self.failed} failed, {self.seconds:.1f} s "
             f"({self.workers} worker(s); {self.per_scene_ms:.0f} ms per built scene in one process)")
        return s + self._failure_lines()


class _Bar(ProgressLine):
    """Scenes done of a cache build (`resad_jax.progress`)."""

    def __init__(self, total: int, label: str, enabled: bool):
        super().__init__(total, "scenes", enabled)
        self.label, self.done = label, 0

    def add(self, n: int):
        self.done += n
        self.show(self.done, prefix=f"{self.label} ", text="scenes ")


_WORKER: dict = {}


def _worker_init(loader, config, root, fields):
    _WORKER.update(loader=loader, cache=ScoringCache(root, config, fields))


def _build_tokens(tokens, loader=None, cache=None) -> list:
    """[(token, error or None, seconds)] for building `tokens` (in a worker: its loader / cache)."""
    loader = loader if loader is not None else _WORKER["loader"]
    cache = cache if cache is not None else _WORKER["cache"]
    out = []
    for tok in tokens:
        t0 = time.perf_counter()
        try:
            build_entry(cache, loader, tok)
            out.append((tok, None, time.perf_counter() - t0))
        except ScoringSceneError as e:
            out.append((tok, str(e), time.perf_counter() - t0))
    return out


def _by_log(loader, tokens, chunk: int) -> list:
    """Tokens grouped per log (log order kept), in chunks of at most `chunk`: a task reads its log once."""
    groups: dict = collections.OrderedDict()
    for t in tokens:
        groups.setdefault(_log_path(loader, t), []).append(t)
    return [g[i:i + chunk] for g in groups.values() for i in range(0, len(g), chunk)]


def build_scoring_cache(config, split: str | None = None, *, loader=None, tokens=None, cache_dir=None,
                        cache: ScoringCache | None = None, workers: int | None = None, progress: bool = True,
                        skip_bad_scenes: bool | None = None, train: bool = True,
                        verbose: bool = False) -> ScoringCacheReport:
    """Fills the scoring cache of a split incrementally: valid entries are reused, missing / stale /
    unreadable ones built in `workers` processes (default: the CPU count, in this process when fewer
    than 4 scenes per worker are missing; 0 or 1 = in this process).

    Worker processes are started with "spawn" (forking a process whose JAX runtime has started its
    threads can deadlock). Raises ScoringSceneError on the first bad scene unless skip_bad_scenes
    (data.skip_bad_scenes), then the failures are counted and listed in the report.
    """
    d = config.data
    if loader is None:
        loader = loader_from_config(config, split, train)
    tokens = list(loader.tokens if tokens is None else tokens)
    skip = d.skip_bad_scenes if skip_bad_scenes is None else skip_bad_scenes
    cache = cache or ScoringCache(default_cache_root(config, cache_dir), config)
    rep = ScoringCacheReport(total=len(tokens), directory=str(cache.dir))
    t0 = time.perf_counter()
    todo, rebuilt = [], set()
    for tok in tokens:
        status, reason = cache.check(tok, _log_path(loader, tok))
        if status == "valid":
            rep.reused += 1
            continue
        if status != "missing":
            warnings.warn(f"scoring cache entry {cache.path(tok)} is {status}: {reason}; rebuilding it",
                          ScoringCacheWarning, stacklevel=2)
            rebuilt.add(tok)
        todo.append(tok)
    auto = workers is None
    workers = (os.cpu_count() or 1) if auto else int(workers)
    tasks = _by_log(loader, todo, chunk=32)
    workers = max(0, min(workers, len(tasks)))
    rep.workers = max(workers, 1)
    bar = _Bar(len(todo), f"scoring cache ({split or loader.split})", progress)
    pool = None
    try:
        if workers <= 1 or (auto and len(todo) < 4 * workers):  # a few scenes: not worth starting processes
            rep.workers = 1
            results = (_build_tokens(t, loader, cache) for t in tasks)
        else:
            pool = mp.get_context("spawn").Pool(workers, initializer=_worker_init,
                                                initargs=(loader, config, str(cache.dir.parent.parent), cache.fields))
            results = pool.imap_unordered(_build_tokens, tasks)
        for res in results:
            for tok, err, dt in res:
                rep.build_seconds += dt
                if err is not None:
                    if not skip:
                        raise ScoringSceneError(err)
                    rep.failed += 1
                    rep.failures.append((tok, err))
                elif tok in rebuilt:
                    rep.rebuilt += 1
                else:
                    rep.built += 1
            bar.add(len(res))
    finally:
        bar.close()
        if pool is not None:
            pool.terminate()
            pool.join()
    rep.seconds = time.perf_counter() - t0
    if verbose:
        print(rep, flush=True)
    return rep


# ---------------------------------------------------------------------------------- PDM-Closed references

REFERENCE_CHUNK = 8  # scenes per call of the reference program (fixed: one compile per size bucket)
_PDM_CODE_HASH: list = []
_REFERENCE_PROGRAMS: dict = {}


def _pdm_code_hash() -> str:
    """Hash of the bytes of the code PDM-Closed's reference depends on (every module of resad_jax/pdm
    and resad_jax/geometry.py)."""
    if not _PDM_CODE_HASH:
        files = sorted(Path(pdm_scene.__file__).parent.glob("*.py")) + [Path(geo.__file__)]
        _PDM_CODE_HASH.append(_hash_files(files, with_names=True))
    return _PDM_CODE_HASH[0]


def reference_versions(config) -> tuple:
    """The metric versions whose PDM-Closed reference a run scores with: scoring.version (ranker
    targets) and evaluation.version (validation, evaluate.py)."""
    versions = {config.scoring.version}
    e = getattr(config, "evaluation", None)
    if e is not None and getattr(e, "version", None):
        versions.add(e.version)
    return tuple(sorted(versions))


def _reference_program(version: str):
    """jit(vmap(pdm_closed_poses)) over stacked scenes: [B, ...] -> [B, 41, 3]."""
    if version not in _REFERENCE_PROGRAMS:
        _REFERENCE_PROGRAMS[version] = jax.jit(jax.vmap(lambda sc: pdm_closed_lib.pdm_closed_poses(sc, version)))
    return _REFERENCE_PROGRAMS[version]


def compute_references(scenes, version: str) -> np.ndarray:
    """PDM-Closed's poses `[N, 41, 3]` for a list of (unstacked) ScoringScenes, REFERENCE_CHUNK at a
    time (the last chunk padded by repeating a scene), scenes of one padded size per call."""
    out = [None] * len(scenes)
    groups: dict = collections.defaultdict(list)
    for i, sc in enumerate(scenes):
        groups[json.dumps(scene_sizes(sc), sort_keys=True)].append(i)
    fn = _reference_program(version)
    for idx in groups.values():
        for j in range(0, len(idx), REFERENCE_CHUNK):
            part = idx[j:j + REFERENCE_CHUNK]
            rows = [with_pdm_closed(scenes[i], None) for i in part]
            rows += [rows[-1]] * (REFERENCE_CHUNK - len(rows))
            poses = np.asarray(jax.device_get(fn(stack_scenes(rows))))
            for k, i in enumerate(part):
                out[i] = poses[k]
    return np.stack(out) if out else np.zeros((0, NUM_REFERENCE_POSES, 3), np.float32)


@dataclasses.dataclass
class ReferenceReport(CacheReport):
    versions: tuple = ()

    def __str__(self) -> str:
        return (f"PDM-Closed references {self.directory} ({', '.join(self.versions)}): {self.total} scenes, "
                f"{self.built} computed, {self.reused} reused, {self.rebuilt} recomputed (stale or unreadable), "
                f"{self.seconds:.1f} s")


def build_references(cache: "ScoringCache", tokens, versions, *, progress: bool = True,
                     label: str = "") -> ReferenceReport:
    """Computes and stores the PDM-Closed reference of every token (whose scene entry must be valid)
    lacking a valid one, for each of `versions`. Model independent: once per scene and version."""
    tokens = list(tokens)
    rep = ReferenceReport(total=len(tokens) * len(versions), directory=str(cache.dir), versions=tuple(versions))
    t0 = time.perf_counter()
    for v in versions:
        todo, stale = [], set()
        for tok in tokens:
            p = cache.reference_path(tok, v)
            if cache.load_reference(tok, v) is not None:
                rep.reused += 1
                continue
            if p.exists():
                stale.add(tok)
            todo.append(tok)
        bar = _Bar(len(todo), f"PDM-Closed references {v}{' (' + label + ')' if label else ''}", progress)
        try:
            for j in range(0, len(todo), 4 * REFERENCE_CHUNK):
                part = todo[j:j + 4 * REFERENCE_CHUNK]
                scenes = []
                for tok in part:
                    sc, status = cache.load(tok)
                    if sc is None:
                        raise ScoringSceneError(f"scene {tok}: no valid scoring-cache entry ({status}) to compute "
                                                f"PDM-Closed's reference from; build the scoring cache first")
                    scenes.append(sc)
                for tok, poses in zip(part, compute_references(scenes, v)):
                    cache.save_reference(tok, v, poses)
                    if tok in stale:
                        rep.rebuilt += 1
                    else:
                        rep.built += 1
                bar.add(len(part))
        finally:
            bar.close()
    rep.seconds = time.perf_counter() - t0
    return rep


# ---------------------------------------------------------------------------------- reading


class ScoringStore:
    """Reads ScoringScenes from the disk cache (bounded in-memory LRU of `memory_items` scenes),
    building missing entries. Thread-safe. `reads` counts the scenes handed out (tests check that
    the diffusion stage asks for none). With `references` (default: the versions of
    `reference_versions(config)`; False: none) every scene handed out carries PDM-Closed's cached
    poses (`ScoringScene.pdm_closed`), computed by `ensure` for the split (or for one scene by `get`)."""

    def __init__(self, config, cache_dir=None, *, workers: int | None = None, progress: bool = True,
                 memory_items: int = 64, references: bool | Sequence[str] = True):
        self.config = config
        self.cache = ScoringCache(default_cache_root(config, cache_dir), config)
        if references is True:
            references = reference_versions(config)
        self.reference_versions = tuple(references or ())
        self.workers, self.progress, self.memory_items = workers, progress, int(memory_items)
        self._mem: collections.OrderedDict = collections.OrderedDict()
        self._lock = threading.Lock()
        self._ensure_lock = threading.Lock()
        self._ensured: set = set()
        self.reads = 0

    def ensure(self, loader, tokens=None, skip_bad_scenes: bool | None = None) -> ScoringCacheReport | None:
        """Builds every missing / stale entry of `tokens` (default: the loader's split) once per loader."""
        tokens = list(loader.tokens if tokens is None else tokens)
        key = (id(loader), len(tokens), tokens[0] if tokens else None)
        with self._ensure_lock:  # one build at a time (the data look-ahead thread may ask too)
            if key in self._ensured:
                return None
            rep = build_scoring_cache(self.config, loader=loader, tokens=tokens, cache=self.cache,
                                      workers=self.workers, progress=self.progress, skip_bad_scenes=skip_bad_scenes)
            if rep.built or rep.rebuilt or rep.failed:
                print(rep, file=sys.stderr, flush=True)
            if self.reference_versions:
                bad = {t for t, _ in rep.failures}
                rrep = build_references(self.cache, [t for t in tokens if t not in bad], self.reference_versions,
                                        progress=self.progress, label=loader.split)
                if rrep.built or rrep.rebuilt:
                    print(rrep, file=sys.stderr, flush=True)
            self._ensured.add(key)
            return rep

    def get(self, loader, token: str) -> ScoringScene:
        """The ScoringScene of `token` (numpy arrays), from memory, the disk cache or built now."""
        with self._lock:
            self.reads += 1
            if token in self._mem:
                self._mem.move_to_end(token)
                return self._mem[token]
        scene, _ = self.cache.load(token, _log_path(loader, token))
        if scene is None:
            scene = build_entry(self.cache, loader, token)
        scene = with_pdm_closed(scene, self._references(token) if self.reference_versions else None)
        with self._lock:
            self._mem[token] = scene
            while len(self._mem) > max(self.memory_items, 0):
                self._mem.popitem(last=False)
        return scene

    def _references(self, token: str) -> dict:
        refs = {v: self.cache.load_reference(token, v) for v in self.reference_versions}
        missing = [v for v, p in refs.items() if p is None]
        if missing:  # not computed by `ensure` (a scene asked for alone, or rebuilt since)
            build_references(self.cache, [token], missing, progress=False)
            refs.update({v: self.cache.load_reference(token, v) for v in missing})
        return refs

    def stack(self, loader, tokens) -> ScoringScene:
        """Stacked scenes of `tokens` along a new leading axis; None rows (padding) repeat a real scene."""
        scenes = [None if t is None else self.get(loader, t) for t in tokens]
        first = next((s for s in scenes if s is not None), None)
        if first is None:
            raise ValueError("ScoringStore.stack: a batch without any real scene")
        scenes = [first if s is None else s for s in scenes]
        shapes = {k: np.shape(getattr(first, k)) for k in _FIELDS}
        if all(np.shape(getattr(s, k)) == shapes[k] for s in scenes for k in _FIELDS):
            # Same sizes: a host-side numpy stack (what pdm.batch.stack_scenes gives, without the
            # round trip through device arrays); different sizes: stack_scenes pads them.
            return jax.tree_util.tree_map(lambda *xs: np.stack(xs), *align_pdm_closed(scenes))
        return stack_scenes(scenes)


def scoring_scenes(config, split: str, tokens: Sequence[str] | None = None, *, cache_dir=None, train: bool = False,
                   workers: int | None = None, progress: bool = True, stack: bool = True,
                   references: bool | Sequence[str] = True):
    """ScoringScenes of `tokens` (default: every scene) of `split`, read from the disk cache and built
    where missing (in parallel). Returns the stacked ScoringScene (`stack=True`) or a list.

    `train` picks the scene filter (data.train_scene_filter vs test_scene_filter); a token's scene is
    the same either way. `references`: as ScoringStore's (the PDM-Closed versions the scenes carry)."""
    loader = loader_from_config(config, split, train)
    tokens = list(loader.tokens if tokens is None else tokens)
    store = ScoringStore(config, cache_dir, workers=workers, progress=progress, memory_items=0,
                         references=references)
    store.ensure(loader, tokens)
    scenes = [store.get(loader, t) for t in tokens]
    return stack_scenes(scenes) if stack else scenes
