"""Evaluate a checkpoint: `python evaluate.py --checkpoint runs/tiny --out results/tiny [--k-sweep 1,2,4,8]`.

The command line of `resad_jax.evaluation.evaluate` (see that module's docstring for the outputs):
parses the flags, evaluates, prints the score, the sub-metrics, the K_infer sweep and the baselines.
Exit status 2 (message on stderr) for an incomplete split, an existing output or a missing checkpoint.
"""

import argparse
import sys

from resad_jax import baselines as B
from resad_jax import evaluation


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description="Evaluate a ResAD checkpoint with the jnp PDM scorer.")
    p.add_argument("--checkpoint", required=True, help="an exported checkpoint folder or a training workdir")
    p.add_argument("--data-root", default=None, help="NAVSIM-format dataset root (default: the checkpoint config's)")
    p.add_argument("--split", default=None, help="split name (default: data.test_split)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--k-infer", type=int, default=None, help="candidates per scene (default evaluation.k_infer)")
    p.add_argument("--steps", type=int, default=None, help="DDIM steps (default evaluation.num_steps)")
    p.add_argument("--version", choices=("v1", "v2"), default=None, help="PDMS (v1) or EPDMS (v2)")
    p.add_argument("--k-sweep", default=None, help="comma-separated K_infer values, e.g. 1,2,5,10,20")
    p.add_argument("--render", type=int, default=0, help="write BEV + front-camera pictures for N scenes")
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--max-scenes", type=int, default=0, help="only the first N scenes (needs --allow-incomplete)")
    p.add_argument("--allow-incomplete", action="store_true")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--pick", choices=("ranker", "decoder", "val"), default=None,
                   help="what picks the plan among the candidates: the ranker or the decoder's per-mode score; "
                        "'val' scores both on the val split first and uses the better (default: the "
                        "checkpoint's ranker.pick, set on val by training.choose_pick_on_val)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="an inference-time setting on the checkpoint's config (repeatable): evaluation.*, "
                        "residual.sigma_v / keep_unperturbed_mode0 / sigma_full_speed / sigma_min_scale / "
                        "use_perturbation, diffusion.spacing / clip_sample, ranker.pick, ranker.weight_*")
    p.add_argument("--no-baselines", action="store_true",
                   help="do not score the baselines (stand still, constant velocity, expert, PDM-Closed) beside it")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    sweep = [int(x) for x in args.k_sweep.split(",") if x.strip()] if args.k_sweep else None
    try:
        summary = evaluation.evaluate(args.checkpoint, args.out, data_root=args.data_root, split=args.split,
                                      k_infer=args.k_infer, num_steps=args.steps, version=args.version,
                                      k_sweep=sweep, render=args.render, batch_size=args.batch_size,
                                      max_scenes=args.max_scenes, allow_incomplete=args.allow_incomplete,
                                      overwrite=args.overwrite, seed=args.seed, baselines=not args.no_baselines,
                                      pick=args.pick, overrides=args.set)
    except (evaluation.IncompleteSplitError, FileExistsError, FileNotFoundError, ValueError) as err:
        print(f"evaluate: {err}", file=sys.stderr)
        return 2
    s = summary
    print(f"{s['score_name']} {s['score']:.4f} on {s['split']} ({s['scenes']} scenes, K_infer {s['k_infer']}, "
          f"{s['num_steps']} steps, {s['pick']} pick, P_m {s['p_m']:.4f}){'' if s['complete'] else '  [INCOMPLETE]'}")
    for k, v in s["metrics"].items():
        print(f"  {k:6s} {v:.4f}")
    if "k_sweep" in s:
        print("  K_infer sweep: " + ", ".join(f"{r['k']}: {r['score']:.4f}" for r in s["k_sweep"]))
    if s.get("vocabulary"):
        v = s["vocabulary"]
        print(f"  vocabulary ({v['size']} trajectories ranked beside the K_infer candidates, evaluation.vocabulary): "
              f"picked in {100 * v['picked_share']:.0f} % of the scenes; the same draw's pick among the candidates alone "
              f"{v['score_body_only']:.4f}, among the vocabulary alone {v['score_vocabulary_only']:.4f}; oracle "
              f"{v['oracle_body']:.4f} -> {v['oracle']:.4f}")
    if s.get("ranker_auc"):
        print("  ranker AUC (pass / fail of each sub-metric, first K_infer candidates): " +
              ", ".join(f"{m} {v:.3f}" for m, v in s["ranker_auc"].items()))
    w = s.get("within_scene")
    if w and w.get("scenes"):
        print(f"  within a scene ({w['scenes']} scenes whose candidates span >= {w['min_spread']:.2f}): selection-score "
              f"Spearman {w['spearman']:+.3f}, pick - mean candidate {w['pick_minus_mean']:+.4f}, "
              f"best - pick {w['regret']:.4f}")
        if w.get("heads"):
            print("  within a scene, each ranker head's Spearman with the PDMS: " +
                  ", ".join(f"{m} {v:+.3f}" for m, v in w["heads"].items()))
    r = (w or {}).get("regret_by_metric")
    if r and r.get("scenes"):
        print(f"  best candidate - pick over all {r['scenes']} scenes {r['regret']:.4f}, lost on: " +
              ", ".join(f"{m} {r[m]:+.4f}" for m in ("nc", "dac", "ep", "ttc", "c")))
    if s.get("baselines"):
        key = "pdms" if s["version"] == "v1" else "epdms"
        model_row = dict(s["metrics"], name=f"{s['config_name']} (K_infer {s['k_infer']})")
        model_row[key] = s["score"]
        print(f"same {s['scenes']} scenes, same scorer (baselines cached in {s['baselines']['_cache']}):")
        print(B.format_table({"score_key": key, "version": s["version"]}, model_row,
                             summary={n: s["baselines"][n] for n in B.NAMES}))
    print(f"wrote {args.out}/summary.json, scenes.csv" + (", k_sweep.csv/.png" if sweep else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
