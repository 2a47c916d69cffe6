"""Score the non-learned baselines (`resad_jax.baselines`) on a split and print their table:

    python -m resad_jax.benchmarks.baselines --data-root data/bench --split test [--version v2] [--bootstrap]

Stand still, constant velocity (with and without the heading held), the logged expert and PDM-Closed,
through the same batched jnp scorer as the model; the per-scene rows are cached beside the dataset
(`--no-cache` recomputes, `--cache-dir` moves the cache). `--bootstrap` adds 95 % bootstrap intervals
of every mean (resampling scenes, whole logs, logs within scenario types) and of the paired
differences. `evaluate.py` prints the same table beside a model's score.
"""

from __future__ import annotations

import argparse
import sys

from resad_jax import baselines as B
from resad_jax import config as config_lib


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m resad_jax.benchmarks.baselines",
                                description="Score the non-learned baselines on a split.")
    p.add_argument("--data-root", required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--config", default="configs/resad_tiny.py", help="for the scoring config and scene filter")
    p.add_argument("--version", choices=("v1", "v2"), default="v1")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--no-cache", action="store_true")
    p.add_argument("--cache-dir", default=None, help="default: <data-root>/baselines_cache")
    p.add_argument("--bootstrap", action="store_true",
                   help="print 95 %% bootstrap intervals (scenes and whole logs) of each mean and of paired differences")
    p.add_argument("--set", action="append", default=[])
    a = p.parse_args(argv)
    config = config_lib.load_config(a.config, a.set)
    res = B.split_baselines(a.data_root, a.split, config, a.version, batch_size=a.batch_size,
                            use_cache=not a.no_cache, progress=True, cache_dir=a.cache_dir)
    took = "cached" if res["cached"] else f"{res['seconds']:.1f} s"
    print(f"baselines on {a.data_root} {a.split} ({res['scenes']} scenes, {a.version}, {took})")
    print(B.format_table(res))
    if a.bootstrap:
        print(B.bootstrap_report(res, a.data_root))
    return 0


if __name__ == "__main__":
    sys.exit(main())
