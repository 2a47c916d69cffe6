"""The synthetic dataset generator: world -> simulated logs -> rendered sensors -> NAVSIM files.

`generate` writes a whole dataset (the layout: the package docstring, `resad_jax.data.synthetic`),
`generate_log` one log (run in the worker processes); `stratified_scenarios` picks the scenario
types of a stratified split and `PRESETS` names the fixed datasets (`--preset`). numpy and PIL only:
the workers are forked while jax is not loaded.
"""

from __future__ import annotations

import collections
import json
import math
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np

from resad_jax import geometry as geo
from resad_jax.data import writer as W
from resad_jax.data.navsim import driving_command_from_centerline
from resad_jax.data.scene import CAMERA_NAMES
from resad_jax.data.synthetic.render import (
    COLORS, RENDERED_CAMERAS, CameraRenderer, CameraRig, GroundPainter, Lidar)
from resad_jax.data.synthetic.sim import (
    EGO_HEIGHT, EGO_LENGTH, EGO_REAR_TO_CENTER, EGO_WIDTH, SCENARIO_WEIGHTS, SCENARIOS, simulate)
from resad_jax.data.synthetic.world import WorldMap

LOCATION = "us-nv-las-vegas-strip"
ANN_RADIUS = 70.0
SPLIT_IDS = {"train": 1, "test": 2, "val": 3}
# Named datasets (`--preset NAME`). "benchmark": the leaderboard's dataset (README "Benchmark"):
# disjoint train / val / test logs, val and test stratified over the scenario types, small images
# (160x90 crops + resizes to the tiny config's 64x256 camera feature without upsampling).
PRESETS = {
    "benchmark": dict(train_logs=50, val_logs=10, test_logs=60, seed=1, image_size=(160, 90), num_frames=30,
                      stratify=("val", "test")),
    # A second, larger val for decisions the benchmark's 170 val scenes cannot resolve (the ranker lab):
    # the benchmark's world (seed 1: the same map) and sensors, 40 stratified val logs (680 scenes) from
    # log index 100 on, so none of the benchmark's logs (val 0-9, test 0-59, train 0-49); its one train
    # log is there because the data source opens the train split; nothing trains on it.
    "benchmark_dev": dict(train_logs=1, val_logs=40, test_logs=0, seed=1, image_size=(160, 90), num_frames=30,
                          stratify=("val",), first_log=100),
}


# --------------------------------------------------------------------------------------------------
# World -> NAVSIM
# --------------------------------------------------------------------------------------------------


def map_layers(world: WorldMap) -> dict:
    """The world's GeoPackage layers in the writer's format {table: [feature dict]}."""
    out = {}
    for name, tab in world.layer_tables().items():
        rows = []
        for r in tab["rows"]:
            r = dict(r)
            if tab["geometry_type"] == "POINT":
                r["geometry"] = np.asarray(r["geometry"]).reshape(-1)[:2]
            rows.append(r)
        out[name] = rows
    return out


def route_elements(world: WorldMap, route_ids: list, element: int) -> list:
    """Lane-level elements from `element` following the roadblock route (a lane that cannot make
    the next roadblock connector continues from that connector's first connector)."""
    out = [element]
    rb = world.roadblock_of(element)
    if rb not in route_ids:
        return out
    cur = element
    for nxt in route_ids[route_ids.index(rb) + 1:]:
        if cur in world.lanes:
            gc = world.group_connectors.get(nxt)
            if gc is None:
                break
            con = next((c for c in gc.connectors if world.connectors[c].exit_lane == cur), gc.connectors[0])
            out.append(con)
            cur = con
        else:
            lane = world.connectors[cur].entry_lane
            if world.lanes[lane].group != nxt:
                break
            out.append(lane)
            cur = lane
    if cur in world.connectors:
        out.append(world.connectors[cur].entry_lane)
    return out


def _log_name(rng, split_id: int, idx: int) -> str:
    mo, d, h, mi, se = (int(rng.integers(1, 13)), int(rng.integers(1, 29)), int(rng.integers(6, 20)),
                        int(rng.integers(0, 60)), int(rng.integers(0, 60)))
    return f"2021.{mo:02d}.{d:02d}.{h:02d}.{mi:02d}.{se:02d}_veh-{10 + split_id:02d}_{idx:05d}_{int(rng.integers(0, 99999)):05d}"


