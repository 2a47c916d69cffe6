"""Inference latency of `resad.plan` (encode + K-mode DDIM sampling + ranking + pick), compile excluded.

    python -m resad_jax.benchmarks.inference                      # paper config, K = 20 and 200
    python -m resad_jax.benchmarks.inference --config configs/resad_tiny.py --repeats 20
    python -m resad_jax.benchmarks.inference --k 20 --steps 2 --set model.dtype=bfloat16

Prints one row per (K, ranker on/off) for `plan` and for `plan_from_context` (the trajectory head and
ranker on a precomputed context), plus an encoder-only row: compile seconds (first call) and
the median / p90 latency in ms over `--repeats` calls at batch 1 (`jax.block_until_ready`; the
settings are timed round-robin), with the device named. Parameter values do not change the latency, so by default the parameters are
drawn directly from the initialised shapes (`--real-init` runs `resad.init`, which on CPU compiles
for minutes). The paper reports 11.4 ms in total at K = 20 on an RTX 4090, 7.7 ms without the ranker.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import jax
import jax.numpy as jnp

from resad_jax.config import load_config
from resad_jax.model import resad


def _measure(settings, repeats: int):
    """Compiles every setting first, then times them round-robin (so load changes on a shared machine
    hit all settings alike). Returns [(compile_s, median_ms, p90_ms)]."""
    compile_s = []
    for fn in settings:
        t0 = time.perf_counter()
        jax.block_until_ready(fn(0))
        compile_s.append(time.perf_counter() - t0)
    times = [[] for _ in settings]
    for i in range(repeats):
        for fn, ts in zip(settings, times):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(i + 1))
            ts.append((time.perf_counter() - t0) * 1e3)
    out = []
    for c_s, ts in zip(compile_s, times):
        ts.sort()
        out.append((c_s, statistics.median(ts), ts[min(len(ts) - 1, int(round(0.9 * (len(ts) - 1))))]))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/resad_navsim.py")
    ap.add_argument("--k", default="20,200", help="comma-separated K values")
    ap.add_argument("--steps", type=int, default=2)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--real-init", action="store_true", help="initialise with resad.init (slow compile on CPU)")
    ap.add_argument("--no-heads-only", dest="heads_only", action="store_false",
                    help="skip the plan_from_context rows (decoder + ranker on a precomputed context)")
    ap.add_argument("--set", action="append", default=[], help="config override key=value")
    args = ap.parse_args(argv)

    config = load_config(args.config, args.set)
    dev = jax.devices()[0]
    print(f"device: {dev.platform} / {dev.device_kind} (x{jax.device_count()}), config {config.name}, "
          f"batch {args.batch}, DDIM steps {args.steps}, dtype {config.model.dtype}, compile excluded")
    t0 = time.perf_counter()
    variables = resad.init(config, jax.random.key(0)) if args.real_init else resad.placeholder_variables(config)
    print(f"variables ready in {time.perf_counter() - t0:.1f} s; params {resad.param_table(variables)}")
    feats = jax.tree.map(jnp.asarray, resad.example_features(config, args.batch))
    no_ranker_cfg = dataclasses.replace(config, ranker=dataclasses.replace(config.ranker, enabled=False))
    no_ranker = resad.bind(no_ranker_cfg, {k: v for k, v in variables["params"].items() if k != "ranker"},
                           variables["batch_stats"])

    t0 = time.perf_counter()
    context = jax.block_until_ready(resad.encode(variables, feats))
    encode_compile_s = time.perf_counter() - t0
    labels, settings = [("encode only", "-", "-")], [lambda i: resad.encode(variables, feats)]
    for k in [int(x) for x in args.k.split(",") if x]:
        for label, v in (("on", variables), ("off", no_ranker)):
            if label == "on" and not config.ranker.enabled:
                continue
            labels.append(("plan", k, label))
            settings.append(lambda i, v=v, k=k: resad.plan(v, feats, jax.random.key(i), num_modes=k,
                                                           num_steps=args.steps))
            if args.heads_only:
                labels.append(("plan_from_context (heads only)", k, label))
                settings.append(lambda i, v=v, k=k: resad.plan_from_context(v, context, jax.random.key(i),
                                                                            num_modes=k, num_steps=args.steps))
    rows = [lab + res for lab, res in zip(labels, _measure(settings, args.repeats))]
    rows[0] = rows[0][:3] + (encode_compile_s,) + rows[0][4:]  # encode compiled with the context above
    print(f"\n| entry | K | ranker | compile s | median ms | p90 ms |\n|---|---|---|---|---|---|")
    for name, k, r, c_s, med, p90 in rows:
        print(f"| {name} | {k} | {r} | {c_s:.1f} | {med:.1f} | {p90:.1f} |")
    print("\npaper (RTX 4090, K = 20): 11.4 ms total, 7.7 ms without the ranker")


if __name__ == "__main__":
    main()
