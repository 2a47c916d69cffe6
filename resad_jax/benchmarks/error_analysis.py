"""Scene-level error analysis of one evaluated run: where the model loses most against the expert.

    python -m resad_jax.benchmarks.error_analysis --eval results/x --checkpoint runs/x [--worst 10] [--render]

Reads the evaluation's `scenes.csv` (the pick's per-scene sub-scores) and the baselines' per-scene
scores of the same split (`resad_jax.baselines`, cached), ranks scenes by expert score minus model
score, and writes `worst.csv` / `worst.md` in the eval folder: token, log, behaviour label
(`data.synthetic.stats.scene_behaviour` from `synthetic_meta`, "unknown" on real NAVSIM data), the model's
and the expert's score and the failing sub-metric (the first multiplier below 1 -- NC, DAC -- else
the weighted sub-metric the model loses most on against the expert). `--render` plans those scenes
again with the checkpoint and writes `worst/<token>_bev.png` (candidates, pick, ground truth) and
`_front.png` (resad_jax.viz).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from resad_jax import baselines as B
from resad_jax import config as config_lib
from resad_jax import evaluation
from resad_jax.checkpoint import load_for_inference
from resad_jax.data import pipeline
from resad_jax.data.source import NavsimSource
from resad_jax.data.synthetic.stats import scene_behaviour
from resad_jax.model.factory import default_model
from resad_jax.pdm import tables

MULTIPLIERS = ("nc", "dac")
WEIGHTED = {"v1": ("ep", "ttc", "c"), "v2": ("tlc", "ddc", "ep", "ttc", "lk", "hc")}


def behaviour_labels(data_root) -> dict:
    """{token: (log name, scenario, behaviour)} from `<data_root>/synthetic_meta` (empty on real data)."""
    out = {}
    for mp in sorted(Path(data_root).glob("synthetic_meta/*/*.json")):
        m = json.loads(mp.read_text())
        fr = m["frames"]
        for i, f in enumerate(fr):
            beh = scene_behaviour(fr, i) if i + 9 <= len(fr) else "unknown"
            out[f["token"]] = (m["log_name"], m.get("scenario", ""), beh)
    return out


def failing_metric(model: dict, expert: dict, version: str = "v1") -> str:
    for m in MULTIPLIERS:
        if model.get(m, 1.0) < 1.0:
            return m
    gaps = {m: expert.get(m, 1.0) - model.get(m, 1.0) for m in WEIGHTED[version] if m in model}
    if not gaps:
        return ""
    m = max(gaps, key=gaps.get)
    return m if gaps[m] > 0 else "-"


def worst_scenes(eval_dir, baselines: dict, labels: dict, n: int = 10) -> list[dict]:
    """The `n` scenes of `eval_dir/scenes.csv` with the largest expert - model score gap."""
    t = tables.read_csv(Path(eval_dir) / "scenes.csv")
    version = t["version"]
    exp = baselines["scores"]["expert"]
    where = {tok: i for i, tok in enumerate(baselines["tokens"])}
    rows = []
    for r in t["rows"]:
        i = where.get(r["token"])
        if i is None or not np.isfinite(r["score"]):
            continue
        e = {m: float(v[i]) for m, v in exp.items()}
        key = "pdms" if version == "v1" else "epdms"
        log, scen, beh = labels.get(r["token"], ("", "", "unknown"))
        rows.append(dict(token=r["token"], log=log, scenario=scen, behaviour=beh, model=r["score"], expert=e[key],
                         gap=e[key] - r["score"], failing=failing_metric(r, e, version),
                         **{f"model_{m}": r[m] for m in MULTIPLIERS + WEIGHTED[version] if m in r}))
    rows.sort(key=lambda x: (-x["gap"], x["token"]))
    return rows[:n]


def write_worst(eval_dir, rows: list[dict], renders: dict | None = None) -> tuple[Path, Path]:
    eval_dir = Path(eval_dir)
    cols = list(rows[0]) if rows else ["token"]
    csv = eval_dir / "worst.csv"
    csv.write_text(",".join(cols) + "\n" + "".join(
        ",".join(f"{r[c]:.4f}" if isinstance(r[c], float) else str(r[c]) for c in cols) + "\n" for r in rows))
    md = eval_dir / "worst.md"
    lines = ["| # | token | log | behaviour | model | expert | gap | failing | picture |", "|---|---|---|---|---|---|---|---|---|"]
    for k, r in enumerate(rows, 1):
        pic = (renders or {}).get(r["token"], "")
        link = f"[bev]({Path(pic).relative_to(eval_dir)})" if pic else ""
        lines.append(f"| {k} | `{r['token']}` | {r['log']} | {r['behaviour']} | {r['model']:.3f} | {r['expert']:.3f} | "
                     f"{r['gap']:.3f} | {r['failing']} | {link} |")
    md.write_text("\n".join(lines) + "\n")
    return csv, md


class _TokenSubset:
    """A data source view whose eval_batches cover only `tokens` (for re-planning the worst scenes)."""

    def __init__(self, data, tokens):
        self.data, self.tokens = data, list(tokens)

    def __getattr__(self, k):
        return getattr(self.data, k)

    def eval_batches(self, split, batch_size, max_scenes=0, process_index=None, process_count=None):
        loader = self.data.loader(split, train=False)
        pipe = pipeline.make_pipeline(self.data.config, split, train=False, loader=loader, tokens=self.tokens,
                                      batch_size=batch_size)
        for batch in pipe:
            mask = np.asarray(batch["mask"], bool)
            toks = [pipe.tokens[i] if m else None for i, m in zip(np.asarray(batch["index"]), mask)]
            if mask.any():
                batch = dict(batch)
                batch["scoring"] = self.data.stack_scoring(split, toks)
                yield batch, toks, mask


def render_scenes(checkpoint, tokens, folder, split: str, *, data_root=None, k_infer=None, model_factory=None,
                  overwrite: bool = True) -> dict:
    """Re-plans `tokens` with the checkpoint and writes BEV + front pictures; {token: bev path}."""
    config, variables, prnorm, _ = load_for_inference(checkpoint, model_factory)
    if data_root:
        config = config_lib.override(config, "data.data_root", str(data_root))
    model = (model_factory or default_model)(config)
    data = _TokenSubset(NavsimSource(config), tokens)
    k = int(k_infer or config.evaluation.k_infer)
    if config.model.trajectory_head in ("mlp", "ego_mlp"):
        k = 1
    res = evaluation.run_split(config, variables, prnorm, data, split, model=model, num_modes=k,
                               num_steps=config.evaluation.num_steps, version=config.scoring.version,
                               batch_size=config.evaluation.batch_size, keep_candidates=len(tokens))
    written = evaluation._render(Path(folder), res["kept"], data, split, config.scoring.version, overwrite)
    return {t: p for t in tokens for p in written if Path(p).name == f"{t}_bev.png"}


def analyse(eval_dir, *, checkpoint=None, worst: int = 10, render: bool = False, model_factory=None) -> list[dict]:
    """Writes worst.csv / worst.md (and worst/*.png with render) for an evaluation folder."""
    eval_dir = Path(eval_dir)
    s = json.loads((eval_dir / "summary.json").read_text())
    if checkpoint is None:
        checkpoint = s["checkpoint"]
    config, _, _, _ = load_for_inference(checkpoint, model_factory)
    config = config_lib.override(config, "data.data_root", s["data_root"])
    base = B.split_baselines(s["data_root"], s["split"], config, s["version"])
    rows = worst_scenes(eval_dir, base, behaviour_labels(s["data_root"]), worst)
    renders = None
    if render and rows:
        renders = render_scenes(checkpoint, [r["token"] for r in rows], eval_dir / "worst", s["split"],
                                data_root=s["data_root"], model_factory=model_factory)
    write_worst(eval_dir, rows, renders)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m resad_jax.benchmarks.error_analysis", description=__doc__.split("\n")[0])
    p.add_argument("--eval", required=True, help="an evaluate.py output folder (summary.json, scenes.csv)")
    p.add_argument("--checkpoint", default=None, help="default: the one in summary.json")
    p.add_argument("--worst", type=int, default=10)
    p.add_argument("--render", action="store_true")
    a = p.parse_args(argv)
    rows = analyse(a.eval, checkpoint=a.checkpoint, worst=a.worst, render=a.render)
    for k, r in enumerate(rows, 1):
        print(f"{k:2d} {r['token']} {r['behaviour']:18s} model {r['model']:.3f} expert {r['expert']:.3f} "
              f"failing {r['failing']}")
    print(f"wrote {a.eval}/worst.md, worst.csv")
    return 0


if __name__ == "__main__":
    sys.exit(main())
