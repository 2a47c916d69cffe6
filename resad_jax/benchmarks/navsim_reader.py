"""Reader micro-benchmark: `python -m resad_jax.benchmarks.navsim_reader [--data-root R --split S]`.

Times (CPU, one process, median of repeats; first-call costs listed separately): building the scene
index, `SceneLoader.load`, one LiDAR PCD, one 1920x1080 camera JPEG, the first map layer load and
the four BEV map queries (32 m square) per scene. Default data: shared/fixtures/navsim_mini, else a
toy dataset written to a temporary folder.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from resad_jax.data.gpkg import NuPlanMap
from resad_jax.data.navsim import SceneFilter, SceneLoader
from resad_jax.data.toy import write_toy_dataset


def _median_ms(fn, repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return 1e3 * statistics.median(ts)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data-root", default=None)
    ap.add_argument("--split", default="test")
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args(argv)
    root = args.data_root
    if root is None:
        for c in (Path(__file__).resolve().parents[2] / ".." / "shared", Path("/work/shared")):
            if (c / "fixtures/navsim_mini/dataset").is_dir():
                root = c / "fixtures/navsim_mini/dataset"
                break
    if root is None:
        root = Path(tempfile.mkdtemp()) / "toy"
        write_toy_dataset(root)
    sf = SceneFilter(frame_interval=1)
    t = time.perf_counter()
    loader = SceneLoader(root, args.split, sf)
    t_index = 1e3 * (time.perf_counter() - t)
    tok = loader.tokens[0]
    scene = loader.load(tok)
    m = NuPlanMap(scene.map_api.path)  # fresh, uncached map
    t = time.perf_counter()
    for layer in ("LANE", "INTERSECTION", "WALKWAYS", "LANE_CONNECTOR"):
        m.get_layer(layer)
    t_layers = 1e3 * (time.perf_counter() - t)
    xy = scene.current_frame.ego_pose[:2]
    rows = [
        ("scene index (all logs)", t_index, f"{len(loader)} scenes"),
        ("first load of 4 BEV map layers", t_layers, Path(m.path).parent.parent.name),
        ("SceneLoader.load (cached log)", _median_ms(lambda: loader.load(tok), args.repeats), "14 frames"),
        ("read_pcd (current frame)", _median_ms(scene.current_frame.load_lidar, args.repeats),
         f"{scene.current_frame.load_lidar().shape[1]} points"),
        ("read_jpeg CAM_F0", _median_ms(lambda: scene.current_frame.load_camera("CAM_F0"), args.repeats),
         "x".join(map(str, scene.current_frame.load_camera("CAM_F0").shape))),
        ("4 BEV proximal queries (objects)",
         _median_ms(lambda: m.get_proximal_map_objects(xy, 32.0, ["LANE", "INTERSECTION", "WALKWAYS", "LANE_CONNECTOR"]),
                    args.repeats), "32 m square"),
    ]
    print(f"data: {root} split {args.split}  (CPU, 1 process, median of {args.repeats})")
    print(f"{'operation':40s} {'ms':>10s}  note")
    for name, ms, note in rows:
        print(f"{name:40s} {ms:10.2f}  {note}")


if __name__ == "__main__":
    main()
