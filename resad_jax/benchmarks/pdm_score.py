"""Throughput of the jnp PDM scorer (v1 PDMS and v2 EPDMS), PDM-Closed included, compile excluded.

    python -m resad_jax.benchmarks.pdm_score                       # K = 1, 20, 200; v1 and v2; 64 scenes
    python -m resad_jax.benchmarks.pdm_score --k 20 --version v2 --scenes 16 --repeats 2
    python -m resad_jax.benchmarks.pdm_score --scenarios DIR       # other scenario JSON files

The 64 scenes are the public PDM fixture scenarios (`shared/fixtures/pdm_reference/scenarios`,
cycled), stacked into one padded `ScoringScene` batch; the K candidates per scene are the scene's own
candidate trajectories, tiled and perturbed (fixed seed). Every call scores all scenes x K candidates
with `score.score_trajectories` vmapped over the candidates of a scene and `lax.map`-ped over scenes
in chunks of `--chunk` scenes (memory), and it *includes* PDM-Closed (`pdm_closed.pdm_closed_poses`,
run per scene inside the call). v2 runs with a previous frame for every candidate (EC) and the human
filter on (original scenes), i.e. its most expensive configuration.

Printed per (version, K): compile seconds (first call), median wall time of a call over `--repeats`
calls, trajectories scored per second, ms per scene, and the speed-up over the official NAVSIM
scorer measured on this 2-core machine (issues 5 / 6): v1 20-40 ms per trajectory plus 0.14-0.17 s
per scene (metric cache / PDM-Closed); v2 30-50 ms per trajectory (75-85 ms with the human filter;
we use that figure, since the filter is on) plus 0.23-0.37 s per scene. The official throughput at K
candidates per scene is K / (K * t_traj + t_scene); the speed-up is given for the mid figures and as
the [worst, best] range. Target: >= 100x at K = 200, PDM-Closed included. The same script runs
unchanged on a GPU (the device is printed).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np

import jax
import jax.numpy as jnp

from resad_jax.pdm.batch import stack_scenes
from resad_jax.pdm.build import candidate_arrays, scene_from_json
from resad_jax.pdm.score import score_trajectories

OFFICIAL = {  # (t_traj range s, t_scene range s)
    "v1": ((0.020, 0.040), (0.14, 0.17)),
    "v2": ((0.075, 0.085), (0.23, 0.37)),
}


def _fixture_dir() -> Path:
    import os

    cands = []
    if os.environ.get("RESAD_SHARED"):
        cands.append(Path(os.environ["RESAD_SHARED"]))
    repo = Path(__file__).resolve().parents[2]
    cands += [repo.parent / "shared", Path("/work/shared")]
    for c in cands:
        d = c / "fixtures" / "pdm_reference" / "scenarios"
        if d.is_dir():
            return d
    raise SystemExit("pdm_score benchmark: scenario folder not found; pass --scenarios DIR or set RESAD_SHARED")


def build_inputs(scenario_dir: Path, num_scenes: int, k: int, version: str, seed: int = 0):
    """Stacked scenes [S], candidates [S, K, 8, 3], previous [S, K, 8, 3], mask [S, K]."""
    files = sorted(scenario_dir.glob("*.json"))
    if not files:
        raise SystemExit(f"{scenario_dir}: no scenario *.json files")
    rng = np.random.default_rng(seed)
    scenes, trajs, prevs = [], [], []
    cache = {}
    for i in range(num_scenes):
        f = files[i % len(files)]
        if f not in cache:
            cache[f] = (scene_from_json(f, version=version), candidate_arrays(f))
        sc, (_, poses, prev, _) = cache[f]
        idx = rng.integers(0, len(poses), size=k)
        noise = rng.normal(scale=[0.3, 0.15, 0.01], size=(k, 8, 3)) * (np.arange(1, 9) / 8.0)[None, :, None]
        t = poses[idx] + noise.astype(np.float32)
        t[0] = poses[idx[0]]
        scenes.append(sc)
        trajs.append(t)
        prevs.append(prev[idx] + noise.astype(np.float32))
    batch = stack_scenes(scenes)
    return batch, jnp.asarray(np.stack(trajs)), jnp.asarray(np.stack(prevs)), jnp.ones((num_scenes, k), bool)


def make_fn(version: str, chunk: int):
    def one(args):
        sc, t, p, m = args
        if version == "v1":
            out = score_trajectories(sc, t, version="v1")
            return out["pdms"]
        out = score_trajectories(sc, t, version="v2", previous_trajectories=p, previous_mask=m)
        return out["epdms"]

    @jax.jit
    def fn(scenes, trajs, prevs, masks):
        if chunk <= 1:  # a plain scan over the scenes (no vmap)
            return jax.lax.map(one, (scenes, trajs, prevs, masks))
        return jax.lax.map(one, (scenes, trajs, prevs, masks), batch_size=chunk)

    return fn


def official_throughput(version: str, k: int):
    (t0, t1), (s0, s1) = OFFICIAL[version]
    mid = k / (k * 0.5 * (t0 + t1) + 0.5 * (s0 + s1))
    slow = k / (k * t1 + s1)
    fast = k / (k * t0 + s0)
    return mid, slow, fast


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--k", type=int, nargs="+", default=[1, 20, 200], help="candidates per scene")
    ap.add_argument("--version", nargs="+", default=["v1", "v2"], choices=["v1", "v2"])
    ap.add_argument("--scenes", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--chunk", type=int, default=0,
                    help="scenes per vmapped chunk (0: auto by K; 1: a plain scan over the scenes, no vmap)")
    ap.add_argument("--scenarios", type=Path, default=None)
    a = ap.parse_args(argv)
    if len(a.version) > 1:
        # One process per metric version, so that each version's numbers (and memory) are its own.
        # (The stalls once blamed on long runs were the LAPACK deadlock, fixed: pdm/README.md.)
        import subprocess
        import sys

        args = list(argv if argv is not None else sys.argv[1:])
        if "--version" in args:
            i = args.index("--version")
            j = i + 1
            while j < len(args) and not args[j].startswith("--"):
                j += 1
            args = args[:i] + args[j:]
        rc = 0
        for v in a.version:
            rc |= subprocess.call([sys.executable, "-m", "resad_jax.benchmarks.pdm_score", *args, "--version", v])
        raise SystemExit(rc)
    sdir = a.scenarios or _fixture_dir()
    dev = jax.devices()[0]
    print(f"device: {dev.platform} ({dev.device_kind}), {jax.device_count()} device(s); scenes: {a.scenes}; "
          f"scenarios: {sdir}")
    print("PDM-Closed included (run per scene inside every call); compile time excluded from call s / traj/s; "
          "v2 with EC (previous frame) and the human filter")
    hdr = (f"{'ver':>3} {'K':>4} {'chunk':>5} {'compile s':>9} {'call s':>8} {'traj/s':>9} {'ms/scene':>9} "
           f"{'official traj/s':>15} {'speed-up (mid [worst, best])':>30}")
    print(hdr)
    print("-" * len(hdr))
    for version in a.version:
        for k in a.k:
            chunk = a.chunk or max(1, min(a.scenes, 4096 // max(k, 1)))
            inputs = build_inputs(sdir, a.scenes, k, version)
            fn = make_fn(version, chunk)
            t0 = time.perf_counter()
            out = jax.block_until_ready(fn(*inputs))
            compile_s = time.perf_counter() - t0
            if not np.all(np.isfinite(np.asarray(out))):
                raise SystemExit(f"{version} K={k}: non-finite scores")
            times = []
            for _ in range(a.repeats):
                t0 = time.perf_counter()
                jax.block_until_ready(fn(*inputs))
                times.append(time.perf_counter() - t0)
            call = statistics.median(times)
            tps = a.scenes * k / call
            mid, slow, fast = official_throughput(version, k)
            print(f"{version:>3} {k:>4} {chunk:>5} {compile_s:>9.1f} {call:>8.3f} {tps:>9.1f} "
                  f"{1e3 * call / a.scenes:>9.2f} {mid:>15.2f} {tps / mid:>12.0f}x [{tps / slow:.0f}x, {tps / fast:.0f}x]",
                  flush=True)


if __name__ == "__main__":
    main()
