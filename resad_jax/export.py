"""Export an inference checkpoint from a training workdir (the command line of `checkpoint.export_from_workdir`):

    python -m resad_jax.export --workdir W --out E [--latest] [--overwrite]

`--latest` exports the latest train state instead of the best by validation score; an existing `E`
is refused unless `--overwrite`. Exit status 2 (message on stderr) when the export folder exists, the
workdir holds no checkpoint, or the checkpoint does not match its config. `train.py --export E` does
the same at the end of training. The old form `python -m resad_jax.checkpoint export ...` still works
for one release (a leading `export` is accepted here too).
"""

from __future__ import annotations

import argparse
import sys

from resad_jax import checkpoint


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m resad_jax.export",
                                description="Export an inference checkpoint from a training workdir.")
    p.add_argument("--workdir", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--latest", action="store_true", help="the latest checkpoint instead of the best")
    p.add_argument("--overwrite", action="store_true")
    return p


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["export"]:  # `python -m resad_jax.checkpoint export ...` (the old sub-command)
        argv = argv[1:]
    args = build_parser().parse_args(argv)
    try:
        path = checkpoint.export_from_workdir(args.workdir, args.out, best=False if args.latest else None,
                                              overwrite=args.overwrite)
    except (FileExistsError, FileNotFoundError, checkpoint.CheckpointMismatchError) as err:
        print(f"export: {err}", file=sys.stderr)
        return 2
    print(f"exported {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
