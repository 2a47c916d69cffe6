"""Train ResAD: `python train.py --config configs/resad_tiny.py --workdir runs/tiny`.

Thin entry point: parses flags, builds the config, optionally joins a multi-host run, and calls
`resad_jax.experiment.train_and_evaluate(config, workdir)`. A rerun in the same workdir resumes.
"""

import argparse
import json
import os
import sys


def build_parser():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", required=True, help="a configs/*.py file (get_config()) or a config .json")
    p.add_argument("--workdir", required=True, help="run folder: checkpoints, metrics.jsonl, prnorm.json")
    p.add_argument("--data-root", default=None, help="NAVSIM-format dataset root (overrides data.data_root)")
    p.add_argument("--max-steps", type=int, default=None, help="diffusion-stage steps (overrides training.max_steps)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, repeatable (e.g. --set training.learning_rate=3e-4)")
    p.add_argument("--export", default=None, metavar="DIR", help="export an inference checkpoint here at the end")
    p.add_argument("--overwrite", action="store_true", help="allow --export to replace an existing folder")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    g = p.add_argument_group("multi-host (jax.distributed)")
    g.add_argument("--coordinator-address", default=os.environ.get("RESAD_COORDINATOR_ADDRESS"),
                   help="host:port of process 0 (env RESAD_COORDINATOR_ADDRESS)")
    g.add_argument("--num-processes", type=int, default=_env_int("RESAD_NUM_PROCESSES"),
                   help="total processes (env RESAD_NUM_PROCESSES)")
    g.add_argument("--process-id", type=int, default=_env_int("RESAD_PROCESS_ID"),
                   help="this process's index (env RESAD_PROCESS_ID)")
    g.add_argument("--distributed", action="store_true",
                   help="call jax.distributed.initialize() with auto-detection (SLURM, TPU pods, ...)")
    return p


def _env_int(name):
    v = os.environ.get(name)
    return int(v) if v not in (None, "") else None


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    import jax

    if args.coordinator_address or args.distributed:
        kw = {}
        if args.coordinator_address:
            kw = dict(coordinator_address=args.coordinator_address, num_processes=args.num_processes,
                      process_id=args.process_id)
        jax.distributed.initialize(**kw)
    from resad_jax import config as config_lib
    from resad_jax import experiment

    overrides = list(args.set)
    if args.data_root:
        overrides.append(f"data.data_root={args.data_root}")
    if args.max_steps is not None:
        overrides.append(f"training.max_steps={args.max_steps}")
    try:
        config = config_lib.load_config(args.config, overrides)
    except config_lib.ConfigError as err:
        print(f"train.py: {err}", file=sys.stderr)
        return 2
    if args.print_config:
        print(config_lib.format_tree(config))
        return 0
    if args.export and os.path.exists(args.export) and not args.overwrite:
        print(f"train.py: export folder {args.export} exists; pass --overwrite to replace it", file=sys.stderr)
        return 2
    result = experiment.train_and_evaluate(config, args.workdir, progress=not args.no_progress)
    if args.export and jax.process_index() == 0:
        from resad_jax import checkpoint

        path = checkpoint.export_from_workdir(args.workdir, args.export, overwrite=args.overwrite)
        result["export"] = str(path)
    if jax.process_index() == 0:
        print(json.dumps(result, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
