"""Paired comparison of evaluated planners on the same test scenes: is A really better than B?

    python -m resad_jax.benchmarks.compare --data-root data/bench \\
        --runs A=results/lb/runs/a_s0/eval_v1,results/lb/runs/a_s1/eval_v1 \\
        --runs B=results/lb/runs/b_s0/eval_v1 [--boot 2000] [--out compare.md]

Each `--runs LABEL=DIR[,DIR...]` names one planner: one `evaluate.py` output folder (its
`scenes.csv`) per seed. A planner's per-scene score is the mean over its seeds; for every pair of
planners the report gives the mean of the per-scene difference (row - column) and its 95 %
percentile-bootstrap intervals resampling scenes, whole logs, and whole logs within scenario types
(`resad_jax.baselines.bootstrap_mean_ci`; neighbouring windows of a log share 7 of their 8 future
poses, so the log intervals are the honest ones).

What the intervals cover: the test split's finite size, for these trained models. They do not
cover training noise: two seeds of one recipe can differ by more than these intervals (the
leaderboard's seed intervals show that), so a recipe comparison needs both.

All runs must hold the same scenes (the same tokens, none failed); a run with other scenes is an
error naming its folder, never a silent intersection.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from resad_jax import baselines as B
from resad_jax.pdm import tables


class CompareError(ValueError):
    """Runs that cannot be compared scene by scene (missing file, other scenes, failed scenes)."""


def scene_scores(eval_dir) -> dict:
    """{token: score} of one evaluation's `scenes.csv` (the pick's per-scene score)."""
    path = Path(eval_dir) / "scenes.csv"
    if not path.is_file():
        raise CompareError(f"{path}: no such file (expected an evaluate.py output folder)")
    t = tables.read_csv(path)
    if int(t.get("failed") or 0):
        raise CompareError(f"{path}: {t['failed']} failed scene(s); a paired comparison needs every scene scored")
    return {r["token"]: float(r["score"]) for r in t["rows"]}


def planner_scores(eval_dirs, tokens=None) -> tuple[list, np.ndarray]:
    """(tokens, per-scene score averaged over the seeds' `eval_dirs`); every folder must hold `tokens`
    (default: the first folder's scenes) and nothing else."""
    if not eval_dirs:
        raise CompareError("a planner needs at least one evaluation folder")
    per = []
    for d in eval_dirs:
        s = scene_scores(d)
        if tokens is None:
            tokens = sorted(s)
        if set(s) != set(tokens):
            extra, missing = len(set(s) - set(tokens)), len(set(tokens) - set(s))
            raise CompareError(f"{d}: other scenes than the first run ({missing} missing, {extra} extra); "
                               "compare runs evaluated on the same split")
        per.append([s[t] for t in tokens])
    return list(tokens), np.mean(np.asarray(per, np.float64), axis=0)


def log_strata(data_root, tokens) -> tuple[list, list]:
    """(log name, scenario type) per token; the scenario is '' off the synthetic data."""
    logs = B.scene_logs(data_root, tokens)
    scen = {mp.stem: json.loads(mp.read_text()).get("scenario", "")
            for mp in Path(data_root).glob("synthetic_meta/*/*.json")}
    return logs, [scen.get(lg, "") for lg in logs]


def paired_table(planners: dict, data_root, n_boot: int = 2000) -> list[dict]:
    """planners: {label: [eval dir per seed]}. One dict per pair (a, b) of labels, in order: mean of
    a - b, and the (lo, hi) 95 % intervals over scenes, logs and logs within scenario types."""
    return _paired(planners, data_root, n_boot)[0]


def paired_report(planners: dict, data_root, n_boot: int = 2000) -> str:
    """`format_table` of `paired_table`, with the scene and log counts (every file read once)."""
    rows, scenes, logs = _paired(planners, data_root, n_boot)
    return format_table(rows, scenes, logs)


def _paired(planners: dict, data_root, n_boot: int) -> tuple[list[dict], int, int]:
    """(paired_table's rows, number of scenes, number of logs)."""
    labels = list(planners)
    tokens, scores = None, {}
    for lab in labels:
        tokens, scores[lab] = planner_scores(planners[lab], tokens)
    logs, strata = log_strata(data_root, tokens)
    if any(not lg for lg in logs):
        raise CompareError(f"{data_root}: {sum(not lg for lg in logs)} scene(s) of the runs are in no log "
                           "pickle there (is --data-root the dataset the runs were evaluated on?)")
    out = []
    for i, a in enumerate(labels):
        for b in labels[i + 1:]:
            d = scores[a] - scores[b]
            m, slo, shi = B.bootstrap_mean_ci(d, n_boot=n_boot)
            _, llo, lhi = B.bootstrap_mean_ci(d, n_boot=n_boot, groups=logs)
            _, tlo, thi = B.bootstrap_mean_ci(d, n_boot=n_boot, groups=logs, strata=strata)
            out.append({"a": a, "b": b, "diff": float(m), "scenes": (float(slo), float(shi)),
                        "logs": (float(llo), float(lhi)), "logs_scenario": (float(tlo), float(thi)),
                        "seeds": (len(planners[a]), len(planners[b]))})
    return out, len(tokens), len(set(logs))


def format_table(rows: list[dict], scenes: int | None = None, logs: int | None = None) -> str:
    """Markdown table of `paired_table`'s rows."""
    what = f" ({scenes} scenes, {logs} logs)" if scenes else ""
    lines = [f"Paired differences on the same test scenes{what}: per-scene score averaged over each "
             "planner's seeds, a - b, with 95 % bootstrap intervals (resampling scenes / whole logs / logs "
             "within scenario types). They cover the test split's size, not training noise.", "",
             "| a | b | seeds | a - b | scenes | logs | logs within scenario |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        f = lambda lo_hi: f"[{lo_hi[0]:+.4f}, {lo_hi[1]:+.4f}]"  # noqa: E731
        lines.append(f"| {r['a']} | {r['b']} | {r['seeds'][0]} / {r['seeds'][1]} | {r['diff']:+.4f} | "
                     f"{f(r['scenes'])} | {f(r['logs'])} | {f(r['logs_scenario'])} |")
    return "\n".join(lines)


def _parse_runs(specs) -> dict:
    out = {}
    for s in specs:
        if "=" not in s:
            raise SystemExit(f"--runs {s!r}: expected LABEL=DIR[,DIR...]")
        lab, dirs = s.split("=", 1)
        if lab in out:
            raise SystemExit(f"--runs: label {lab!r} given twice")
        out[lab] = [d for d in dirs.split(",") if d]
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m resad_jax.benchmarks.compare", description=__doc__.split("\n")[0])
    p.add_argument("--data-root", required=True, help="the dataset the runs were evaluated on (log names)")
    p.add_argument("--runs", action="append", required=True, metavar="LABEL=DIR[,DIR...]",
                   help="one planner: its evaluation folders, one per seed (give --runs twice or more)")
    p.add_argument("--boot", type=int, default=2000, help="bootstrap resamples")
    p.add_argument("--out", default=None, help="also write the table to this markdown file (never overwritten)")
    a = p.parse_args(argv)
    planners = _parse_runs(a.runs)
    if len(planners) < 2:
        p.error("give at least two planners (--runs twice)")
    if a.out and Path(a.out).exists():
        p.error(f"{a.out} exists; choose another --out or remove it")
    try:
        text = paired_report(planners, a.data_root, n_boot=a.boot)
    except CompareError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(text)
    if a.out:
        Path(a.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
