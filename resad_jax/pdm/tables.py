"""NAVSIM-style result tables: per-scene CSV with an average row, and the paper's P_m.

CSV layout (UTF-8, comma separated, one line per scene):

    # resad_jax PDM results
    # metric_version: v2
    # scenes: 12 (failed: 1, excluded from the average)
    # config_hash: 0123abcd
    token,nc,dac,ddc,tlc,ep,ttc,lk,hc,ec,score
    <token>,1,1,1,1,0.9517338356286039,1,1,1,nan,0.9827620841530729
    ...
    average,...

* Columns: `token`, the sub-metrics of the version (v1: nc, dac, ddc, ep, ttc, c; v2: nc, dac,
  ddc, tlc, ep, ttc, lk, hc, ec) and `score` (PDMS / EPDMS). Floats are written with Python's
  shortest round-trip `repr` (integers as `0` / `1`) so that reading the file back gives the same float64 numbers; NaN is `nan`.
* A scene *failed* when its score is NaN (e.g. the scene could not be built or scored). As in
  NAVSIM's `run_pdm_score.py` (pandas `mean(skipna=True)`), failed scenes are excluded from the
  average row and counted in the header. Within the average, each column is the mean over the
  non-failed scenes of its non-NaN values (so a missing EC, NaN without a previous frame, is
  skipped rather than counted as 0).
* NAVSIM reports the column means x 100; the CSV keeps fractions in [0, 1].
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from resad_jax.pdm.constants import WEIGHT_C, WEIGHT_EP, WEIGHT_TTC

METRICS = {
    "v1": ("nc", "dac", "ddc", "ep", "ttc", "c"),
    "v2": ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc", "ec"),
}
SCORE_KEY = {"v1": "pdms", "v2": "epdms"}
AVERAGE_TOKEN = "average"


class TableError(ValueError):
    """Malformed table input or file; the message names the file / field."""


def _fmt(x) -> str:
    x = float(x)
    if math.isnan(x):
        return "nan"
    if x == int(x) and abs(x) < 1e15:
        return str(int(x))
    return repr(x)


def _columns(version: str) -> tuple[str, ...]:
    if version not in METRICS:
        raise TableError(f"metric version: expected one of {sorted(METRICS)}, got {version!r}")
    return METRICS[version]


def scene_rows(tokens: Sequence[str], results: Mapping[str, Sequence[float]], version: str) -> list[dict]:
    """Rows from per-scene arrays: `results[key]` has one value per token; the score is read from
    `score`, `pdms` (v1) or `epdms` (v2)."""
    cols = _columns(version)
    score_key = "score" if "score" in results else SCORE_KEY[version]
    missing = [k for k in cols + (score_key,) if k not in results]
    if missing:
        raise TableError(f"results: missing keys {missing} for metric version {version}")
    rows = []
    for i, tok in enumerate(tokens):
        row = {"token": str(tok)}
        for k in cols:
            row[k] = float(np.asarray(results[k])[i])
        row["score"] = float(np.asarray(results[score_key])[i])
        rows.append(row)
    return rows


def average_row(rows: Iterable[Mapping], version: str) -> tuple[dict, int, int]:
    """(average row, number of scenes, number of failed scenes)."""
    cols = _columns(version) + ("score",)
    rows = list(rows)
    ok = [r for r in rows if not math.isnan(float(r["score"]))]
    avg = {"token": AVERAGE_TOKEN}
    for k in cols:
        vals = np.array([float(r[k]) for r in ok], dtype=np.float64)
        vals = vals[~np.isnan(vals)]
        avg[k] = float(vals.mean()) if vals.size else float("nan")
    return avg, len(rows), len(rows) - len(ok)


def write_csv(path, rows: Iterable[Mapping], version: str, config_hash: str = "", overwrite: bool = False) -> dict:
    """Writes the per-scene table and its average row; returns the average row.

    Raises FileExistsError if `path` exists and `overwrite` is False.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: exists; pass overwrite=True to replace it")
    cols = _columns(version)
    rows = list(rows)
    for i, r in enumerate(rows):
        missing = [k for k in ("token",) + cols + ("score",) if k not in r]
        if missing:
            raise TableError(f"row {i}: missing fields {missing}")
        if "," in str(r["token"]) or "\n" in str(r["token"]):
            raise TableError(f"row {i}: token {r['token']!r} contains a comma or newline")
    avg, n, failed = average_row(rows, version)
    lines = [
        "# resad_jax PDM results",
        f"# metric_version: {version}",
        f"# scenes: {n} (failed: {failed}, excluded from the average)",
        f"# config_hash: {config_hash}",
        ",".join(("token",) + cols + ("score",)),
    ]
    for r in rows + [avg]:
        lines.append(",".join([str(r["token"])] + [_fmt(r[k]) for k in cols + ("score",)]))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return avg


