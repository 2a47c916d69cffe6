"""Train-step benchmark: the step alone, the full training loop (data included) and the scoring-cache build.

    python -m resad_jax.benchmarks.train_step [--configs tiny,paper] [--steps 5] [--paper-batch 2]
        [--data-root data/synthetic] [--scenes 64] [--build-scenes 8] [--stages diffusion,ranker,ranker_cached]

For each config, in one run on the default device:
  * scoring-cache build: `--build-scenes` scenes built into a fresh cache in this process (ms per
    scene, wall and CPU of this process) and the same count again with one worker process per core;
  * per stage (diffusion; ranker = the frozen model's K samples scored by the jnp PDM scorer):
    - step alone: the jitted train step on one real batch, --steps calls after the compile call;
    - full loop, warm: what `train_and_evaluate` runs per step (next batch from
      `NavsimSource.train_iterator` -> shard -> step -> read the previous step's metrics) with the
      feature cache and the scoring cache already filled (built first, their build times printed);
    - full loop, cold: the same with empty caches (features from the JPEG / PCD files, scoring
      scenes built on demand; the first pass over the subset fills the feature cache, later ones read it);
    - full loop without a feature cache (`data.cache_dir` "" and `data.feature_cache` off): every
      sample built from the raw files in the loop, on the cores the step uses;
    and the loop's share of the step-alone samples/s;
  * ranker_cached (the tiny config's ranker stage, `training.ranker_source=cached`): a ranker cache
    of the subset (one draw per scene; its build time printed, the candidate program's compile
    included), then the cached ranker step alone on one minibatch against the loop that the
    training runs (`cached_ranker_batch` -> shard -> step -> read the previous step's metrics).
The train split is cut to its first `--scenes` scenes (the caches are built for those). The paper
config's step alone uses a random batch of its shapes (as before), its loop the same data. Compile
times are printed (JAX's persistent compilation cache is on, so a second run loads them).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from pathlib import Path

import jax
import numpy as np

from resad_jax import compile_cache
from resad_jax import config as C
from resad_jax import training as T
from resad_jax.training import state as S
from resad_jax.data import navsim, pipeline, scoring
from resad_jax.data.source import NavsimSource
from resad_jax.model.resad import default_prnorm
from resad_jax.model.resad import example_features
from resad_jax.model.factory import default_model


def _batch(config, batch_size, seed=0):
    d = config.data
    rng = np.random.default_rng(seed)
    f = example_features(config, batch_size, seed)
    t = np.arange(1, config.model.num_poses + 1, dtype=np.float32) * 0.5
    v = f["ego_status"][:, 4:5]
    traj = np.stack([v * t, np.zeros_like(v * t), np.zeros_like(v * t)], -1).astype(np.float32)
    return dict(f, trajectory=traj,
                agent_states=rng.normal(size=(batch_size, d.num_agents, 5)).astype(np.float32),
                agent_labels=rng.random((batch_size, d.num_agents)) < 0.2,
                bev_semantic=rng.integers(0, d.bev_num_classes, (batch_size, d.bev_height, d.bev_width)).astype(np.int32))


def time_train_step(config, batch_size: int, steps: int):
    config = dataclasses.replace(config, data=dataclasses.replace(config.data, batch_size=batch_size),
                                 ranker=dataclasses.replace(config.ranker, enabled=False))
    model = default_model(config)
    mesh = T.make_mesh(1, jax.devices()[:1])
    plan = S.make_step_plan(dataclasses.replace(config, training=dataclasses.replace(config.training, max_steps=1000)), 1)
    t0 = time.perf_counter()
    state, tx = S.create_train_state(config, default_prnorm(config), plan, model)
    t_init = time.perf_counter() - t0
    shard = T.state_sharding(state, mesh)
    state = jax.device_put(state, shard)
    step = T.make_train_step(config, tx, mesh, shard, "diffusion", model)
    batch = T.shard_batch(_batch(config, batch_size), mesh)
    t0 = time.perf_counter()
    state, m = step(state, batch)
    jax.block_until_ready(m)
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(steps):
        state, m = step(state, batch)
    jax.block_until_ready(m)
    dt = (time.perf_counter() - t0) / steps
    n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(state.params))
    return {"step_s": dt, "samples_per_s": batch_size / dt, "compile_s": t_compile, "init_s": t_init,
            "params_m": n_params / 1e6}


def _sub_config(config, batch_size, cache_dir, ranker=True):
    """`config` at `batch_size` with its feature cache in `cache_dir` (None: no feature cache at all,
    every sample built from the raw files in the loop)."""
    data = dataclasses.replace(config.data, batch_size=batch_size, cache_dir=str(cache_dir or ""),
                               feature_cache=cache_dir is not None and config.data.feature_cache)
    return dataclasses.replace(config, data=data, ranker=dataclasses.replace(config.ranker, enabled=ranker))


def _source(config, scenes):
    """A NavsimSource whose train iterator reads only the first `scenes` scenes of the train split.

    The subset must reach the token lists the iterator reads (`train_tokens`, computed at construction
    from the loader), not only the loader: a "warm" loop over 64 cached scenes would otherwise draw
    from the whole split and build most of its samples from the raw files. The split's eval-mode
    loader (`eval_batches`, what a ranker cache is drawn from) gets the same subset.
    """
    src = NavsimSource(config, progress=False)
    ld = src.train_loader
    ld.tokens = ld.tokens[:scenes]  # the benchmark's subset of the train split
    keep = set(ld.tokens)
    src.train_tokens = [t for t in src.train_tokens if t in keep]
    src.ranker_tokens = [t for t in src.ranker_tokens if t in keep]
    src.num_train_samples = len(src.train_tokens)
    src.num_ranker_scenes = len(src.ranker_tokens)
    ev = src.loader(config.data.train_split, train=False)  # what eval_batches (the ranker cache's scenes) reads
    ev.tokens = [t for t in ev.tokens if t in keep]
    return src


def time_scoring_build(config, scenes: int, root) -> dict:
    """ms per scene building ScoringScenes into an empty cache: in-process and with one worker per core."""
    loader = navsim.loader_from_config(config, config.data.train_split)
    toks = loader.tokens[:scenes]
    c0, t0 = time.process_time(), time.perf_counter()
    rep1 = scoring.build_scoring_cache(config, loader=loader, tokens=toks, cache_dir=Path(root) / "seq", workers=0,
                                       progress=False)
    wall1, cpu1 = time.perf_counter() - t0, time.process_time() - c0
    toks2 = loader.tokens[scenes:3 * scenes] or toks
    workers = os.cpu_count() or 1
    t0 = time.perf_counter()
    rep2 = scoring.build_scoring_cache(config, loader=loader, tokens=toks2, cache_dir=Path(root) / "par",
                                       workers=workers, progress=False)
    wall2 = time.perf_counter() - t0
    return {"seq_ms": 1e3 * wall1 / max(rep1.built, 1), "seq_cpu_ms": 1e3 * cpu1 / max(rep1.built, 1),
            "par_ms": 1e3 * wall2 / max(rep2.built, 1), "par_scenes": rep2.built, "workers": rep2.workers}


def _fresh_run(config, stage: str):
    """(model, mesh, sharded fresh train state, optimizer, state sharding) for timing `stage` on one
    device; a ranker stage's state starts at step S1, where its optimizer gate opens."""
    model = default_model(config)
    mesh = T.make_mesh(1, jax.devices()[:1])
    plan = S.make_step_plan(dataclasses.replace(config, training=dataclasses.replace(
        config.training, max_steps=1000, ranker_steps=1000)), 1)
    state, tx = S.create_train_state(config, default_prnorm(config), plan, model)
    shard = T.state_sharding(state, mesh)
    state = jax.device_put(state, shard)
    if stage != "diffusion":
        state = state.replace(step=jax.device_put(np.asarray(plan.diffusion_steps, np.int32), shard.step))
    return model, mesh, state, tx, shard


