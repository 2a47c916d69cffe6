"""CLI: `python -m resad_jax.pdm score SCENARIO.json [--version v1]` and
`python -m resad_jax.pdm compare-reference DIR [--version v1] [--reference-pdm-closed]`.

`score` prints every candidate's sub-metrics. `compare-reference` scores every scenario in
DIR/scenarios (or DIR itself), compares with DIR/reference_<version>.json, prints per-metric
agreement and the worst cases, and exits 1 when the agreement bar is missed:
NC, DAC, TTC, C equal on >= 98 % of candidates; |dEP| <= 0.02 on >= 95 %;
|dPDMS| <= 0.02 on >= 95 % and mean |dPDMS| <= 0.01 (v2: the same with EPDMS and the v2 metrics;
for candidates without previous poses, our EPDMS is recomputed with EC := 1 for the comparison,
since metrics_v2 drops EC and its weight there while the reference's final EPDMS assumes EC = 1).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from resad_jax.pdm.build import candidate_arrays, scene_from_json
from resad_jax.pdm.scene import SceneError
from resad_jax.pdm.score import score_trajectories_jit

PAD_CANDIDATES = 16  # candidates are padded to a multiple of this so one compiled function serves all scenes

V1_COLUMNS = (("NC", "nc"), ("DAC", "dac"), ("EP", "ep"), ("TTC", "ttc"), ("C", "c"), ("DDC", "ddc"), ("PDMS", "pdms"))
V2_COLUMNS = (("NC", "nc"), ("DAC", "dac"), ("DDC", "ddc"), ("TLC", "tlc"), ("EP", "ep"), ("TTC", "ttc"),
              ("LK", "lk"), ("HC", "hc"), ("EC", "ec"), ("EPDMS", "epdms"))
BINARY = {"v1": ("NC", "DAC", "TTC", "C"), "v2": ("NC", "DAC", "DDC", "TLC", "TTC", "LK", "HC", "EC")}
CONTINUOUS = {"v1": ("EP", "PDMS"), "v2": ("EP", "EPDMS")}
FINAL = {"v1": "PDMS", "v2": "EPDMS"}

def _scorer(version):
    def run(scene, trajs, prev, pdm, prev_mask=None):
        return score_trajectories_jit(scene, trajs, version=version, previous_trajectories=prev,
                                      pdm_closed_states=pdm, previous_mask=prev_mask)

    return run


def _pad(a, k):
    n = a.shape[0]
    target = max(PAD_CANDIDATES, -(-n // PAD_CANDIDATES) * PAD_CANDIDATES)
    if n == target:
        return a
    reps = np.repeat(a[-1:] if n else np.zeros((1,) + a.shape[1:], a.dtype), target - n, axis=0)
    return np.concatenate([a, reps], axis=0)


def score_scenario(path, version="v1", pdm_closed_poses=None, config=None):
    """Scores every candidate of one scenario file. Returns (names, dict of numpy [K])."""
    scene = scene_from_json(path, config=config, version=version)
    names, poses, prev, has_prev = candidate_arrays(path)
    if not names:
        return names, {}
    k = len(names)
    pdm = None if pdm_closed_poses is None else np.asarray(pdm_closed_poses, np.float32)
    prev_arg = _pad(prev, k) if version == "v2" else None
    if version == "v2":
        out = _scorer(version)(scene, _pad(poses, k), prev_arg, pdm, _pad(has_prev, k))
    else:
        out = _scorer(version)(scene, _pad(poses, k), None, pdm)
    res = {key: np.asarray(v)[:k] for key, v in out.items()}
    if version == "v2":
        res["_has_prev"] = has_prev
    return names, res


def _epdms_ec1(out, k):
    """EPDMS of candidate k with EC := 1 (the reference's convention without a previous frame)."""
    g = lambda key: float(out[key][k])
    mult = g("nc") * g("dac") * g("ddc") * g("tlc")
    return mult * (5 * g("ep") + 5 * g("ttc") + 2 * g("lk") + 2 * g("hc") + 2.0) / 16.0


def _load_reference(directory: Path, version: str):
    ref_path = directory / f"reference_{version}.json"
    if not ref_path.exists():
        raise SystemExit(f"compare-reference: {ref_path} not found")
    return json.loads(ref_path.read_text())["scenarios"]


def compare_reference(directory, version="v1", reference_pdm_closed=False, verbose=True, config=None):
    """Scores all scenarios of DIR and compares with its reference file.

    Returns a dict: per-metric `equal_frac` (binary) / `within_frac` and `mean_abs` (continuous),
    `passed`, `rows` (scenario, candidate, metric, mine, reference).
    """
    directory = Path(directory)
    scen_dir = directory / "scenarios" if (directory / "scenarios").is_dir() else directory
    ref = _load_reference(directory if (directory / f"reference_{version}.json").exists() else scen_dir.parent, version)
    columns = V1_COLUMNS if version == "v1" else V2_COLUMNS
    diffs = {c: [] for c, _ in columns}
    rows = []
    files = sorted(scen_dir.glob("*.json"))
    if not files:
        raise SystemExit(f"compare-reference: no scenario files in {scen_dir}")
    for f in files:
        name = f.stem
        if name not in ref:
            if verbose:
                print(f"warning: {name} has no reference entry; skipped", file=sys.stderr)
            continue
        r = ref[name]
        pdm = None
        if reference_pdm_closed:
            pdm = np.asarray(r["pdm_closed"]["poses_10hz"], np.float32)
        names, out = score_scenario(f, version, pdm, config=config)
        for k, cand in enumerate(names):
            rc = r["candidates"].get(cand)
            if rc is None:
                continue
            for col, key in columns:
                if col not in rc or key not in out:
                    continue
                theirs = rc[col]
                if theirs is None:  # EC without previous_poses
                    continue
                mine = float(out[key][k])
                if version == "v2" and col == "EPDMS" and rc.get("ec_assumed"):
                    # metrics_v2 drops EC and its weight (/ 14) without a previous frame; the
                    # reference's final EPDMS assumes EC = 1 there: compare in that convention
                    mine = _epdms_ec1(out, k)
                diffs[col].append(abs(mine - float(theirs)))
                rows.append((name, cand, col, mine, float(theirs)))
    stats = {}
    passed = True
    for col, _ in columns:
        d = np.asarray(diffs[col])
        if d.size == 0:
            continue
        if col in BINARY[version]:
            frac = float(np.mean(d < 1e-6))
            ok = frac >= 0.98
            stats[col] = dict(equal_frac=frac, n=int(d.size), ok=ok)
        elif col in CONTINUOUS[version]:
            frac = float(np.mean(d <= 0.02))
            ok = frac >= 0.95
            if col == FINAL[version]:
                ok = ok and float(d.mean()) <= 0.01
            stats[col] = dict(within_frac=frac, mean_abs=float(d.mean()), max_abs=float(d.max()), n=int(d.size), ok=ok)
        else:
            stats[col] = dict(equal_frac=float(np.mean(d < 1e-6)), n=int(d.size), ok=True, informational=True)
        passed = passed and stats[col]["ok"]
    if verbose:
        print(f"compare-reference {directory} (version {version}, PDM-Closed: "
              f"{'fixture poses' if reference_pdm_closed else 'own'})")
        print(f"{'metric':8s} {'n':>4s} {'agree':>8s} {'mean|d|':>9s} {'max|d|':>9s}  bar")
        for col, s in stats.items():
            agree = s.get("equal_frac", s.get("within_frac"))
            bar = "info" if s.get("informational") else ("ok" if s["ok"] else "MISSED")
            print(f"{col:8s} {s['n']:4d} {100 * agree:7.1f}% {s.get('mean_abs', float('nan')):9.5f} "
                  f"{s.get('max_abs', float('nan')):9.5f}  {bar}")
        worst = sorted(rows, key=lambda r: -abs(r[3] - r[4]))[:10]
        print("worst cases:")
        for sc, cand, col, mine, theirs in worst:
            print(f"  {sc:24s} {cand:22s} {col:6s} mine {mine:.6f} ref {theirs:.6f}")
        print("PASSED" if passed else "FAILED: the agreement bar is missed")
    return dict(stats=stats, passed=passed, rows=rows)


def _cmd_score(args):
    pdm = None
    if args.pdm_closed_from:
        ref = json.loads(Path(args.pdm_closed_from).read_text())["scenarios"]
        stem = Path(args.scenario).stem
        if stem not in ref:
            raise SystemExit(f"score: {args.pdm_closed_from} has no entry {stem!r}")
        pdm = np.asarray(ref[stem]["pdm_closed"]["poses_10hz"], np.float32)
    try:
        names, out = score_scenario(args.scenario, args.version, pdm)
    except SceneError as e:
        raise SystemExit(f"score: {e}")
    columns = V1_COLUMNS if args.version == "v1" else V2_COLUMNS
    header = f"{'candidate':24s} " + " ".join(f"{c:>7s}" for c, _ in columns)
    print(header)
    for k, n in enumerate(names):
        print(f"{n:24s} " + " ".join(f"{float(out[key][k]):7.4f}" if key in out else f"{'-':>7s}" for _, key in columns))


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m resad_jax.pdm", description="jnp NAVSIM PDM scorer")
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("score", help="score every candidate of one scenario JSON")
    s.add_argument("scenario")
    s.add_argument("--version", choices=("v1", "v2"), default="v1")
    s.add_argument("--pdm-closed-from", default=None,
                   help="reference_v*.json whose pdm_closed.poses_10hz to use instead of our PDM-Closed")
    c = sub.add_parser("compare-reference", help="compare with a reference directory")
    c.add_argument("directory")
    c.add_argument("--version", choices=("v1", "v2"), default="v1")
    c.add_argument("--reference-pdm-closed", action="store_true",
                   help="use the reference file's PDM-Closed poses instead of our own PDM-Closed")
    args = p.parse_args(argv)
    if args.cmd == "score":
        _cmd_score(args)
        return 0
    res = compare_reference(args.directory, args.version, args.reference_pdm_closed)
    return 0 if res["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