def read_csv(path) -> dict:
    """Reads a table written by `write_csv`.

    Returns dict(version, scenes, failed, config_hash, columns, rows (list of dicts, floats),
    average (dict)).
    """
    path = Path(path)
    meta = {}
    header = None
    rows, average = [], None
    for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        if line.startswith("#"):
            body = line[1:].strip()
            if ":" in body:
                k, v = body.split(":", 1)
                meta[k.strip()] = v.strip()
            continue
        fields = line.split(",")
        if header is None:
            header = fields
            if header[0] != "token" or header[-1] != "score":
                raise TableError(f"{path}:{lineno}: expected a header 'token,...,score', got {line!r}")
            continue
        if len(fields) != len(header):
            raise TableError(f"{path}:{lineno}: expected {len(header)} fields, got {len(fields)}")
        try:
            row = {"token": fields[0], **{k: float(v) for k, v in zip(header[1:], fields[1:])}}
        except ValueError as e:
            raise TableError(f"{path}:{lineno}: {e}") from None
        if row["token"] == AVERAGE_TOKEN:
            average = row
        else:
            rows.append(row)
    if header is None or "metric_version" not in meta:
        raise TableError(f"{path}: not a resad_jax PDM table (missing header lines)")
    version = meta["metric_version"]
    scenes_field = meta.get("scenes", "")
    try:
        scenes = int(scenes_field.split()[0])
        failed = int(scenes_field.split("failed:")[1].split(",")[0])
    except (IndexError, ValueError):
        raise TableError(f"{path}: malformed '# scenes:' line {scenes_field!r}") from None
    return dict(
        version=version,
        scenes=scenes,
        failed=failed,
        config_hash=meta.get("config_hash", ""),
        columns=header,
        rows=rows,
        average=average,
    )


def p_m(scores, valid=None) -> dict:
    """P_m, the paper's mean score over a model's multimodal candidates.

    Args:
      scores: `[S, K]` candidate scores (PDMS or EPDMS) of S scenes x K candidates (array or nested
        lists; a ragged list of per-scene lists is accepted).
      valid: optional `[S, K]` bool mask of real candidates (padding excluded).
    Returns:
      dict(per_scene `[S]` float64 (NaN for a scene without candidates), mean float: the average of
      the per-scene means over scenes with candidates).
    """
    if isinstance(scores, (list, tuple)) and scores and np.ndim(scores[0]) == 1 and valid is None:
        lens = {len(s) for s in scores}
        if len(lens) > 1:  # ragged
            K = max(lens)
            arr = np.full((len(scores), K), np.nan)
            mask = np.zeros((len(scores), K), bool)
            for i, s in enumerate(scores):
                arr[i, : len(s)] = s
                mask[i, : len(s)] = True
            scores, valid = arr, mask
    s = np.asarray(scores, dtype=np.float64)
    if s.ndim != 2:
        raise TableError(f"p_m: scores must be [scenes, candidates], got shape {s.shape}")
    m = np.ones(s.shape, bool) if valid is None else np.asarray(valid, bool)
    if m.shape != s.shape:
        raise TableError(f"p_m: valid shape {m.shape} != scores shape {s.shape}")
    m = m & ~np.isnan(s)
    cnt = m.sum(1)
    per_scene = np.where(cnt > 0, np.where(m, s, 0.0).sum(1) / np.maximum(cnt, 1), np.nan)
    ok = cnt > 0
    return dict(per_scene=per_scene, mean=float(per_scene[ok].mean()) if ok.any() else float("nan"))