def _ego_frame_boxes(snap, world, ego_xy, ego_h):
    """Render/LiDAR box dicts (ego frame) for agents, buildings and traffic lights."""
    def to_ego(xy):
        return geo.rotate_to_ego_frame(np.asarray(xy, float) - ego_xy, ego_h, xp=np)

    boxes = []
    for o in snap["objects"]:
        b = o["box"]
        if np.hypot(*(b[:2] - ego_xy)) > 150:
            continue
        p = to_ego(b[:2])
        boxes.append(dict(center=(p[0], p[1], 0.0), yaw=b[2] - ego_h, l=b[3], w=b[4], h=o["height"],
                          color=o["color"], intensity=0.5))
    for bd in world.buildings:
        if np.hypot(*(bd[:2] - ego_xy)) > 170:
            continue
        p = to_ego(bd[:2])
        g = 150
        boxes.append(dict(center=(p[0], p[1], 0.0), yaw=bd[2] - ego_h, l=bd[3], w=bd[4], h=bd[5],
                          color=(g, g - 10, g - 25), intensity=0.3))
    for lh in world.light_heads:
        if np.hypot(*(lh["pos"] - ego_xy)) > 120:
            continue
        inter = world.intersections[lh["intersection"]]
        st = inter.phase_state(lh["phase"], snap["t"] + snap["t0"])
        col = {0: (40, 230, 80), 1: (250, 200, 30), 2: (240, 30, 30)}[st]
        p = to_ego(lh["pos"])
        yaw = lh["heading"] - ego_h
        boxes.append(dict(center=(p[0], p[1], 0.0), yaw=yaw, l=0.25, w=0.25, h=4.6, color=(60, 60, 60),
                          intensity=0.3))
        boxes.append(dict(center=(p[0], p[1], 4.6), yaw=yaw, l=0.45, w=0.45, h=1.1, color=col,
                          intensity=0.6))
    return boxes


