"""Per-scene time of the jnp PDM-Closed reference planner (`resad_jax.pdm.pdm_closed.pdm_closed`),
compile excluded.

    python -m resad_jax.benchmarks.pdm_closed                    # v1 and v2, 12 public scenes
    python -m resad_jax.benchmarks.pdm_closed --version v2 --scenes 24 --repeats 5
    python -m resad_jax.benchmarks.pdm_closed --batch-mode vmap  # vmapped batch also on CPU
    python -m resad_jax.benchmarks.pdm_closed --scenarios DIR    # other scenario JSON files

Scenes: the public PDM fixture scenarios (`shared/fixtures/pdm_reference/scenarios`, cycled to
`--scenes`), built with the version's `scene_from_json`. Two ways of running them, each jitted once
(the compile time of the first call is printed separately):

* single: one call per scene of `jit(pdm_closed)` (the time includes the dispatch of each call);
* batch: one call of `jit(vmap(pdm_closed))` over all scenes stacked into one padded
  `ScoringScene` (how `score.score_trajectories` meets it when vmapped over scenes), per scene.

Printed per (version, mode): compile s, median / min ms per scene over `--repeats` runs, and the
device. On CPU the vmapped batch runs the scenes one after the other inside one program
(`pdm_closed.BATCH_MODE = "auto"`); `--batch-mode vmap` forces a real vmap for comparison.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import jax

from resad_jax.pdm import pdm_closed as pc
from resad_jax.pdm.batch import stack_scenes
from resad_jax.pdm.build import scene_from_json


def _scenario_files(directory: Path):
    d = directory / "scenarios" if (directory / "scenarios").is_dir() else directory
    files = sorted(d.glob("*.json"))
    if not files:
        raise SystemExit(f"--scenarios: no scenario JSON files in {d}")
    return files


def _find_default_dir() -> Path:
    """The public fixtures: $RESAD_SHARED, <repo>/../shared or /work/shared."""
    repo = Path(__file__).resolve().parents[2]
    cands = [Path(os.environ["RESAD_SHARED"])] if os.environ.get("RESAD_SHARED") else []
    cands += [repo.parent / "shared", Path("/work/shared")]
    for c in cands:
        d = c / "fixtures" / "pdm_reference"
        if d.is_dir():
            return d
    raise SystemExit("no PDM fixtures found (set RESAD_SHARED or pass --scenarios DIR)")


def _time(fn, args_list, repeats):
    """Runs fn over args_list `repeats` times; returns per-call seconds (list, one per repeat)."""
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for a in args_list:
            jax.block_until_ready(fn(*a))
        out.append((time.perf_counter() - t0) / len(args_list))
    return out


def run(version: str, files, num_scenes: int, repeats: int, modes):
    scenes = [scene_from_json(files[i % len(files)], version=version) for i in range(num_scenes)]
    rows = []
    if "single" in modes:
        f = jax.jit(lambda s: pc.pdm_closed(s, version)["poses"])
        t0 = time.perf_counter()
        jax.block_until_ready(f(scenes[0]))
        compile_s = time.perf_counter() - t0
        ts = _time(f, [(s,) for s in scenes], repeats)
        rows.append((version, "single", 1, compile_s, ts))
    if "batch" in modes:
        batch = stack_scenes(scenes)
        f = jax.jit(jax.vmap(lambda s: pc.pdm_closed(s, version)["poses"]))
        t0 = time.perf_counter()
        jax.block_until_ready(f(batch))
        compile_s = time.perf_counter() - t0
        ts = [t / num_scenes for t in _time(f, [(batch,)], repeats)]
        rows.append((version, f"batch ({pc._batch_mode()})", num_scenes, compile_s, ts))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--version", choices=("v1", "v2", "both"), default="both")
    ap.add_argument("--scenes", type=int, default=12)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--modes", default="single,batch", help="comma list of single, batch")
    ap.add_argument("--batch-mode", choices=("auto", "map", "vmap"), default="auto",
                    help="pdm_closed.BATCH_MODE for the batch mode")
    ap.add_argument("--scenarios", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.scenes < 1 or args.repeats < 1:
        raise SystemExit("--scenes and --repeats must be >= 1")

    pc.BATCH_MODE = args.batch_mode
    files = _scenario_files(args.scenarios if args.scenarios else _find_default_dir())
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    bad = [m for m in modes if m not in ("single", "batch")]
    if bad:
        raise SystemExit(f"--modes: unknown {bad}; expected single, batch")
    versions = ("v1", "v2") if args.version == "both" else (args.version,)
    dev = jax.devices()[0]
    print(f"PDM-Closed (resad_jax.pdm.pdm_closed), device: {dev.platform} {dev.device_kind} "
          f"({len(jax.devices())} device(s)), {args.scenes} scenes, {args.repeats} repeats, compile excluded")
    print("| ver | mode | scenes / call | compile s | ms / scene (median) | ms / scene (min) |")
    print("|---|---|---|---|---|---|")
    for v in versions:
        for ver, mode, per_call, compile_s, ts in run(v, files, args.scenes, args.repeats, modes):
            print(f"| {ver} | {mode} | {per_call} | {compile_s:.1f} | {statistics.median(ts) * 1e3:.1f} "
                  f"| {min(ts) * 1e3:.1f} |", flush=True)


if __name__ == "__main__":
    main()
