"""Benchmark: synthetic dataset generation time (CPU only).

    python -m resad_jax.benchmarks.synthetic_generate [--logs 4] [--frames 30] [--image-size 480 270] [--workers 2]

Prints a table with wall time and CPU seconds (this process + worker processes) per log and per frame,
for the simulation alone and for the full pipeline (simulate + render 3 cameras + LiDAR + write).
On a shared machine, CPU seconds / cores is the meaningful number: wall time grows with contention.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

from resad_jax.data.synthetic import generate
from resad_jax.data.synthetic.sim import SCENARIOS, simulate
from resad_jax.data.synthetic.world import WorldMap


def _cpu():
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--logs", type=int, default=4)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--image-size", type=int, nargs=2, default=(480, 270))
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args(argv)

    rows = []
    w = WorldMap(0)
    c0, t0 = _cpu(), time.time()
    for i in range(a.logs):
        simulate(w, np.random.SeedSequence([0, i]), SCENARIOS[i % len(SCENARIOS)], a.frames)
    rows.append(("simulate only (1 process)", time.time() - t0, _cpu() - c0))
    with tempfile.TemporaryDirectory() as d:
        c0, t0 = _cpu(), time.time()
        generate(d, train_logs=a.logs, test_logs=0, seed=0, image_size=tuple(a.image_size), num_frames=a.frames,
                 workers=a.workers, progress=False)
        rows.append((f"full pipeline ({a.workers} workers)", time.time() - t0, _cpu() - c0))
    print(f"\nsynthetic generation, {a.logs} logs x {a.frames} frames, images {a.image_size[0]}x{a.image_size[1]}, CPU")
    print(f"{'stage':34s} {'wall s':>8s} {'CPU s':>8s} {'CPU s/log':>10s} {'CPU ms/frame':>13s}")
    for name, wall, cpu in rows:
        print(f"{name:34s} {wall:8.1f} {cpu:8.1f} {cpu / a.logs:10.2f} {1000 * cpu / (a.logs * a.frames):13.0f}")


if __name__ == "__main__":
    main()