def time_stage(config, src, stage: str, steps: int) -> dict:
    """Step alone and full loop (from the source's current caches) for one stage; the source decides cold/warm."""
    model, mesh, state, tx, shard = _fresh_run(config, stage)
    step = T.make_train_step(config, tx, mesh, shard, stage, model)
    it = src.train_iterator(config.data.batch_size, 0, 0, 1)
    try:
        return _time_loop(config, it, stage, step, state, mesh, steps)
    finally:
        it.close()  # the look-ahead thread must not write into a cache folder being removed


def _time_loop(config, it, stage, step, state, mesh, steps) -> dict:
    it.set_stage(stage)
    t0 = time.perf_counter()
    first = T.shard_batch(next(it), mesh)
    t_first_batch = time.perf_counter() - t0
    out = _time_alone_and_loop(config, first, lambda i: T.shard_batch(next(it), mesh), step, state, steps)
    return dict(out, first_batch_s=t_first_batch)


def _time_alone_and_loop(config, first, batch_at, step, state, steps) -> dict:
    """The step alone on `first` (after its compile call) for `steps` calls dispatched back to back
    with one sync at the end (no host work between steps: the step's own throughput), then the loop:
    for i = 1 ... steps, `batch_at(i)` (timed as data), the step, the previous step's metrics read (as
    the training loop checks them one step late)."""
    timer = compile_cache.CompileTimer()
    with timer.measure() as comp:
        state, m = step(state, first)
        jax.block_until_ready(m)
    t0 = time.perf_counter()
    for _ in range(steps):  # dispatched back to back, one sync at the end: the step's own throughput
        state, m = step(state, first)
    float(m["loss"])
    alone = (time.perf_counter() - t0) / steps
    t0 = time.perf_counter()
    data_s, prev = 0.0, None
    for i in range(1, steps + 1):
        a = time.perf_counter()
        batch = batch_at(i)
        data_s += time.perf_counter() - a
        state, m = step(state, batch)
        if prev is not None:
            float(prev["loss"])  # the loop checks the previous step's metrics
        prev = m
    float(prev["loss"])
    loop = (time.perf_counter() - t0) / steps
    bs = config.data.batch_size
    return {"alone_sps": bs / alone, "loop_sps": bs / loop, "ratio": alone / loop, "data_ms": 1e3 * data_s / steps,
            "compile_s": comp.seconds}


