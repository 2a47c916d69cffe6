"""Analysis: how the synthetic world's logged expert scores on the project's PDM scorer (v1).

    python -m resad_jax.benchmarks.synthetic_expert_pdm [--train-logs 20] [--test-logs 5] [--seed 0] \\
        [--scenes 80] [--out DIR] [--rows rows.json]

Generates the dataset with the default world arguments but tiny sensors (16x16 images, a sparse
LiDAR: the trajectories, agents and map do not depend on them), reads it back through the NAVSIM
reader (`SceneLoader` -> `features.build_scoring_scene`), scores the logged future of `--scenes`
evenly spaced scenes per split with `resad_jax.pdm.score` (v1, PDM-Closed as EP reference) and prints
the share of scenes with PDMS >= 0.9, the sub-score failure breakdown per scene behaviour (NC, DAC,
TTC, C < 1; low EP = fails 0.9 only through EP), and the constant-velocity residual statistics.
The same arguments give the same scenes, so numbers before / after an expert change compare.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time

from resad_jax.data import synthetic as syn
from resad_jax.data.synthetic import stats as synthetic_stats


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--train-logs", type=int, default=20)
    ap.add_argument("--test-logs", type=int, default=5)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenes", type=int, default=80, help="scenes scored per split (evenly spaced)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=None, help="dataset folder (default: a temporary one)")
    ap.add_argument("--reuse", action="store_true", help="score an existing --out without generating")
    ap.add_argument("--rows", default=None, help="write the per-scene scores to this JSON file")
    a = ap.parse_args(argv)

    tmp = None
    out = a.out
    if out is None:
        tmp = tempfile.TemporaryDirectory(prefix="syn_pdm_")
        out = tmp.name
    t0 = time.time()
    if not a.reuse:
        syn.generate(out, a.train_logs, a.test_logs, a.seed, (16, 16), a.frames, a.workers,
                     lidar_cfg=dict(beams=2, azimuth_steps=16), overwrite=True, progress=False)
    t_gen = time.time() - t0
    st = synthetic_stats.dataset_stats(out)
    t1 = time.time()
    rows = {}
    for split in st:
        st[split]["pdm"] = synthetic_stats.expert_pdm_scores(out, split, a.scenes, rows_out=True)
        rows[split] = st[split]["pdm"].pop("rows", [])
    print(synthetic_stats.format_stats(st))
    print(f"(generation {t_gen:.1f} s, scoring {time.time() - t1:.1f} s incl. compile)")
    if a.rows:
        with open(a.rows, "w") as f:
            json.dump(rows, f, indent=1)
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
