"""The benchmark leaderboard: train (or resume) every config x seed, evaluate on test, tabulate.

    python -m resad_jax.benchmarks.leaderboard --data-root data/bench \\
        --configs configs/resad_tiny.py,configs/ego_status_mlp.py --seeds 0,1,2 --out results/leaderboard \\
        [--set key=value ...] [--k-sweep 1,2,4,8,16,32,64] [--versions v1,v2] [--worst 10] [--render]

Per run (config x seed) in `<out>/runs/<config name>_s<seed>/`:
  train/      the training workdir (train.py's: checkpoints, best, metrics.jsonl); the run is
              trained by `experiment.train_and_evaluate` (a rerun resumes an interrupted one)
  train.json  {done, step, seconds (wall, summed over the sessions that trained it)}
  eval_v1/, eval_v2/   evaluate.py's outputs on the test split (best checkpoint by val score): v1
              with the K_infer sweep (pick, P_m, oracle best-of-K) and the worst scenes (worst.md)
  eval_val_v1/  evaluate.py's outputs on the val split (v1, K_infer, no sweep, no baselines): the val
              PDMS and the ranker's per-metric AUC that the table reports beside the test numbers
A run whose train.json says done and whose eval folders hold a summary is skipped, so the table
can be built across several sessions; `--report-only` trains and evaluates nothing and tabulates the
runs that are finished (trained and evaluated in every version), listing the others as missing.
Then, in `<out>`:
  leaderboard.md / .csv   per config: mean and 95 % interval over seeds (t interval; one seed: no
              interval) of PDMS, every v1 sub-metric, P_m, pick - P_m (the selection's gain over a
              random candidate, paired per seed), EPDMS, val PDMS, "val rho in scene" (the selection's
              Spearman correlation with the candidates' PDMS within each val scene,
              `resad_jax.pdm.tables.within_scene_ranking`: ~0 = it picks no better than chance), the
              ranker's AUC per v1 sub-metric on val (`resad_jax.pdm.tables.ranker_auc`; "-" without a ranker), train time and steps; the
              baselines (resad_jax.baselines: same test scenes, same scorer); the worst ten scenes
              of each config's first seed linked
  k_sweep.png  PDMS of the pick, P_m and oracle best-of-K against K_infer, one colour per config
  and, in leaderboard.md, the paired differences between the configs on the same test scenes (v1,
  per-scene scores averaged over each config's seeds; `resad_jax.benchmarks.compare`)
Validation and checkpoint selection read data.val_split only; test is read by evaluation alone.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from resad_jax import baselines as B
from resad_jax import config as config_lib
from resad_jax import evaluation
from resad_jax import experiment
from resad_jax.benchmarks import compare, error_analysis
from resad_jax.viz import _plt

V1 = ("nc", "dac", "ep", "ttc", "c")
VAL_FOLDER = "eval_val_v1"
V2 = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc")
T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228}


def mean_ci(values) -> tuple[float, float]:
    """(mean, half-width of the 95 % t interval) over seeds; half-width NaN for one value."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], np.float64)
    if len(v) == 0:
        return float("nan"), float("nan")
    if len(v) == 1:
        return float(v[0]), float("nan")
    t = T975.get(len(v) - 1, 1.96)
    return float(v.mean()), float(t * v.std(ddof=1) / math.sqrt(len(v)))


def _log(msg):
    print(f"[leaderboard] {msg}", flush=True)


def run_config(path, seed, data_root, overrides):
    return config_lib.load_config(path, list(overrides) + [f"data.data_root={data_root}", f"training.seed={seed}"])