def time_cached_ranker(config, src, steps: int) -> dict:
    """The cached ranker stage: a ranker cache of `src`'s train scenes (one draw of K_train candidates
    per scene, from the freshly initialised body), then `_time_cached_loop`. Adds the cache's build
    seconds (`cache_build_s`, compiles included) and row count."""
    config = dataclasses.replace(config, training=dataclasses.replace(config.training, ranker_draws=1))
    model, mesh, state, tx, shard = _fresh_run(config, "ranker")
    t0 = time.perf_counter()
    cache = T.build_ranker_cache(config, {"params": state.params, "batch_stats": state.batch_stats}, state.prnorm,
                                 src, model, progress=False)
    build_s = time.perf_counter() - t0
    step = T.make_cached_ranker_device_step(config, tx, mesh, shard, model, cache)
    out = _time_cached_loop(config, cache, step, state, mesh, steps)
    return dict(out, cache_build_s=build_s, cache_rows=len(cache["candidates"]))


def _time_cached_loop(config, cache, step, state, mesh, steps) -> dict:
    """Step alone (minibatch 0, again and again) against the loop of `experiment.train_and_evaluate`'s
    cached ranker stage in one process: minibatch i's rows (`cached_ranker_rows`) -> `step`, which
    gathers them from the cache on the device (`make_cached_ranker_device_step`) -> the previous step's
    metrics read."""
    bs, seed, n = config.data.batch_size, config.training.seed, len(cache["candidates"])
    rows_at = lambda i: T.cached_ranker_rows(n, i, bs, seed)  # noqa: E731
    return _time_alone_and_loop(config, rows_at(0), rows_at, step, state, steps)


