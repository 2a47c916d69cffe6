"""Throughput of the whole feature pipeline (read logs, decode JPEGs / PCDs, features, targets, batch).

    python -m resad_jax.benchmarks.pipeline [--data-root R --split S] [--batches 6] [--batch-size 8]

Data: `--data-root` (a NAVSIM-format root), else the shared navsim_mini fixture (1920x1080 JPEGs, as
NAVSIM), else a toy dataset with 1920x1080 cameras written to a temporary folder. Configs: the paper's
(configs/resad_navsim.py: 256x1024 camera, 256x256 LiDAR, 128x256 BEV) and the tiny one
(configs/resad_tiny.py). For 0 (in-process), 1 and 2 grain workers it times `--batches` batches after
one warm-up batch (worker start-up excluded; prefetch 1 batch, `--threads` read threads per process,
default 1) and prints samples/s; a last row per config reads the
same samples back from the on-disk feature cache. In-process rows also report samples per CPU-second
of the process (a per-core rate that does not depend on what else loads the machine). Also prints
per-stage milliseconds of one sample.
Runs on the CPU; the table states the host's CPU count and load average (other processes share it).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

# Not resad_jax.data.pipeline: it loads jax, and main sets JAX_PLATFORMS first (see the lazy imports)
from resad_jax.data import features as F
from resad_jax.data import toy
from resad_jax.data.navsim import SceneFilter, SceneLoader


def _dataset(args):
    if args.data_root:
        return SceneLoader(args.data_root, args.split, SceneFilter(frame_interval=1)), args.data_root
    for c in (os.environ.get("RESAD_SHARED", ""), str(Path(__file__).resolve().parents[3] / "shared"), "/work/shared"):
        root = Path(c) / "fixtures" / "navsim_mini" / "dataset" if c else None
        if root is not None and (root / "navsim_logs" / "test").is_dir():
            return SceneLoader(root, "test", SceneFilter(frame_interval=1)), str(root)
    root = Path(tempfile.mkdtemp(prefix="resad_bench_"))
    logs = [(f"2021.06.0{i}.10.00.00_veh-3{i}_00001_00100", 20, {"seed": i}) for i in range(1, 3)]
    toy.write_toy_dataset(root, logs=logs, full_size_log=0)
    toy.write_toy_dataset(root, logs=logs[1:], full_size_log=0, overwrite=True)
    return SceneLoader(root, "test", SceneFilter(frame_interval=1)), str(root) + " (toy)"


def _stages(loader, data_cfg):
    """ms per stage for one sample (in-process, median of the first scenes)."""
    import numpy as np

    out = {"load scene": [], "decode 3 JPEGs": [], "camera resize": [], "lidar read+hist": [], "targets": []}
    for tok in loader.tokens[:5]:
        t = time.perf_counter()
        scene = loader.load(tok)
        out["load scene"].append(time.perf_counter() - t)
        fr = scene.current_frame
        t = time.perf_counter()
        imgs = [F.read_camera_rgb(fr, n) for n in ("CAM_L0", "CAM_F0", "CAM_R0")]
        out["decode 3 JPEGs"].append(time.perf_counter() - t)
        t = time.perf_counter()
        F.camera_feature_u8(*[i[0] for i in imgs], height=data_cfg.camera_height, width=data_cfg.camera_width)
        out["camera resize"].append(time.perf_counter() - t)
        t = time.perf_counter()
        F.lidar_bev_counts(fr.load_lidar()[:3].T, data_cfg.lidar_resolution, data_cfg.lidar_range_m)
        out["lidar read+hist"].append(time.perf_counter() - t)
        t = time.perf_counter()
        F.build_targets(scene, data_cfg)
        out["targets"].append(time.perf_counter() - t)
    return {k: 1000 * float(np.median(v)) for k, v in out.items()}


def _throughput(cfg, loader, workers, batches, batch_size, cache_dir=None, threads=1):
    import gc

    from resad_jax.data import pipeline as P

    pipe = P.make_pipeline(cfg, "test", train=True, loader=loader, batch_size=batch_size, num_workers=workers,
                           process_index=0, process_count=1, cache_dir=cache_dir, seed=0,
                           prefetch_buffer_size=1, read_threads=threads)
    it = iter(pipe)
    next(it)  # warm-up: worker start-up, first map load
    t, c = time.perf_counter(), time.process_time()
    for _ in range(batches):
        next(it)
    dt, dc = time.perf_counter() - t, time.process_time() - c
    it.close()  # stop workers / prefetch threads now, not at interpreter exit
    del it
    gc.collect()
    n = batches * batch_size
    # CPU time of this process only: meaningful per core for the in-process rows.
    return n / dt, (n / dc if workers == 0 and dc > 0 else float("nan"))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data-root", default="")
    ap.add_argument("--split", default="test")
    ap.add_argument("--batches", type=int, default=8)
    ap.add_argument("--threads", type=int, default=1, help="grain read threads per process")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--workers", default="0,1,2")
    ap.add_argument("--configs", default="paper,tiny")
    args = ap.parse_args(argv)
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # configs/ next to resad_jax/
    from configs import resad_navsim, resad_tiny

    loader, where = _dataset(args)
    cfgs = {"paper": resad_navsim.get_config(), "tiny": resad_tiny.get_config()}
    workers = [int(w) for w in args.workers.split(",") if w != ""]
    print(f"data: {where}: {len(loader.tokens)} scenes; batch {args.batch_size}, {args.batches} timed batches "
          f"after 1 warm-up batch")
    print(f"host: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at start (other processes share the CPUs)")
    rows = []
    for name in [c for c in args.configs.split(",") if c]:
        cfg = cfgs[name]
        d = cfg.data
        st = _stages(loader, d)
        print(f"\n[{name}] camera {d.camera_height}x{d.camera_width}, lidar {d.lidar_resolution}^2, "
              f"bev {d.bev_height}x{d.bev_width}; one sample, ms: " + ", ".join(f"{k} {v:.1f}" for k, v in st.items()))
        for w in workers:
            rows.append((name, f"{w} worker(s)" if w else "in-process",
                         *_throughput(cfg, loader, w, args.batches, args.batch_size, threads=args.threads)))
            print(f"  {rows[-1][1]:>17}: {rows[-1][2]:7.1f} samples/s", flush=True)
        with tempfile.TemporaryDirectory() as cdir:
            from resad_jax.data import pipeline as P

            P.build_cache(cfg, "test", loader=loader, cache_dir=cdir, verbose=False)
            rows.append((name, "cache, in-process",
                         *_throughput(cfg, loader, 0, args.batches, args.batch_size, cdir, threads=args.threads)))
            print(f"  {rows[-1][1]:>17}: {rows[-1][2]:7.1f} samples/s", flush=True)
    print("\n| config | workers | samples/s (wall) | samples/s per core (CPU time, in-process) |\n|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]:.1f} | {'' if r[3] != r[3] else f'{r[3]:.1f}'} |")
    print(f"\nload average at end: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
