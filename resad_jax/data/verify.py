"""`python -m resad_jax.data verify`: check that a NAVSIM-format split is complete and readable.

Checks (each problem is listed with the file and what was expected):
- navsim_logs/<split>/ exists and holds log pickles; every pickle loads (a list of frame dicts);
- the keys NAVSIM reads (and the `anns` / `cams` sub-keys) on a sample of frames of every log;
- scenes per log with the scene filter (default: NAVSIM's SceneFilter with frame_interval 1);
- sensor files: every camera JPEG and the lidar PCD of the chosen frames exist (`--sensor-frames`:
  `current` = the current frame of every scene, what the Transfuser features read; `history` = the
  4 history frames of every scene; `all` = every frame of every log), and a sample is decoded;
- maps: maps/nuplan-maps-v1.0.json, the GeoPackage of every map_location used, and all layers
  NAVSIM needs (gpkg.REQUIRED_TABLES + meta), each decoded once.
Exit status 0 only when nothing is missing or unreadable.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from resad_jax.data.gpkg import REQUIRED_TABLES, get_map, resolve_map_path
from resad_jax.data.navsim import (
    ANNOTATION_KEYS,
    CAMERA_KEYS,
    REQUIRED_FRAME_KEYS,
    SceneFilter,
    SceneLoader,
    read_jpeg,
    read_log,
    read_pcd,
)
from resad_jax.data.scene import CAMERA_NAMES


@dataclasses.dataclass
class VerifyReport:
    data_root: str
    split: str
    num_logs: int = 0
    num_frames: int = 0
    num_scenes: int = 0
    scenes_per_log: dict = dataclasses.field(default_factory=dict)
    log_names: list = dataclasses.field(default_factory=list)
    sensor_files_checked: int = 0
    sensor_files_decoded: int = 0
    maps_checked: list = dataclasses.field(default_factory=list)
    missing_files: list = dataclasses.field(default_factory=list)
    unreadable_files: list = dataclasses.field(default_factory=list)
    missing_keys: list = dataclasses.field(default_factory=list)
    missing_map_layers: list = dataclasses.field(default_factory=list)
    errors: list = dataclasses.field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not (self.missing_files or self.unreadable_files or self.missing_keys or self.missing_map_layers
                    or self.errors or self.num_scenes == 0)

    def problems(self) -> list:
        out = []
        out += [f"missing file: {p}" for p in self.missing_files]
        out += [f"unreadable: {p}" for p in self.unreadable_files]
        out += [f"missing keys: {p}" for p in self.missing_keys]
        out += [f"missing map layer: {p}" for p in self.missing_map_layers]
        out += [f"error: {p}" for p in self.errors]
        if self.num_scenes == 0 and not self.errors:
            out.append("error: the split has no scenes")
        return out

    def _per_log(self) -> str:
        counts = [self.scenes_per_log.get(k, 0) for k in self.log_names] or [0]
        zero = sum(c == 0 for c in counts)
        return (f"  scenes per log: min {min(counts)}, median {int(np.median(counts))}, max {max(counts)}; "
                f"{zero} log(s) without scenes")

    def summary(self, max_lines: int = 50) -> str:
        lines = [
            f"NAVSIM split {self.split!r} under {self.data_root}",
            f"  logs: {self.num_logs}   frames: {self.num_frames}   scenes: {self.num_scenes}",
            self._per_log(),
            f"  sensor files: {self.sensor_files_checked} checked, {self.sensor_files_decoded} decoded",
            f"  maps: {', '.join(self.maps_checked) or '-'}",
        ]
        probs = self.problems()
        lines.append(f"  problems: {len(probs)}" + ("" if probs else "  -> OK"))
        for p in probs[:max_lines]:
            lines.append("    " + p)
        if len(probs) > max_lines:
            lines.append(f"    ... and {len(probs) - max_lines} more")
        return "\n".join(lines)


def _sample(n: int, k: int) -> list:
    if k <= 0 or n == 0:
        return []
    if k >= n:
        return list(range(n))
    return sorted(set(np.linspace(0, n - 1, k).round().astype(int).tolist()))


def _check_keys(frame: dict, where: str, report: VerifyReport) -> None:
    miss = [k for k in REQUIRED_FRAME_KEYS if k not in frame]
    if miss:
        report.missing_keys.append(f"{where}: {miss}")
        return
    anns = frame.get("anns")
    if anns is not None:
        m = [k for k in ANNOTATION_KEYS if k not in anns]
        if m:
            report.missing_keys.append(f"{where}: anns lacks {m}")
    cams = frame["cams"]
    if not isinstance(cams, dict):
        report.missing_keys.append(f"{where}: 'cams' is {type(cams).__name__} (expected a dict)")
        return
    absent = [c for c in CAMERA_NAMES if c not in cams]
    if absent:
        report.missing_keys.append(f"{where}: cams lacks {absent}")
    for name, c in cams.items():
        m = [k for k in CAMERA_KEYS if k not in c]
        if m:
            report.missing_keys.append(f"{where}: cams[{name!r}] lacks {m}")


def verify_split(
    data_root,
    split: str,
    scene_filter: SceneFilter | None = None,
    sample_frames: int = 8,
    decode_frames: int = 2,
    sensor_frames: str = "current",
    maps_root=None,
    map_version: str = "nuplan-maps-v1.0",
) -> VerifyReport:
    """Run all checks on `split` under `data_root`, in order: the logs (`_check_logs`), the scenes
    (`_check_scenes`), the sensor files of the chosen frames (`_sensor_targets`, `_check_sensors`) and
    the maps (`_check_maps`).

    Args: `scene_filter` (default NAVSIM's with frame_interval 1), `sample_frames` (frames per log whose
    keys are checked), `decode_frames` (frames per readable log whose sensor files are decoded),
    `sensor_frames` ('current', 'history' or 'all', see the module docstring), `maps_root` (default
    <data_root>/maps), `map_version`. Returns a `VerifyReport` (`.ok`, `.summary()`). Never raises for bad
    data (only for a bad `sensor_frames`)."""
    data_root = Path(data_root)
    report = VerifyReport(str(data_root), split)
    if sensor_frames not in ("current", "history", "all"):
        raise ValueError(f"sensor_frames={sensor_frames!r} (expected 'current', 'history' or 'all')")
    scene_filter = scene_filter or SceneFilter(frame_interval=1)
    logs_dir = data_root / "navsim_logs" / split
    maps_root = Path(maps_root) if maps_root else data_root / "maps"
    logs = _check_logs(logs_dir, split, sample_frames, report)
    if logs is None:
        return report
    loader = _check_scenes(data_root, split, scene_filter, list(logs), maps_root, map_version, report)
    targets = _sensor_targets(logs, loader, sensor_frames)
    _check_sensors(logs, targets, logs_dir, data_root / "sensor_blobs" / split, decode_frames, report)
    _check_maps(_map_locations(logs), maps_root, map_version, report)
    return report


def _check_logs(logs_dir: Path, split: str, sample_frames: int, report: VerifyReport) -> dict | None:
    """The log pickles of `logs_dir` (navsim_logs/`split`): counts logs and frames, checks the keys of
    `sample_frames` frames per log (`_check_keys`). Returns {log name: [frame dict]} of the readable logs
    (sorted by name), or None when there is nothing to check further (no folder or no pickle; `report`
    says which)."""
    if not logs_dir.is_dir():
        report.missing_files.append(f"{logs_dir} (expected navsim_logs/{split}/*.pkl)")
        return None
    log_paths = sorted(logs_dir.glob("*.pkl"))
    report.num_logs = len(log_paths)
    report.log_names = [p.stem for p in log_paths]
    if not log_paths:
        report.errors.append(f"{logs_dir}: no log pickles (*.pkl)")
        return None
    logs = {}
    for p in log_paths:
        try:
            frames = read_log(p)
        except Exception as e:  # noqa: BLE001 - reported, not raised
            report.unreadable_files.append(str(e))
            continue
        report.num_frames += len(frames)
        for i in _sample(len(frames), sample_frames):
            _check_keys(frames[i], f"{p} frame {i}", report)
        logs[p.stem] = frames
    return logs


def _check_scenes(data_root: Path, split: str, scene_filter: SceneFilter, log_names: list, maps_root: Path,
                  map_version: str, report: VerifyReport) -> SceneLoader | None:
    """The scenes `scene_filter` finds in the readable logs `log_names` (its own `log_names`, if set,
    restricted to those): counts them per log. Returns the `SceneLoader` (its `scene_filter` is the one
    used), or None when it cannot be built; any error goes to `report.errors`."""
    sf = dataclasses.replace(scene_filter, log_names=log_names if scene_filter.log_names is None
                             else [n for n in scene_filter.log_names if n in log_names])
    loader = None
    try:
        loader = SceneLoader(data_root, split, sf, maps_root=maps_root, map_version=map_version, load_map=False)
        report.num_scenes = len(loader.tokens)
        for t in loader.tokens:
            log = loader.log_of(t)
            report.scenes_per_log[log] = report.scenes_per_log.get(log, 0) + 1
    except Exception as e:  # noqa: BLE001
        report.errors.append(f"building scenes: {e}")
    return loader


def _sensor_targets(logs: dict, loader: SceneLoader | None, sensor_frames: str) -> list:
    """The frames whose sensor files are checked, [(log name, frame index)] without repeats: every frame
    of `logs` for `sensor_frames` 'all'; else, per scene of `loader`, its current frame ('current') or
    its history frames ('history'); none when `loader` is None."""
    if sensor_frames == "all":
        return [(log, i) for log, fr in logs.items() for i in range(len(fr))]
    if loader is None:
        return []
    num_history = loader.scene_filter.num_history_frames
    targets, seen = [], set()
    for t in loader.tokens:
        path, start = loader._index[t]
        rng = range(start, start + num_history) if sensor_frames == "history" else [start + num_history - 1]
        for i in rng:
            if (path.stem, i) not in seen:
                seen.add((path.stem, i))
                targets.append((path.stem, i))
    return targets


def _frame_sensor_files(frame: dict, sensor_root: Path, where: str, report: VerifyReport) -> list:
    """The sensor files `frame` names, [(kind 'jpg' or 'pcd', path under `sensor_root`)]: the cameras of
    `CAMERA_NAMES`, then the lidar. A camera without a data_path, or an empty lidar_path, goes to
    `report.missing_keys` (`where`: the log file and frame index)."""
    files = []
    cams = frame.get("cams")
    if isinstance(cams, dict):
        for name in CAMERA_NAMES:
            dp = cams.get(name, {}).get("data_path") if isinstance(cams.get(name), dict) else None
            if dp:
                files.append(("jpg", sensor_root / dp))
            elif name in cams:
                report.missing_keys.append(f"{where}: cams[{name!r}] has no data_path")
    if frame.get("lidar_path"):
        files.append(("pcd", sensor_root / frame["lidar_path"]))
    elif "lidar_path" in frame:
        report.missing_keys.append(f"{where}: lidar_path is empty")
    return files


def _check_sensors(logs: dict, targets: list, logs_dir: Path, sensor_root: Path, decode_frames: int,
                   report: VerifyReport) -> None:
    """Every sensor file of the `targets` frames ([(log name, frame index)] into `logs`) must exist under
    `sensor_root`; those of `decode_frames` x (number of readable logs) evenly spaced targets are decoded
    too. Records what is missing or unreadable in `report`; returns None."""
    decode_idx = set(_sample(len(targets), decode_frames * max(1, len(logs))))
    for k, (log, i) in enumerate(targets):
        f = logs[log][i]
        for kind, fp in _frame_sensor_files(f, sensor_root, f"{logs_dir / (log + '.pkl')} frame {i}", report):
            report.sensor_files_checked += 1
            if not fp.is_file():
                report.missing_files.append(f"{fp} (expected a {'JPEG' if kind == 'jpg' else 'binary PCD'}; "
                                            f"log {log} frame {i} token {f.get('token')})")
                continue
            if k in decode_idx:
                try:
                    read_jpeg(fp) if kind == "jpg" else read_pcd(fp)
                    report.sensor_files_decoded += 1
                except Exception as e:  # noqa: BLE001
                    report.unreadable_files.append(str(e))


def _map_locations(logs: dict) -> list:
    """The sorted `map_location`s of every frame of `logs` (frames without one are skipped)."""
    return sorted({str(f["map_location"]) for frames in logs.values() for f in frames if "map_location" in f})


def _check_maps(locations: list, maps_root: Path, map_version: str, report: VerifyReport) -> None:
    """The GeoPackage of each of `locations` under `maps_root` must resolve (maps/nuplan-maps-v1.0.json)
    and hold the layers NAVSIM reads (`REQUIRED_TABLES`), each decoded once, and its CRS. Records the
    maps checked and the problems in `report`; returns None."""
    for loc in locations:
        try:
            path = resolve_map_path(maps_root, loc, map_version)
        except Exception as e:  # noqa: BLE001
            report.missing_files.append(str(e))
            continue
        report.maps_checked.append(f"{loc} ({path})")
        try:
            m = get_map(path, loc)
            for t in m.missing_layers(REQUIRED_TABLES):
                report.missing_map_layers.append(f"{path}: {t!r} (expected a GeoPackage table listed in gpkg_contents)")
            for t in REQUIRED_TABLES:
                if t in m.tables:
                    m.load_layer(t)
            _ = m.crs
        except Exception as e:  # noqa: BLE001
            report.unreadable_files.append(str(e))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m resad_jax.data", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    v = sub.add_parser("verify", help="check a NAVSIM-format split (non-zero exit when anything is missing)")
    v.add_argument("--data-root", required=True, help="folder with navsim_logs/, sensor_blobs/, maps/")
    v.add_argument("--split", required=True, help="e.g. test, trainval, mini")
    v.add_argument("--maps-root", default=None, help="default: <data-root>/maps")
    v.add_argument("--scene-filter", default=None, help="scene-filter file (yaml / json / token list)")
    v.add_argument("--frame-interval", type=int, default=1)
    v.add_argument("--sample-frames", type=int, default=8, help="frames per log whose keys are checked")
    v.add_argument("--decode-frames", type=int, default=2, help="frames per log whose sensor files are decoded")
    v.add_argument("--sensor-frames", choices=("current", "history", "all"), default="current")
    v.add_argument("--json", default=None, help="also write the report as JSON to this path")
    args = ap.parse_args(argv)
    sf = (SceneFilter.from_file(args.scene_filter, frame_interval=args.frame_interval) if args.scene_filter
          else SceneFilter(frame_interval=args.frame_interval))
    rep = verify_split(args.data_root, args.split, sf, sample_frames=args.sample_frames,
                       decode_frames=args.decode_frames, sensor_frames=args.sensor_frames, maps_root=args.maps_root)
    print(rep.summary())
    if args.json:
        d = dataclasses.asdict(rep)
        d["ok"] = rep.ok
        Path(args.json).write_text(json.dumps(d, indent=2))
    return 0 if rep.ok else 1


if __name__ == "__main__":
    sys.exit(main())
