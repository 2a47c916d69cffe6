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
    """Run all checks; returns a `VerifyReport` (`.ok`, `.summary()`). Never raises for bad data."""
    data_root = Path(data_root)
    report = VerifyReport(str(data_root), split)
    if sensor_frames not in ("current", "history", "all"):
        raise ValueError(f"sensor_frames={sensor_frames!r} (expected 'current', 'history' or 'all')")
    scene_filter = scene_filter or SceneFilter(frame_interval=1)
    logs_dir = data_root / "navsim_logs" / split
    sensor_root = data_root / "sensor_blobs" / split
    maps_root = Path(maps_root) if maps_root else data_root / "maps"
    if not logs_dir.is_dir():
        report.missing_files.append(f"{logs_dir} (expected navsim_logs/{split}/*.pkl)")
        return report
    log_paths = sorted(logs_dir.glob("*.pkl"))
    report.num_logs = len(log_paths)
    report.log_names = [p.stem for p in log_paths]
    if not log_paths:
        report.errors.append(f"{logs_dir}: no log pickles (*.pkl)")
        return report
    good_logs = []
    locations = set()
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
        for f in frames:
            if "map_location" in f:
                locations.add(str(f["map_location"]))
        good_logs.append(p.stem)
        logs[p.stem] = frames
    # scenes
    sf = dataclasses.replace(scene_filter, log_names=good_logs if scene_filter.log_names is None
                             else [n for n in scene_filter.log_names if n in good_logs])
    loader = None
    try:
        loader = SceneLoader(data_root, split, sf, maps_root=maps_root, map_version=map_version, load_map=False)
        report.num_scenes = len(loader.tokens)
        for t in loader.tokens:
            log = loader.log_of(t)
            report.scenes_per_log[log] = report.scenes_per_log.get(log, 0) + 1
    except Exception as e:  # noqa: BLE001
        report.errors.append(f"building scenes: {e}")
    # sensors: which frames
    targets = []  # (log, frame index)
    if sensor_frames == "all":
        targets = [(log, i) for log, fr in logs.items() for i in range(len(fr))]
    elif loader is not None:
        seen = set()
        for t in loader.tokens:
            path, start = loader._index[t]
            rng = range(start, start + sf.num_history_frames) if sensor_frames == "history" else [
                start + sf.num_history_frames - 1]
            for i in rng:
                if (path.stem, i) not in seen:
                    seen.add((path.stem, i))
                    targets.append((path.stem, i))
    decode_idx = set(_sample(len(targets), decode_frames * max(1, len(logs))))
    for k, (log, i) in enumerate(targets):
        f = logs[log][i]
        files = []
        if isinstance(f.get("cams"), dict):
            for name in CAMERA_NAMES:
                dp = f["cams"].get(name, {}).get("data_path") if isinstance(f["cams"].get(name), dict) else None
                if dp:
                    files.append(("jpg", sensor_root / dp))
                elif name in f["cams"]:
                    report.missing_keys.append(f"{logs_dir / (log + '.pkl')} frame {i}: cams[{name!r}] has no data_path")
        if f.get("lidar_path"):
            files.append(("pcd", sensor_root / f["lidar_path"]))
        elif "lidar_path" in f:
            report.missing_keys.append(f"{logs_dir / (log + '.pkl')} frame {i}: lidar_path is empty")
        for kind, fp in files:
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
    # maps
    for loc in sorted(locations):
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
    return report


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
