"""Encoder latency: `python -m resad_jax.benchmarks.encoder [--configs tiny,navsim] [--batch 1,8]`.

Times the jitted `TransfuserEncoder.apply` (eval mode) per config and batch size, compile time
excluded (reported separately), median of `--repeats` calls after one warm-up. Prints a table
with the device and the parameter count.
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from resad_jax.config import load_config
from resad_jax.model import encoder as E

CONFIGS = {"tiny": "configs/resad_tiny.py", "navsim": "configs/resad_navsim.py"}


def bench(config_path: str, batch: int, repeats: int) -> dict:
    cfg = load_config(config_path)
    model = E.TransfuserEncoder(cfg)
    feats = E.example_features(cfg, batch)
    variables = jax.jit(model.init)(jax.random.key(0, impl="unsafe_rbg"), feats)
    apply = jax.jit(model.apply)
    t0 = time.perf_counter()
    compiled = apply.lower(variables, feats).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(variables, feats))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(variables, feats))
        times.append(time.perf_counter() - t0)
    return {"params": E.count_params(variables["params"]), "compile_s": compile_s,
            "median_ms": 1e3 * float(np.median(times)), "min_ms": 1e3 * float(np.min(times))}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", default="tiny,navsim", help="comma list of: " + ", ".join(CONFIGS) + " or paths")
    ap.add_argument("--batch", default="1", help="comma list of batch sizes")
    ap.add_argument("--repeats", type=int, default=10)
    args = ap.parse_args(argv)
    dev = jax.devices()[0]
    print(f"device: {dev.platform} {dev.device_kind} (jax {jax.__version__}); jit, eval mode, compile excluded")
    print(f"{'config':<10} {'batch':>5} {'params':>12} {'compile s':>10} {'median ms':>10} {'min ms':>10}")
    for name in args.configs.split(","):
        for b in [int(x) for x in args.batch.split(",")]:
            r = bench(CONFIGS.get(name, name), b, args.repeats)
            print(f"{name:<10} {b:>5} {r['params']:>12,} {r['compile_s']:>10.1f} {r['median_ms']:>10.1f} "
                  f"{r['min_ms']:>10.1f}")


if __name__ == "__main__":
    main()
