"""The command line of the synthetic world (flags: `--help`; the dataset: `resad_jax.data.synthetic`).

    python -m resad_jax.data.synthetic --out data/synthetic --train-logs 20 --test-logs 5 --seed 0 [--stats]
    python -m resad_jax.data.synthetic --preset benchmark --out data/bench [--resume]

Writes the dataset with `generator.generate`; `--preset NAME` writes `<out>/preset.json` beside it (the
options, the wall time). `--stats` / `--stats-only` print `stats.dataset_stats` (and, with `--pdm-scenes`,
the expert's PDM scores).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

from resad_jax.data import synthetic
from resad_jax.data.synthetic.generator import PRESETS, generate


def main(argv=None):
    """Parse `argv` (default: sys.argv[1:]), write the dataset and / or print its statistics; returns None."""
    ap = argparse.ArgumentParser(prog="python -m resad_jax.data.synthetic",
                                 description=synthetic.__doc__.split("\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--preset", choices=sorted(PRESETS), default=None,
                    help="a named dataset (sets logs, seed, image size, stratification; see PRESETS)")
    ap.add_argument("--train-logs", type=int, default=None, help="default 20")
    ap.add_argument("--test-logs", type=int, default=None, help="default 5")
    ap.add_argument("--val-logs", type=int, default=None,
                    help="logs of the validation split (disjoint from train/test; default 0)")
    ap.add_argument("--stratify", default=None,
                    help="comma-separated splits whose logs cover every scenario type (default: none)")
    ap.add_argument("--seed", type=int, default=None, help="default 0")
    ap.add_argument("--image-size", type=int, nargs=2, default=None, metavar=("W", "H"), help="default 480 270")
    ap.add_argument("--full-size", action="store_true", help="1920x1080 images (NAVSIM size)")
    ap.add_argument("--frames-per-log", type=int, default=None, help="default 30")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--all-cameras", action="store_true", help="render all 8 cameras (default: L0, F0, R0)")
    ap.add_argument("--lidar-beams", type=int, default=32)
    ap.add_argument("--lidar-azimuth-steps", type=int, default=360)
    ap.add_argument("--jpeg-quality", type=int, default=90)
    ap.add_argument("--train-split", default="train")
    ap.add_argument("--test-split", default="test")
    ap.add_argument("--val-split", default="val")
    ap.add_argument("--stats", action="store_true", help="print dataset statistics after writing")
    ap.add_argument("--stats-only", action="store_true", help="only print statistics of an existing dataset")
    ap.add_argument("--pdm-scenes", type=int, default=0,
                    help="with --stats: score the expert on this many scenes per split with resad_jax.pdm")
    ap.add_argument("--first-log", type=int, default=None,
                    help="index of each split's first log (default 0): logs of a dataset with the same seed and "
                         "a first log past its count are new logs in the same world")
    ap.add_argument("--overwrite", action="store_true")
    ap.add_argument("--resume", action="store_true", help="finish an interrupted generation (keeps finished logs)")
    a = ap.parse_args(argv)
    base = dict(train_logs=20, val_logs=0, test_logs=5, seed=0, image_size=(480, 270), num_frames=30, stratify=(),
                first_log=0)
    preset = PRESETS[a.preset] if a.preset else {}
    given = dict(train_logs=a.train_logs, val_logs=a.val_logs, test_logs=a.test_logs, seed=a.seed,
                 image_size=tuple(a.image_size) if a.image_size else None, num_frames=a.frames_per_log,
                 stratify=tuple(x.strip() for x in a.stratify.split(",") if x.strip()) if a.stratify is not None
                 else None, first_log=a.first_log)
    clash = [k for k, v in given.items() if v is not None and k in preset and v != preset[k]]
    if clash:
        ap.error(f"--preset {a.preset} fixes {', '.join(clash)}; drop those flags (or the preset)")
    opt = {k: (given[k] if given[k] is not None else preset.get(k, base[k])) for k in base}
    if not a.stats_only:
        size = (1920, 1080) if a.full_size else tuple(opt["image_size"])
        if min(size) < 16:
            ap.error(f"--image-size {size}: both sides must be >= 16 px")
        t0 = time.time()
        generate(a.out, opt["train_logs"], opt["test_logs"], opt["seed"], size, opt["num_frames"], a.workers,
                 a.all_cameras, dict(beams=a.lidar_beams, azimuth_steps=a.lidar_azimuth_steps), a.overwrite,
                 a.jpeg_quality, a.train_split, a.test_split, val_logs=opt["val_logs"], val_split=a.val_split,
                 stratify=opt["stratify"], resume=a.resume, first_log=opt["first_log"])
        if a.preset:
            info = dict(preset=a.preset, **{k: list(v) if isinstance(v, tuple) else v for k, v in opt.items()},
                        workers=a.workers, wall_s=round(time.time() - t0, 1), cpu_count=os.cpu_count())
            (Path(a.out) / "preset.json").write_text(json.dumps(info, indent=1) + "\n")
    if a.stats or a.stats_only:
        # imported here, after `generate` forked its workers: the statistics load jax
        from resad_jax.data.synthetic.stats import dataset_stats, expert_pdm_scores, format_stats

        st = dataset_stats(a.out, (a.train_split, a.val_split, a.test_split))  # a split without logs is skipped
        if a.pdm_scenes > 0:
            for split in st:
                st[split]["pdm"] = expert_pdm_scores(a.out, split, a.pdm_scenes)
        print(format_stats(st))


if __name__ == "__main__":
    main()