def train_run(config, run_dir: Path, *, model_factory=None, stop_at_step=None) -> dict:
    """Trains (or resumes) one run; train.json records done / step / summed wall seconds."""
    info_path = run_dir / "train.json"
    info = json.loads(info_path.read_text()) if info_path.is_file() else {"done": False, "seconds": 0.0, "sessions": 0}
    if info.get("done"):
        return info
    run_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    model = model_factory(config) if model_factory else None
    validate_fn = None
    if model_factory is not None and config.training.eval_every_steps > 0:
        validate_fn = lambda c, v, p, d: evaluation.validate(c, v, p, d, model=model_factory(c))  # noqa: E731
    try:
        res = experiment.train_and_evaluate(config, run_dir / "train", model=model, progress=False,
                                            stop_at_step=stop_at_step, validate_fn=validate_fn)
    finally:
        info["seconds"] = round(info.get("seconds", 0.0) + time.perf_counter() - t0, 1)
        info["sessions"] = info.get("sessions", 0) + 1
        info_path.write_text(json.dumps(info, indent=1))
    total = res["plan"]["diffusion_steps"] + res["plan"]["ranker_steps"]
    info.update(step=int(res["step"]), total_steps=int(total), done=int(res["step"]) >= total,
                validation=res.get("validation"))
    info_path.write_text(json.dumps(info, indent=1, default=float))
    return info


def eval_run(run_dir: Path, version: str, split: str, k_sweep, *, model_factory=None, worst=10, render=False,
             folder: str | None = None, baselines: bool = True) -> dict:
    out = run_dir / (folder or f"eval_{version}")
    if (out / "summary.json").is_file():
        return json.loads((out / "summary.json").read_text())
    ck = run_dir / "train"
    cfg = json.loads((ck / "config.json").read_text())
    single = cfg["model"]["trajectory_head"] in ("mlp", "ego_mlp")
    sweep = None if (single or version != "v1" or not k_sweep) else list(k_sweep)
    s = evaluation.evaluate(ck, out, split=split, version=version, k_sweep=sweep, model_factory=model_factory,
                            progress=False, overwrite=True, baselines=baselines)
    if version == "v1" and worst:
        try:
            error_analysis.analyse(out, checkpoint=ck, worst=worst, render=render, model_factory=model_factory)
        except Exception as err:  # noqa: BLE001 - the table does not depend on the pictures
            _log(f"error analysis of {out} failed: {err}")
    return s


def aggregate(runs: list[dict]) -> list[dict]:
    """One row per config: mean and interval over its seeds."""
    by = {}
    for r in runs:
        by.setdefault(r["config"], []).append(r)
    rows = []
    for name, rs in by.items():
        row = {"config": name, "seeds": ",".join(str(r["seed"]) for r in rs), "n": len(rs)}
        v1 = [r.get("v1") or {} for r in rs]
        v2 = [r.get("v2") or {} for r in rs]
        row["pdms"] = mean_ci([s.get("score") for s in v1])
        for m in V1:
            row[m] = mean_ci([s.get("metrics", {}).get(m) for s in v1])
        row["p_m"] = mean_ci([s.get("p_m") for s in v1])
        # The selection's gain over a random candidate, per seed (paired), then over seeds.
        row["gain"] = mean_ci([s["score"] - s["p_m"] for s in v1 if s.get("score") is not None
                               and s.get("p_m") is not None])
        row["epdms"] = mean_ci([s.get("score") for s in v2])
        val = [r.get("val") or {} for r in rs]
        row["val"] = mean_ci([s.get("score") for s in val])
        row["val_rho"] = mean_ci([(s.get("within_scene") or {}).get("spearman") for s in val])
        for m in V1:  # NaN (shown "-") for a planner without a ranker
            row[f"auc_{m}"] = mean_ci([s.get("ranker_auc", {}).get(m) for s in val])
        for m in V2:
            row[f"v2_{m}"] = mean_ci([s.get("metrics", {}).get(m) for s in v2])
        row["train_s"] = mean_ci([r["train"].get("seconds") for r in rs])
        row["steps"] = mean_ci([r["train"].get("step") for r in rs])
        row["k_infer"] = v1[0].get("k_infer") if v1 and v1[0] else None
        row["scenes"] = v1[0].get("scenes") if v1 and v1[0] else None
        sweeps = [s.get("k_sweep") for s in v1 if s.get("k_sweep")]
        if sweeps:
            ks = [p["k"] for p in sweeps[0]]
            row["k_sweep"] = {key: [float(np.mean([sw[i][key] for sw in sweeps])) for i in range(len(ks))]
                              for key in ("score", "p_m", "oracle")}
            row["k_sweep"]["k"] = ks
        row["worst"] = next((str(r["worst_md"]) for r in rs if r.get("worst_md")), "")
        rows.append(row)
    return rows