def main(argv=None):
    import tempfile

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--configs", default="tiny,paper")
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--tiny-batch", type=int, default=8)
    p.add_argument("--paper-batch", type=int, default=2, help="per-step batch for the paper config (CPU: small)")
    p.add_argument("--data-root", default="data/synthetic")
    p.add_argument("--train-split", default="train", help="split of --data-root the loop reads")
    p.add_argument("--scenes", type=int, default=64, help="the loop's subset of the train split")
    p.add_argument("--build-scenes", type=int, default=8, help="scenes per scoring-build measurement")
    p.add_argument("--stages", default="diffusion,ranker,ranker_cached")
    p.add_argument("--num-workers", type=int, default=None, help="grain workers (default data.num_workers)")
    p.add_argument("--no-loop", action="store_true", help="only the step alone on a random batch (old table)")
    args = p.parse_args(argv)
    root = Path(__file__).resolve().parents[2] / "configs"
    files = {"tiny": root / "resad_tiny.py", "paper": root / "resad_navsim.py"}
    dev = jax.devices()[0]
    load = os.getloadavg() if hasattr(os, "getloadavg") else ("?",)
    print(f"device: {dev.platform} ({dev.device_kind}), {jax.device_count()} device(s), {os.cpu_count()} CPUs, "
          f"load average {load[0]:.1f} at start")
    for name in [c.strip() for c in args.configs.split(",") if c.strip()]:
        sets = [f"data.data_root={args.data_root}", f"data.train_split={args.train_split}"]
        if args.num_workers is not None:
            sets.append(f"data.num_workers={args.num_workers}")
        config = C.load_config(files[name], sets)
        compile_cache.enable(config)
        bs = args.tiny_batch if name == "tiny" else args.paper_batch
        r = time_train_step(config, bs, args.steps)
        print(f"[{name}] batch {bs}, {r['params_m']:.2f}M params, K_train {config.training.num_modes}, "
              f"{config.data.num_workers} grain worker(s)")
        print(f"  step alone (diffusion, random batch): {r['step_s'] * 1e3:.1f} ms = {r['samples_per_s']:.1f} "
              f"samples/s (compile {r['compile_s']:.1f} s)")
        if args.no_loop:
            continue
        with tempfile.TemporaryDirectory(prefix="resad_bench_") as tmp:
            b = time_scoring_build(config, args.build_scenes, Path(tmp) / "build")
            print(f"  scoring-cache build: {b['seq_ms']:.0f} ms/scene in one process (CPU {b['seq_cpu_ms']:.0f} ms), "
                  f"{b['par_ms']:.0f} ms/scene wall with {b['workers']} worker process(es) ({b['par_scenes']} scenes)")
            for stage in [s.strip() for s in args.stages.split(",") if s.strip()]:
                if stage == "ranker_cached":
                    cfg_warm = _sub_config(config, bs, Path(tmp) / "warm")
                    r = time_cached_ranker(cfg_warm, _source(cfg_warm, args.scenes), args.steps)
                    print(f"  ranker_cached: cache of {r['cache_rows']} scene draws built in {r['cache_build_s']:.1f} s "
                          f"(compiles and the scoring scenes included)")
                    print(f"    step alone {r['alone_sps']:.2f} samples/s (compile {r['compile_s']:.1f} s); "
                          f"loop {r['loop_sps']:.2f} samples/s = {100 * r['ratio']:.0f} % of the step "
                          f"(minibatch {r['data_ms']:.1f} ms/step)")
                    continue
                if stage not in ("diffusion", "ranker"):
                    raise SystemExit(f"--stages: unknown stage {stage!r} (diffusion, ranker, ranker_cached)")
                cold_dir, warm_dir = Path(tmp) / f"cold-{stage}", Path(tmp) / "warm"
                cfg_cold = _sub_config(config, bs, cold_dir)
                cfg_warm = _sub_config(config, bs, warm_dir)
                src = _source(cfg_warm, args.scenes)
                t0 = time.perf_counter()
                frep = pipeline.build_cache(cfg_warm, loader=src.train_loader, tokens=src.train_loader.tokens,
                                            verbose=False)
                t_feat = time.perf_counter() - t0
                srep = None
                if stage == "ranker":
                    srep = scoring.build_scoring_cache(cfg_warm, loader=src.train_loader,
                                                       tokens=src.train_loader.tokens, progress=False)
                print(f"  {stage}: warm caches for {len(src.train_loader.tokens)} scenes: features {t_feat:.1f} s "
                      f"({frep.built} built)" + (f", scoring {srep.seconds:.1f} s ({srep.built} built, "
                                                  f"{srep.workers} workers)" if srep else ""))
                w = time_stage(cfg_warm, src, stage, args.steps)
                cold_src = _source(cfg_cold, args.scenes)
                cold_src.scoring.ensure = lambda *a, **k: None  # cold: scoring scenes built on demand
                c = time_stage(cfg_cold, cold_src, stage, args.steps)
                cfg_none = _sub_config(config, bs, None)
                none_src = _source(cfg_none, args.scenes)
                none_src.scoring.ensure = lambda *a, **k: None
                u = time_stage(cfg_none, none_src, stage, args.steps)
                print(f"    step alone {w['alone_sps']:.2f} samples/s (compile {w['compile_s']:.1f} s); "
                      f"loop warm {w['loop_sps']:.2f} samples/s = {100 * w['ratio']:.0f} % of the step "
                      f"(data {w['data_ms']:.0f} ms/step); loop cold {c['loop_sps']:.2f} samples/s = "
                      f"{100 * c['ratio']:.0f} % (data {c['data_ms']:.0f} ms/step; the first pass fills the "
                      f"feature cache); loop without a feature cache {u['loop_sps']:.2f} samples/s = "
                      f"{100 * u['ratio']:.0f} % (data {u['data_ms']:.0f} ms/step: every sample from the raw files)")


if __name__ == "__main__":
    main()