def auc(scores, labels) -> float:
    """ROC AUC of `scores` for binary `labels`: the probability that a positive scores above a negative,
    ties counted half (the Mann-Whitney U over average ranks); NaN when one class is missing.
    NaN scores are an error (a ranker logit is never NaN unless something upstream broke)."""
    s = np.asarray(scores, np.float64).ravel()
    y = np.asarray(labels, bool).ravel()
    if s.shape != y.shape:
        raise TableError(f"auc: {s.size} scores against {y.size} labels")
    if not np.all(np.isfinite(s)):
        raise TableError(f"auc: {int(np.sum(~np.isfinite(s)))} non-finite scores")
    n_pos = int(y.sum())
    n_neg = int(y.size - n_pos)
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    rank = _average_ranks(s)
    return float((rank[y].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def ranker_auc(logits: Mapping, metrics: Mapping, k: int | None = None, threshold: float = 0.5) -> dict:
    """Per PDM sub-metric, how well the ranker's logit for it separates the candidates that pass it
    (sub-score > `threshold`) from those that fail it: `auc` pooled over every scene and candidate.

    logits: {metric: [S, K]} (the ranker's heads; the imitation head "imi" has no sub-score and is
    skipped); metrics: {metric: [S, K]} the scorer's sub-scores of the same candidates; k: only the
    first k candidates of each scene (the K_infer the pick is reported at). Returns {metric: auc} for
    the metrics both hold (NaN where every candidate passes or every one fails). The sub-scores are
    0 / 1 for DAC, TTC and comfort, 0 / 0.5 / 1 for NC (0.5 = an at-fault collision with a static
    object, NAVSIM's partial penalty: it halves the PDMS, so it counts as failing) and in [0, 1] for
    EP (passing = more than half of the achievable progress)."""
    out = {}
    for m, lg in logits.items():
        if m not in metrics:
            continue
        lg, sc = np.asarray(lg, np.float64), np.asarray(metrics[m], np.float64)
        if lg.shape != sc.shape or lg.ndim != 2:
            raise TableError(f"ranker_auc: logits[{m!r}] {lg.shape} against sub-scores {sc.shape}; expected "
                             f"the same [scenes, candidates]")
        if k is not None:
            lg, sc = lg[:, :k], sc[:, :k]
        ok = np.isfinite(sc)  # a scene that could not be scored is left out, not counted as failing
        out[m] = auc(lg[ok], sc[ok] > threshold)
    return out


def _average_ranks(x: np.ndarray) -> np.ndarray:
    """1-based ranks of a 1-d array, ties sharing their mean rank."""
    _, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    return (np.cumsum(counts) - (counts - 1) / 2.0)[inverse]


V1_MULTIPLIERS = ("nc", "dac")
V1_WEIGHTS = {"ep": WEIGHT_EP, "ttc": WEIGHT_TTC, "c": WEIGHT_C}  # PDMS v1 = NC * DAC * (5 EP + 5 TTC + 2 C) / 12
V1_METRICS = V1_MULTIPLIERS + tuple(V1_WEIGHTS)  # the sub-scores regret_by_metric splits over


def regret_by_metric(selection, subscores: Mapping) -> dict:
    """Where the pick loses against the best candidate of its scene, per PDMS (v1) sub-metric.

    selection [S, K] (what picks: its argmax) and subscores {nc, dac, ep, ttc, c: [S, K]}. With M = NC *
    DAC and A = (5 EP + 5 TTC + 2 C) / 12 of the pick p and of the scene's best candidate b (argmax of the
    PDMS), the regret PDMS_b - PDMS_p is split exactly, multipliers first:
        nc  = (NC_b - NC_p) DAC_b A_b,   dac = NC_p (DAC_b - DAC_p) A_b,
        m   = NC_p DAC_p w_m (m_b - m_p) / 12   for m in ep, ttc, c,
    so the terms sum to the regret (a term is negative where the pick is better on that metric). Returns
    the mean of each over the scenes with finite sub-scores, "regret" (their sum) and "scenes"."""
    names = V1_METRICS
    missing = [m for m in names if m not in subscores]
    if missing:
        raise TableError(f"regret_by_metric: no sub-scores {missing} (have {sorted(subscores)}); it splits the "
                         f"v1 PDMS (nc, dac, ep, ttc, c)")
    sel = np.asarray(selection, np.float64)
    sub = {m: np.asarray(subscores[m], np.float64) for m in names}
    for m, v in sub.items():
        if v.shape != sel.shape or sel.ndim != 2:
            raise TableError(f"regret_by_metric: selection {sel.shape} against sub-scores[{m!r}] {v.shape}; "
                             f"expected the same [scenes, candidates]")
    ok = np.all(np.stack([np.all(np.isfinite(v), axis=1) for v in sub.values()]), axis=0)
    if not np.all(np.isfinite(sel[ok])):
        raise TableError(f"regret_by_metric: {int(np.sum(~np.isfinite(sel[ok])))} non-finite selection scores")
    sub = {m: v[ok] for m, v in sub.items()}
    sel = sel[ok]
    total = sum(V1_WEIGHTS.values())
    avg = sum(w * sub[m] for m, w in V1_WEIGHTS.items()) / total
    pdms = sub["nc"] * sub["dac"] * avg
    rows = np.arange(len(sel))
    p, b = np.argmax(sel, axis=1), np.argmax(pdms, axis=1)
    at = lambda v, i: v[rows, i]  # noqa: E731
    out = {"nc": (at(sub["nc"], b) - at(sub["nc"], p)) * at(sub["dac"], b) * at(avg, b),
           "dac": at(sub["nc"], p) * (at(sub["dac"], b) - at(sub["dac"], p)) * at(avg, b)}
    mult_p = at(sub["nc"], p) * at(sub["dac"], p)
    for m, w in V1_WEIGHTS.items():
        out[m] = mult_p * w * (at(sub[m], b) - at(sub[m], p)) / total
    n = len(sel)
    res = {m: float(np.mean(v)) if n else float("nan") for m, v in out.items()}
    res["regret"] = float(np.mean(at(pdms, b) - at(pdms, p))) if n else float("nan")
    res["scenes"] = n
    return res


def within_scene_ranking(selection, scores, min_spread: float = 0.05) -> dict:
    """How well a selection orders the candidates *of one scene*, which is what the pick needs (a pooled
    AUC also rewards telling easy scenes from hard ones, and a ranker that only does that picks no
    better than a random candidate).

    selection, scores: [S, K] (the selection score that picks, e.g. `ranker.selection_score`, and each
    candidate's PDMS / EPDMS). Over the scenes whose candidates' scores span at least `min_spread`
    (max - min; in the others every pick is about as good): `spearman` (the mean over those scenes of
    the Spearman rank correlation between selection and score, ties at their mean rank; a scene whose
    selection is constant counts 0), `pick_minus_mean` (the pick's score minus the scene's mean
    candidate, averaged), `regret` (best candidate minus the pick) and `scenes` (how many); NaN
    statistics when no scene spans `min_spread`. Scenes with a non-finite score are left out."""
    sel = np.asarray(selection, np.float64)
    sc = np.asarray(scores, np.float64)
    if sel.shape != sc.shape or sel.ndim != 2:
        raise TableError(f"within_scene_ranking: selection {sel.shape} against scores {sc.shape}; expected the "
                         f"same [scenes, candidates]")
    if not np.all(np.isfinite(sel)):
        raise TableError(f"within_scene_ranking: {int(np.sum(~np.isfinite(sel)))} non-finite selection scores")
    rho, gain, regret = [], [], []
    for s, y in zip(sel, sc):
        if not np.all(np.isfinite(y)) or np.max(y) - np.min(y) < min_spread:
            continue
        rs, ry = _average_ranks(s), _average_ranks(y)
        rs, ry = rs - rs.mean(), ry - ry.mean()
        den = np.sqrt(np.sum(rs * rs) * np.sum(ry * ry))
        rho.append(float(np.sum(rs * ry) / den) if den > 0 else 0.0)
        picked = y[int(np.argmax(s))]
        gain.append(picked - y.mean())
        regret.append(y.max() - picked)
    nan = float("nan")
    return {"spearman": float(np.mean(rho)) if rho else nan, "pick_minus_mean": float(np.mean(gain)) if gain else nan,
            "regret": float(np.mean(regret)) if regret else nan, "scenes": len(rho), "min_spread": float(min_spread)}