def _fmt(mc, digits=3):
    m, h = mc
    if not np.isfinite(m):
        return "-"
    return f"{m:.{digits}f}" if not np.isfinite(h) else f"{m:.{digits}f} ± {h:.{digits}f}"


def write_tables(out: Path, rows: list[dict], baselines: dict, device: str, split: str,
                 paired: str = "") -> tuple[Path, Path]:
    cols = ["pdms"] + list(V1) + ["p_m", "gain", "epdms", "val", "val_rho"] + [f"auc_{m}" for m in V1] + ["train_s",
                                                                                                      "steps"]
    names = {"p_m": "P_m", "gain": "pick - P_m", "val": "val PDMS", "val_rho": "val rho in scene", "train_s": "train s",
             "steps": "steps",
             **{f"auc_{m}": f"val AUC {m.upper()}" for m in V1}}
    head = ["config", "seeds"] + [names.get(c, c.upper()) for c in cols]
    md = [f"Test split `{split}`: {rows[0]['scenes'] if rows else '?'} scenes; mean ± 95 % t interval over seeds "
          f"(one seed: no interval). Device: {device}.", "",
          "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    csv = ["config,seeds,n," + ",".join(f"{c},{c}_ci95" for c in cols) + ",worst"]
    for r in rows:
        md.append("| " + " | ".join([r["config"], r["seeds"]] + [_fmt(r[c], 0 if c in ("train_s", "steps") else 3)
                                                                 for c in cols]) + " |")
        csv.append(",".join([r["config"], r["seeds"].replace(",", ";"), str(r["n"])] +
                            [f"{r[c][0]:.6g},{r[c][1]:.6g}" for c in cols] + [r["worst"]]))
    v1b, v2b = baselines.get("v1"), baselines.get("v2")
    for n in B.NAMES:
        s1 = v1b["summary"][n] if v1b else {}
        s2 = v2b["summary"][n] if v2b else {}
        vals = [s1.get("pdms", float("nan"))] + [s1.get(m, float("nan")) for m in V1] + \
            [float("nan"), float("nan"), s2.get("epdms", float("nan"))] + [float("nan")] * (len(cols) - 4 - len(V1))
        md.append("| " + " | ".join([f"*{B.LABELS[n]}*", "-"] + [_fmt((v, float("nan"))) for v in vals]) + " |")
        csv.append(",".join([f"baseline:{n}", "", "0"] + [f"{v:.6g},nan" for v in vals] + [""]))
    if v1b:
        md += ["", f"Baselines: `resad_jax.baselines` on the same {v1b['scenes']} scenes with the same scorer "
               f"(v1 {v1b.get('seconds', '?')} s uncached)."]
    worst = [(r["config"], r["worst"]) for r in rows if r["worst"]]
    if worst:
        md += ["", "Worst ten scenes against the expert (first seed of each config): " +
               ", ".join(f"[{c}]({Path(w).relative_to(out) if Path(w).is_relative_to(out) else w})" for c, w in worst)]
    if any("k_sweep" in r for r in rows):
        md += ["", "K_infer sweep (mean over seeds; pick / P_m / oracle): ![k sweep](k_sweep.png)", ""]
        for r in rows:
            if "k_sweep" in r:
                ks = r["k_sweep"]
                md.append(f"- {r['config']}: " + ", ".join(
                    f"K={k}: {a:.3f} / {b:.3f} / {c:.3f}" for k, a, b, c in zip(ks["k"], ks["score"], ks["p_m"], ks["oracle"])))
    if paired:
        md += ["", paired]
    (out / "leaderboard.md").write_text("\n".join(md) + "\n")
    (out / "leaderboard.csv").write_text("\n".join(csv) + "\n")
    return out / "leaderboard.md", out / "leaderboard.csv"


def paired_differences(runs: list[dict], data_root) -> str:
    """The paired v1 differences between the configs of the finished `runs` (markdown; "" for fewer
    than two configs). A config whose runs cannot be compared scene by scene is reported, not dropped
    silently."""
    planners = {}
    for r in runs:
        d = Path(r["dir"]) / "eval_v1"
        if (d / "scenes.csv").is_file():
            planners.setdefault(r["config"], []).append(d)
    if len(planners) < 2:
        return ""
    try:
        return compare.paired_report(planners, data_root)
    except compare.CompareError as e:
        _log(f"paired differences left out: {e}")
        return f"Paired differences left out: {e}"


def plot_k_sweep(path: Path, rows: list[dict]) -> Path | None:
    rows = [r for r in rows if "k_sweep" in r]
    if not rows:
        return None

    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 4), dpi=100)
    for i, r in enumerate(rows):
        ks = r["k_sweep"]
        col = f"C{i % 10}"
        ax.plot(ks["k"], ks["score"], marker="o", color=col, label=f"{r['config']} pick")
        ax.plot(ks["k"], ks["p_m"], marker="s", linestyle="--", color=col, alpha=0.7, label=f"{r['config']} P_m")
        ax.plot(ks["k"], ks["oracle"], marker="^", linestyle=":", color=col, alpha=0.7, label=f"{r['config']} oracle")
    ax.set_xscale("log")
    allk = sorted({k for r in rows for k in r["k_sweep"]["k"]})
    ax.set_xticks(allk)
    ax.set_xticklabels([str(k) for k in allk])
    ax.set_xlabel("K_infer")
    ax.set_ylabel("PDMS (v1)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, ncol=2)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return path


def device_string() -> str:
    import os

    import jax

    d = jax.devices()[0]
    return f"{d.platform} ({d.device_kind}), {os.cpu_count()} cores visible"


def run_leaderboard(data_root, configs, seeds, out, *, overrides=(), k_sweep=(1, 2, 4, 8, 16, 32, 64),
                    versions=("v1", "v2"), worst: int = 10, render: bool = False, model_factory=None,
                    stop_at_step=None, report_only: bool = False) -> dict:
    """Everything `main` does; returns dict(rows, runs, baselines, md, csv, missing).

    report_only: train and evaluate nothing; tabulate the finished runs (train.json done and an eval
    summary per version), report the rest in `missing` (and on stdout)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runs, total, missing = [], len(configs) * len(seeds), []
    split = None
    first_cfg = None
    for ci, path in enumerate(configs):
        for si, seed in enumerate(seeds):
            cfg = run_config(path, seed, data_root, overrides)
            first_cfg = first_cfg or cfg
            split = cfg.data.test_split
            name = cfg.name
            run_dir = out / "runs" / f"{name}_s{seed}"
            k = ci * len(seeds) + si + 1
            info_path = run_dir / "train.json"
            done = info_path.is_file() and json.loads(info_path.read_text()).get("done")
            if report_only:
                summaries = [run_dir / f"eval_{v}" / "summary.json" for v in versions]
                if not (done and all(p.is_file() for p in summaries)):
                    why = "not trained to the end" if not done else "not evaluated in " + ", ".join(
                        v for v, p in zip(versions, summaries) if not p.is_file())
                    _log(f"[{k}/{total}] {name} seed {seed}: {why}; left out (--report-only)")
                    missing.append({"config": name, "seed": seed, "why": why})
                    continue
            _log(f"[{k}/{total}] {name} seed {seed}: " + ("trained, skipping training" if done else
                                                          "training" + (" (resuming)" if (run_dir / "train").is_dir() else "")))
            info = train_run(cfg, run_dir, model_factory=model_factory, stop_at_step=stop_at_step)
            rec = {"config": name, "seed": seed, "dir": str(run_dir), "train": info}
            if not info.get("done"):
                _log(f"[{k}/{total}] {name} seed {seed}: stopped at step {info.get('step')} (rerun to resume)")
                runs.append(rec)
                continue
            for v in versions:
                had = (run_dir / f"eval_{v}" / "summary.json").is_file()
                s = eval_run(run_dir, v, split, k_sweep, model_factory=model_factory, worst=worst, render=render)
                rec[v] = s
                _log(f"[{k}/{total}] {name} seed {seed}: {s['score_name']} {s['score']:.4f} on {s['scenes']} "
                     f"test scenes" + (" (cached)" if had else f" ({s['seconds']:.0f} s)"))
            had = (run_dir / VAL_FOLDER / "summary.json").is_file()
            if cfg.data.val_split and (had or not report_only):  # the val PDMS and the ranker's AUC on val
                s = eval_run(run_dir, "v1", cfg.data.val_split, (), model_factory=model_factory, worst=0,
                             folder=VAL_FOLDER, baselines=False)
                rec["val"] = s
                _log(f"[{k}/{total}] {name} seed {seed}: val PDMS {s['score']:.4f} on {s['scenes']} scenes"
                     + (" (cached)" if had else f" ({s['seconds']:.0f} s)"))
            wmd = run_dir / "eval_v1" / "worst.md"
            rec["worst_md"] = str(wmd) if wmd.is_file() else ""
            runs.append(rec)
    baselines = {}
    if first_cfg is not None:
        for v in versions:
            baselines[v] = B.split_baselines(data_root, split, first_cfg, v, progress=False)
    finished = [r for r in runs if r["train"].get("done")]
    rows = aggregate(finished)
    md, csv = write_tables(out, rows, baselines, device_string(), split, paired_differences(finished, data_root))
    plot_k_sweep(out / "k_sweep.png", rows)
    (out / "runs.json").write_text(json.dumps(runs, indent=1, default=str))
    _log(f"wrote {md}, {csv}" + (", k_sweep.png" if any("k_sweep" in r for r in rows) else "")
         + (f"; {len(missing)} run(s) left out: " + ", ".join(f"{m['config']} s{m['seed']}" for m in missing)
            if missing else ""))
    return {"rows": rows, "runs": runs, "baselines": baselines, "md": md, "csv": csv, "missing": missing}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m resad_jax.benchmarks.leaderboard", description=__doc__.split("\n")[0])
    p.add_argument("--data-root", required=True)
    p.add_argument("--configs", required=True, help="comma-separated config files")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--out", required=True)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override for every config")
    p.add_argument("--k-sweep", default="1,2,4,8,16,32,64")
    p.add_argument("--versions", default="v1,v2")
    p.add_argument("--worst", type=int, default=10, help="worst scenes per run against the expert (0 = none)")
    p.add_argument("--render", action="store_true", help="pictures of the worst scenes")
    p.add_argument("--stop-at-step", type=int, default=None, help="stop each run at this step (resume later)")
    p.add_argument("--report-only", action="store_true",
                   help="train and evaluate nothing: tabulate the finished runs, list the missing ones")
    a = p.parse_args(argv)
    configs = [c.strip() for c in a.configs.split(",") if c.strip()]
    seeds = [int(s) for s in a.seeds.split(",") if s.strip()]
    run_leaderboard(a.data_root, configs, seeds, a.out, overrides=a.set,
                    k_sweep=[int(k) for k in a.k_sweep.split(",") if k.strip()],
                    versions=tuple(v.strip() for v in a.versions.split(",") if v.strip()), worst=a.worst,
                    render=a.render, stop_at_step=a.stop_at_step, report_only=a.report_only)
    return 0


if __name__ == "__main__":
    sys.exit(main())