def _plain_image(width: int, height: int) -> np.ndarray:
    """A plain camera image: sky over ground."""
    img = np.empty((height, width, 3), np.uint8)
    img[: height // 2] = COLORS["sky_horizon"]
    img[height // 2:] = COLORS["grass"]
    return img


def stratified_scenarios(n: int, seed: int, split: str) -> list[str]:
    """Scenario types of the `n` logs of a stratified split: every type at least once when n >= 7
    (`SCENARIOS`), the rest allocated in proportion to `SCENARIO_WEIGHTS` (largest remainder), in an
    order shuffled by (seed, split). With n < 7 the first n types of that shuffled order.

    A random draw per log (the default) can leave a small split without a scenario type (the README
    default's 5 test logs hold at most 5 of the 7); stratified val / test splits keep a per-type
    breakdown meaningful."""
    k = len(SCENARIOS)
    w = np.asarray(SCENARIO_WEIGHTS, float) / sum(SCENARIO_WEIGHTS)
    rng = np.random.default_rng(np.random.SeedSequence([seed, SPLIT_IDS.get(split, 9), 1000]))
    if n < k:
        return [SCENARIOS[i] for i in rng.permutation(k)[:n]]
    extra = (n - k) * w
    counts = np.ones(k, int) + np.floor(extra).astype(int)
    left = n - counts.sum()
    counts[np.argsort(-(extra - np.floor(extra)), kind="stable")[:left]] += 1
    names = [SCENARIOS[i] for i in range(k) for _ in range(counts[i])]
    return [names[i] for i in rng.permutation(n)]


def generate_log(args) -> dict:
    """Simulate, render and write one log. Returns its metadata (tags, counts, timing).

    `args[-1]` (scenario) is None for the per-log random draw (weights `SCENARIO_WEIGHTS`) or a
    scenario type chosen by `stratified_scenarios`; the draw is made either way, so the rest of the
    log's random stream does not depend on it."""
    (out, split, idx, seed, width, height, num_frames, all_cameras, lidar_cfg, overwrite, jpeg_q) = args[:11]
    forced = args[11] if len(args) > 11 else None
    t_start = time.time()
    world = _world_cache(seed)
    ss = np.random.SeedSequence([seed, SPLIT_IDS.get(split, 9), idx])
    rng = np.random.default_rng(ss.spawn(1)[0])
    log_name = _log_name(rng, SPLIT_IDS.get(split, 9), idx)
    scenario = SCENARIOS[int(rng.choice(len(SCENARIOS), p=np.asarray(SCENARIO_WEIGHTS) / sum(SCENARIO_WEIGHTS)))]
    if forced is not None:
        if forced not in SCENARIOS:
            raise ValueError(f"scenario {forced!r}: expected one of {SCENARIOS}")
        scenario = forced
    ep, snaps, tries, rejects = simulate(world, ss.spawn(2)[1], scenario, num_frames)
    for sn in snaps:
        sn["t0"] = ep.t0
    route = [str(r) for r in ep.final_route()]
    route_int = [int(r) for r in route]
    rig = CameraRig(width, height)
    cams_rendered = CAMERA_NAMES if all_cameras else RENDERED_CAMERAS
    renderer = _renderer_cache(width, height, tuple(cams_rendered))
    painter = _painter_cache(seed)
    lidar = Lidar(**lidar_cfg)
    sensor_root = Path(out) / "sensor_blobs" / split
    log_token = "%016x" % int(rng.integers(0, 2 ** 63))
    t0_us = 1_620_000_000_000_000 + int(rng.integers(0, 10 ** 9)) * 1000
    plain = _plain_image(width, height)
    frames, meta_frames = [], []
    for k, sn in enumerate(snaps):
        token = "%016x" % int(rng.integers(0, 2 ** 63))
        ex, eh = sn["ego_xy"], sn["ego_heading"]
        gxy = ex + world.origin
        # dynamics in the ego frame (rear axle): vx, vy = 0, ax, ay = v^2 kappa
        v, a = sn["ego_v"], sn["ego_a"]
        dyn = (v, 0.0, a, v * v * sn["ego_curv"])
        # annotations
        gt_boxes, names, vels, tracks = [], [], [], []
        for o in sn["objects"]:
            b = o["box"]
            d = b[:2] - ex
            if np.hypot(*d) > ANN_RADIUS:
                continue
            x, y = geo.rotate_to_ego_frame(d, eh, xp=np)
            vv = o["velocity"]
            gt_boxes.append([x, y, o["height"] / 2, b[3], b[4], o["height"], math.remainder(b[2] - eh, 2 * math.pi)])
            vels.append([*geo.rotate_to_ego_frame(np.asarray(vv[:2], float), eh, xp=np), 0.0])
            names.append(o["kind"])
            tracks.append(o["track"])
        anns = dict(gt_boxes=np.asarray(gt_boxes, float).reshape(-1, 7), gt_names=np.asarray(names, dtype=str),
                    gt_velocity_3d=np.asarray(vels, float).reshape(-1, 3),
                    instance_tokens=["%016x" % int(rng.integers(0, 2 ** 63)) for _ in names],
                    track_tokens=tracks)
        # driving command from the route centreline
        elems = route_elements(world, route_int, sn["ego_element"])
        cl = np.concatenate([world.element_path(e).xy for e in elems]) + world.origin
        cmd = driving_command_from_centerline(cl, (gxy[0], gxy[1], eh))
        lights = [(cid, st == 2) for cid, st in sorted(sn["lights"].items())]
        # sensors
        boxes = _ego_frame_boxes(sn, world, ex, eh)
        tex = painter.texture(ex, eh)
        cams = {}
        for name in CAMERA_NAMES:
            rel = W.sensor_path(log_name, name, token)
            img = renderer.render(name, tex, boxes) if name in cams_rendered else plain
            W.write_jpeg(sensor_root / rel, img, quality=jpeg_q, overwrite=overwrite)
            cams[name] = dict(data_path=rel, **rig.calibration(name))
        ego_box = dict(center=(EGO_REAR_TO_CENTER, 0.0, 0.0), yaw=0.0, l=EGO_LENGTH, w=EGO_WIDTH, h=EGO_HEIGHT)
        lrng = np.random.default_rng(np.random.SeedSequence([seed, SPLIT_IDS.get(split, 9), idx, k, 7]))
        pts = lidar.scan(boxes, lrng, ego_box=ego_box)
        lrel = W.sensor_path(log_name, "MergedPointCloud", token)
        W.write_pcd(sensor_root / lrel, pts, overwrite=overwrite)
        fr = W.make_frame(token=token, timestamp=t0_us + k * 500_000, log_name=log_name,
                          ego_pose=(gxy[0], gxy[1], eh), ego_dynamic_state=dyn, roadblock_ids=route,
                          traffic_lights=lights, driving_command=cmd, cams=cams, lidar_path=lrel, anns=anns,
                          frame_idx=k, map_location=LOCATION, log_token=log_token,
                          scene_name=f"scene-{idx:04d}", scene_token=log_token, vehicle_name="veh-synthetic",
                          angular_velocity=(0.0, 0.0, v * sn["ego_curv"]))
        frames.append(fr)
        meta_frames.append(dict(token=token, tags=sn.get("tags", []), limit=sn["ego_limit"],
                                lane_change=sn["ego_lane_change"], lc_reason=sn["lc_reason"],
                                element=int(sn["ego_element"]),
                                turn=int(world.connectors[sn["ego_element"]].turn)
                                if sn["ego_element"] in world.connectors else -1,
                                curvature=float(sn["ego_curv"]), speed=float(v)))
    W.link_frames(frames)
    W.write_log(out, split, log_name, frames, overwrite=overwrite)
    meta = dict(log_name=log_name, split=split, scenario=scenario, tries=tries, rejects=rejects,
                rerouted=bool(ep.rerouted), frames=meta_frames, seconds=time.time() - t_start)
    mp_ = Path(out) / "synthetic_meta" / split / f"{log_name}.json"
    mp_.parent.mkdir(parents=True, exist_ok=True)
    mp_.write_text(json.dumps({k: v for k, v in meta.items() if k != "seconds"}, indent=1, sort_keys=True))
    return meta


_CACHE = {}


def _world_cache(seed):
    if ("world", seed) not in _CACHE:
        _CACHE[("world", seed)] = WorldMap(seed)
    return _CACHE[("world", seed)]


def _painter_cache(seed):
    if ("painter", seed) not in _CACHE:
        _CACHE[("painter", seed)] = GroundPainter(_world_cache(seed))
    return _CACHE[("painter", seed)]


def _renderer_cache(w, h, names):
    key = ("renderer", w, h, names)
    if key not in _CACHE:
        _CACHE[key] = CameraRenderer(CameraRig(w, h), names)
    return _CACHE[key]


# --------------------------------------------------------------------------------------------------
# Dataset
# --------------------------------------------------------------------------------------------------


def estimate_size_mb(n_logs, num_frames, width, height, all_cameras, lidar_cfg) -> float:
    px = width * height
    rendered = 8 if all_cameras else 3
    jpg = rendered * (px * 0.13 + 2000) + (8 - rendered) * (1500 + px * 0.01)
    rays = lidar_cfg["beams"] * lidar_cfg["azimuth_steps"]
    pcd = 24 * rays * 0.8 + 300
    pkl = 7000
    return n_logs * num_frames * (jpg + pcd + pkl) / 1e6


def _finished_log(out: Path, split: str, idx: int, seed: int, scenario=None):
    """The metadata of log `idx` of `split` if a previous run finished it (meta json written last) with
    the same scenario (when one is forced), else None."""
    ss = np.random.SeedSequence([seed, SPLIT_IDS.get(split, 9), idx])
    name = _log_name(np.random.default_rng(ss.spawn(1)[0]), SPLIT_IDS.get(split, 9), idx)
    mp_ = out / "synthetic_meta" / split / f"{name}.json"
    if not (mp_.is_file() and (out / "navsim_logs" / split / f"{name}.pkl").is_file()):
        return None
    meta = json.loads(mp_.read_text())
    if scenario is not None and meta.get("scenario") != scenario:
        return None
    return dict(meta, seconds=0.0)


def _progress(done, total, t0, stream=sys.stderr):
    n = 30
    k = int(n * done / max(total, 1))
    el = time.time() - t0
    eta = el / done * (total - done) if done else 0.0
    stream.write(f"\r[{'#' * k}{'.' * (n - k)}] {done}/{total} logs  {el:5.1f}s  eta {eta:5.1f}s")
    if done == total:
        stream.write("\n")
    stream.flush()


def generate(out, train_logs: int = 20, test_logs: int = 5, seed: int = 0, image_size=(480, 270),
             num_frames: int = 30, workers: int = 2, all_cameras: bool = False, lidar_cfg=None,
             overwrite: bool = False, jpeg_quality: int = 90, train_split: str = "train",
             test_split: str = "test", progress: bool = True, stream=sys.stderr, val_logs: int = 0,
             val_split: str = "val", stratify: tuple = (), resume: bool = False, first_log: int = 0) -> dict:
    """Write a synthetic dataset to `out` (the layout: the docstring of `resad_jax.data.synthetic`). Returns
    {split: [log metadata]}.

    `stratify`: split names whose log scenarios come from `stratified_scenarios` (every scenario type
    in the split) instead of the per-log random draw; the default () keeps the README default's logs
    as they were. `resume`: keep the logs an interrupted run finished (their synthetic_meta file is
    written last) and (re)write the others; the result equals an uninterrupted run. `first_log`: the
    index of each split's first log (its random stream is (seed, split, index)): logs first_log ...
    first_log + n - 1, so a dataset with first_log >= another's log count of a split holds none of that
    one's logs of the split, in the same world (the map is the seed's)."""
    out = Path(out)
    if first_log < 0:
        raise ValueError(f"first_log={first_log}: expected an index >= 0")
    if num_frames < 14:
        raise ValueError(f"num_frames={num_frames}: a NAVSIM scene needs 14 frames (4 history + 10 future)")
    lidar_cfg = {**dict(beams=32, azimuth_steps=360, max_range=80.0, noise_m=0.02), **(lidar_cfg or {})}
    logs_dir = out / "navsim_logs"
    if logs_dir.exists() and any(logs_dir.rglob("*.pkl")) and not (overwrite or resume):
        raise FileExistsError(f"{logs_dir}: already has logs (pass --overwrite to replace them, --resume to "
                              f"finish an interrupted generation)")
    width, height = int(image_size[0]), int(image_size[1])
    n = train_logs + test_logs + val_logs
    est = estimate_size_mb(n, num_frames, width, height, all_cameras, lidar_cfg)
    print(f"synthetic: {train_logs} train + {val_logs} val + {test_logs} test logs x {num_frames} frames, images {width}x{height}, "
          f"seed {seed}: estimated size {est:.0f} MB -> {out}", file=stream)
    world = _world_cache(seed)
    W.write_maps(out / "maps", {LOCATION: map_layers(world)}, overwrite=True)
    unknown = set(stratify) - {train_split, val_split, test_split}
    if unknown:
        raise ValueError(f"stratify: {sorted(unknown)} are not among the splits {train_split, val_split, test_split}")
    jobs, metas = [], []
    # evaluation splits first (a long run has them ready early); the order changes no file
    for split, n in ((test_split, test_logs), (val_split, val_logs), (train_split, train_logs)):
        forced = stratified_scenarios(n, seed, split) if split in stratify else [None] * n
        for i in range(n):
            done = _finished_log(out, split, first_log + i, seed, forced[i]) if resume else None
            if done is not None:
                metas.append(done)
                continue
            jobs.append((str(out), split, first_log + i, seed, width, height, num_frames, all_cameras, lidar_cfg,
                         overwrite or resume, jpeg_quality, forced[i]))
    if resume:
        print(f"synthetic: resuming, {len(metas)} logs already written, {len(jobs)} to go", file=stream)
    t0 = time.time()
    n_kept = len(metas)
    if progress:
        _progress(0, len(jobs), t0, stream)
    if workers > 1 and len(jobs) > 1:
        # fork shares the built world with the workers, but forking a process that has already
        # started JAX's threads can deadlock (e.g. under pytest), so spawn in that case.
        use_fork = "fork" in mp.get_all_start_methods() and "jax" not in sys.modules
        ctx = mp.get_context("fork" if use_fork else "spawn")
        with ctx.Pool(workers) as pool:
            for m in pool.imap_unordered(generate_log, jobs):
                metas.append(m)
                if progress:
                    _progress(len(metas) - n_kept, len(jobs), t0, stream)
    else:
        for j in jobs:
            metas.append(generate_log(j))
            if progress:
                _progress(len(metas) - n_kept, len(jobs), t0, stream)
    by_split = collections.defaultdict(list)
    for m in sorted(metas, key=lambda m: (m["split"], m["log_name"])):
        by_split[m["split"]].append(m)
    # scene filters: every window (4 + 10 frames, stride 1) of every log; all frames have a route
    for split, name in ((train_split, "navtrain"), (test_split, "navtest"), (val_split, "navval")):
        if split == val_split and not val_logs:
            continue
        tokens, logs = [], []
        for m in by_split.get(split, []):
            fr = m["frames"]
            logs.append(m["log_name"])
            tokens += [fr[i]["token"] for i in range(3, len(fr) - 10)]
        W.write_scene_filter(out / "scene_filters" / f"{name}.yaml", tokens=tokens, log_names=logs,
                             frame_interval=1, overwrite=True)
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file()) / 1e6
    print(f"synthetic: wrote {len(metas)} logs in {time.time() - t0:.1f}s ({size:.0f} MB; "
          f"{sum(m['tries'] - 1 for m in metas)} rejected episodes regenerated)", file=stream)
    return dict(by_split)
