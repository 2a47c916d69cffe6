"""CPU time of the ScoringScene build (host, one process): `features.build_scoring_scene` per scene.

    taskset -c 1 python -m resad_jax.benchmarks.scene_build                  # 30 scenes of data/synthetic train
    python -m resad_jax.benchmarks.scene_build --config configs/resad_tiny.py --split val --scenes 50

The scenes are spread evenly over the split (every n-th token). Printed: CPU milliseconds per scene
(`time.process_time`, so a busy machine inflates it less than wall time) for
`scene_to_json_dict` (the map / agent export, `data/features.py`) and for `pdm.build.scene_from_json`
returning jnp (device) arrays or numpy (`as_numpy=True`, what a host-side cache stores), their sum,
and the projection to NAVSIM navtrain (103,288 scenes) on one core and on `--workers` processes.
Pin it to one core (`taskset -c N`) to measure one core. Also printed: the measured padding sizes
(`needs`) and chosen buckets (`sizes`) of the largest scene.
"""

from __future__ import annotations

import argparse
import time

from resad_jax import config as C
from resad_jax.data import features as F
from resad_jax.data import pipeline
from resad_jax.pdm.build import scene_from_json

NAVTRAIN_SCENES = 103_288


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/resad_tiny.py")
    ap.add_argument("--split", default=None, help="default: the config's train split")
    ap.add_argument("--scenes", type=int, default=30)
    ap.add_argument("--workers", type=int, default=16, help="for the navtrain projection only")
    args = ap.parse_args(argv)

    cfg = C.load_config(args.config)
    split = args.split or cfg.data.train_split
    loader = pipeline.make_loader(cfg, split)
    toks = loader.tokens[:: max(1, len(loader.tokens) // args.scenes)][: args.scenes]
    scenes = [loader.load(t) for t in toks]
    scene_from_json(F.scene_to_json_dict(scenes[0]), cfg.scoring)  # imports, first device transfer
    t_json = t_jnp = t_np = 0.0
    biggest = None
    for s in scenes:
        t0 = time.process_time()
        d = F.scene_to_json_dict(s)
        t1 = time.process_time()
        scene_from_json(d, cfg.scoring)
        t2 = time.process_time()
        _, info = scene_from_json(d, cfg.scoring, as_numpy=True, return_info=True)
        t3 = time.process_time()
        t_json, t_jnp, t_np = t_json + t1 - t0, t_jnp + t2 - t1, t_np + t3 - t2
        if biggest is None or sum(info["needs"].values()) > sum(biggest["needs"].values()):
            biggest = info
    n = len(scenes)
    ms = lambda t: t / n * 1e3
    print(f"{n} scenes of {cfg.data.data_root}/{split}, CPU time per scene:")
    print(f"  scene_to_json_dict {ms(t_json):7.1f} ms")
    print(f"  scene_from_json    {ms(t_jnp):7.1f} ms (jnp)   {ms(t_np):7.1f} ms (numpy)")
    total = ms(t_json) + ms(t_np)
    print(f"  build_scoring_scene {ms(t_json) + ms(t_jnp):6.1f} ms (jnp)   {total:7.1f} ms (numpy)")
    hours = total * 1e-3 * NAVTRAIN_SCENES / 3600
    print(f"  navtrain ({NAVTRAIN_SCENES} scenes) at the numpy figure: {hours:.2f} h on one core, "
          f"{hours / args.workers * 60:.1f} min on {args.workers} processes")
    print(f"  largest scene: needs {biggest['needs']}")
    print(f"                 sizes {biggest['sizes']}")


if __name__ == "__main__":
    main()
