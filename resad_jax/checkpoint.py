"""Orbax checkpoints: periodic saves, keep-last-n + best-by-validation, auto-resume, strict restore, export.

Layout of a training workdir `W`:

    W/checkpoints/<step>/   the last `training.keep_checkpoints` train states (state, data, meta)
    W/best/<step>/          the one train state with the highest validation score (meta.score)
    W/prnorm.json           PRNorm statistics fit on the train split (written by resad_jax/training/prnorm.py)
    W/metrics.jsonl         one JSON object per logged step / validation
    W/vocabulary.npy        the ranker vocabulary [V, T, 3] (ranker.vocabulary_size > 0; written by the ranker stage)

A train state is saved as a nested dict of arrays (`state`), the data iterator position as JSON
(`data`) and a JSON `meta` (step, stage, config hash, score). Restoring is strict: the saved tree is
compared with the target tree (what the current code and config build) and any missing key,
unexpected key or shape/dtype mismatch raises :class:`CheckpointMismatchError` listing them all.

An export (`export(...)`) is a self-contained inference checkpoint folder:

    E/variables/   orbax tree {"params", "batch_stats", "prnorm"}
    E/config.json  the resolved training config (resad_jax.config.to_json)
    E/export.json  code version, step, config hash, validation score, PRNorm stats (readable)
    E/vocabulary.npy  the ranker vocabulary [V, T, 3], when the model has one (ranker.vocabulary_size > 0)

`export` refuses to write into an existing folder unless `overwrite=True`. `load_for_inference`
reads an export or a training workdir back (what evaluation and the benchmarks plan with).

Layering: this module imports only downward (config, residual, the train state `resad_jax.training.state`,
the model factory `resad_jax.model.factory.default_model`); training and evaluation import it. The
command line is `resad_jax.export` (`python -m resad_jax.export --workdir W --out E`; the old
`python -m resad_jax.checkpoint export ...` still works for one release).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import warnings
from pathlib import Path
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

import resad_jax
from resad_jax import config as config_lib
from resad_jax import deprecation
from resad_jax.model.factory import default_model
from resad_jax.training import state as state_lib
from resad_jax.residual import PRNormStats


class CheckpointMismatchError(ValueError):
    """The saved tree and the target tree differ. `.missing`, `.unexpected`, `.mismatched` list the keys."""

    def __init__(self, where: str, missing, unexpected, mismatched):
        self.missing, self.unexpected, self.mismatched = list(missing), list(unexpected), list(mismatched)
        lines = [f"checkpoint {where} does not match the model/optimizer built from the config:"]
        for title, items in (("missing in the checkpoint", self.missing),
                             ("unexpected in the checkpoint", self.unexpected),
                             ("shape/dtype mismatch (checkpoint vs expected)", self.mismatched)):
            if items:
                lines.append(f"  {title} ({len(items)}):")
                lines += [f"    {k}" for k in items[:50]]
                if len(items) > 50:
                    lines.append(f"    ... and {len(items) - 50} more")
        super().__init__("\n".join(lines))


# --------------------------------------------------------------------------
# Plain nested-dict form of any pytree (orbax-friendly, comparable across code versions)
# --------------------------------------------------------------------------


def _key_name(k) -> str:
    for attr in ("key", "name", "idx"):
        if hasattr(k, attr):
            return str(getattr(k, attr))
    return str(k)


def flatten_paths(tree) -> dict[str, Any]:
    """{'params/encoder/kernel': leaf, ...} in tree order (None leaves are dropped)."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {"/".join(_key_name(k) for k in path): leaf for path, leaf in leaves}


def _nest(flat: Mapping[str, Any]) -> dict:
    out: dict = {}
    for path, leaf in flat.items():
        node = out
        parts = path.split("/")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = leaf
    return out


def to_plain(tree) -> dict:
    """Nested dict of numpy-compatible leaves keyed by the path names (namedtuples/lists -> dicts)."""
    return _nest(flatten_paths(tree))


def _describe(x) -> str:
    return f"{tuple(np.shape(x))} {np.asarray(x).dtype if not hasattr(x, 'dtype') else x.dtype}"


def from_plain(plain: Mapping, target, where: str = "") :
    """Rebuilds `target`'s structure from a restored plain dict, strictly (raises CheckpointMismatchError)."""
    saved = flatten_paths(plain)
    expected = flatten_paths(target)
    missing = [k for k in expected if k not in saved]
    unexpected = [k for k in saved if k not in expected]
    mismatched = []
    for k, t in expected.items():
        if k in saved:
            s = saved[k]
            if tuple(np.shape(s)) != tuple(np.shape(t)) or np.dtype(s.dtype) != np.dtype(t.dtype):
                mismatched.append(f"{k}: {_describe(s)} vs {_describe(t)}")
    if missing or unexpected or mismatched:
        raise CheckpointMismatchError(where, missing, unexpected, mismatched)
    treedef = jax.tree_util.tree_structure(target)
    return jax.tree_util.tree_unflatten(treedef, [saved[k] for k in expected])


# --------------------------------------------------------------------------
# Train-state manager
# --------------------------------------------------------------------------


def _json_safe(state):
    if state is None:
        return {}
    if isinstance(state, bytes):
        return {"__bytes__": state.decode("utf-8")}
    return state


def _json_unsafe(state):
    if isinstance(state, dict) and "__bytes__" in state:
        return state["__bytes__"].encode("utf-8")
    return state


class CheckpointManager:
    """Keeps the last `keep` train states and the best one by validation score in `workdir`.

    Args:
      workdir: the training workdir.
      keep: how many periodic checkpoints to keep (>= 1).
    """

    def __init__(self, workdir: str | Path, keep: int = 3):
        self.workdir = Path(workdir).absolute()
        if keep < 1:
            raise ValueError(f"training.keep_checkpoints must be >= 1, got {keep}")
        opts = dict(enable_async_checkpointing=False, create=True)
        self._latest = ocp.CheckpointManager(
            self.workdir / "checkpoints", options=ocp.CheckpointManagerOptions(max_to_keep=keep, **opts),
            item_names=("state", "data", "meta"))
        self._best = ocp.CheckpointManager(
            self.workdir / "best",
            options=ocp.CheckpointManagerOptions(max_to_keep=1, best_fn=lambda m: m["score"], best_mode="max", **opts),
            item_names=("state", "data", "meta"))

    def latest_step(self) -> int | None:
        return self._latest.latest_step()

    def best_step(self) -> int | None:
        steps = self._best.all_steps()
        return max(steps) if steps else None

    def save(self, step: int, state, data_state=None, meta: Mapping | None = None,
             score: float | None = None) -> None:
        """Saves a periodic checkpoint; with `score`, also offers it to the best-checkpoint slot."""
        plain = to_plain(jax.device_get(state))
        meta = dict(meta or {}, step=int(step))
        args = ocp.args.Composite(state=ocp.args.StandardSave(plain), data=ocp.args.JsonSave(_json_safe(data_state)),
                                  meta=ocp.args.JsonSave(meta))
        if step not in self._latest.all_steps():
            self._latest.save(step, args=args, force=True)
        if score is not None:
            meta = dict(meta, score=float(score))
            best_args = ocp.args.Composite(state=ocp.args.StandardSave(plain),
                                           data=ocp.args.JsonSave(_json_safe(data_state)), meta=ocp.args.JsonSave(meta))
            if step not in self._best.all_steps():
                self._best.save(step, args=best_args, metrics={"score": float(score)}, force=True)

    def _restore(self, mgr, step, target):
        where = f"{mgr.directory}/{step}"
        out = mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(), data=ocp.args.JsonRestore(),
                                                        meta=ocp.args.JsonRestore()))
        state = from_plain(out["state"], target, where)
        return state, _json_unsafe(out["data"] or None), dict(out["meta"] or {})

    def restore(self, target, step: int | None = None, best: bool = False):
        """Restores (state, data_state, meta); `target` gives the structure, shapes and dtypes."""
        mgr = self._best if best else self._latest
        if step is None:
            step = self.best_step() if best else self.latest_step()
        if step is None:
            raise FileNotFoundError(f"no checkpoint in {mgr.directory}")
        return self._restore(mgr, step, target)

    def read_meta(self, step: int | None = None, best: bool = False) -> dict:
        mgr = self._best if best else self._latest
        step = (self.best_step() if best else self.latest_step()) if step is None else step
        out = mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
        return dict(out["meta"])

    def close(self):
        self._latest.close()
        self._best.close()


# --------------------------------------------------------------------------
# Inference export
# --------------------------------------------------------------------------


def code_version() -> str:
    """`resad_jax <version> (<git sha>[+dirty])`, the git part when the package is a git checkout."""
    version = getattr(resad_jax, "__version__", "0")
    root = Path(__file__).resolve().parent.parent
    try:
        sha = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=5).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5).stdout.strip()
        if sha:
            return f"resad_jax {version} ({sha}{'+dirty' if dirty else ''})"
    except (OSError, subprocess.SubprocessError):
        pass
    return f"resad_jax {version}"


def export(path: str | Path, config, params, batch_stats, prnorm, *, step: int, score: float | None = None,
           extra: Mapping | None = None, overwrite: bool = False, vocabulary=None) -> Path:
    """Writes an inference checkpoint folder (see the module docstring). Returns its path.

    vocabulary: the ranker vocabulary [V, T, 3] (`load_vocabulary`), written as E/vocabulary.npy.
    Raises FileExistsError when `path` exists and `overwrite` is False."""
    if vocabulary is not None:
        vocabulary = check_vocabulary(vocabulary, config, "vocabulary")
    path = Path(path).absolute()
    if path.exists():
        if not overwrite:
            raise FileExistsError(f"export folder {path} already exists; pass --overwrite (overwrite=True) to replace it")
        shutil.rmtree(path)
    path.mkdir(parents=True)
    tree = {"params": params, "batch_stats": batch_stats, "prnorm": prnorm}
    ckptr = ocp.StandardCheckpointer()
    ckptr.save(path / "variables", to_plain(jax.device_get(tree)))
    ckptr.wait_until_finished()
    ckptr.close()
    (path / "config.json").write_text(config_lib.to_json(config))
    info = {
        "code_version": code_version(),
        "step": int(step),
        "config_name": config.name,
        "config_hash": config_lib.config_hash(config),
        "score": None if score is None else float(score),
        "prnorm": {k: np.asarray(v).tolist() for k, v in flatten_paths(jax.device_get(prnorm)).items()},
    }
    if vocabulary is not None:
        np.save(path / state_lib.VOCABULARY_FILE, vocabulary)
        info["vocabulary_size"] = int(len(vocabulary))
    info.update(extra or {})
    (path / "export.json").write_text(json.dumps(info, indent=2))
    return path


def check_vocabulary(vocabulary, config, where: str) -> np.ndarray:
    """`vocabulary` as float32 [V, T, 3], checked against the config (V = ranker.vocabulary_size, T =
    model.num_poses, finite); a ValueError naming `where` otherwise."""
    v = np.asarray(vocabulary)
    want = (int(config.ranker.vocabulary_size), int(config.model.num_poses), 3)
    if v.shape != want:
        raise ValueError(f"{where}: ranker vocabulary of shape {v.shape}, expected {want} (ranker.vocabulary_size, "
                         "model.num_poses, x / y / heading)")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{where}: the ranker vocabulary holds non-finite values")
    return v.astype(np.float32)


def load_vocabulary(path, config) -> np.ndarray | None:
    """The ranker vocabulary [V, T, 3] of an export or a training workdir (`vocabulary.npy` in it), or
    None when the config has none (ranker.vocabulary_size = 0). A workdir trained before the file
    existed has the vocabulary in its ranker cache (the columns after the body's K_train candidates of
    any row): it is read from there and the file written. FileNotFoundError when neither is there."""
    if int(config.ranker.vocabulary_size) == 0:
        return None
    path = Path(path)
    f = path / state_lib.VOCABULARY_FILE
    if f.is_file():
        return check_vocabulary(np.load(f, allow_pickle=False), config, str(f))
    cache = path / state_lib.RANKER_CACHE_FILE
    if is_export(path) or not cache.is_file():
        raise FileNotFoundError(f"{path}: no {state_lib.VOCABULARY_FILE} (ranker.vocabulary_size="
                                f"{config.ranker.vocabulary_size}){'' if is_export(path) else ' and no ' + cache.name}: "
                                "the ranker vocabulary is written by the ranker stage; export again from a workdir "
                                "trained with this code")
    with np.load(cache, allow_pickle=False) as z:
        vocab = state_lib.write_cache_vocabulary(path, config, z["candidates"], str(cache))
    vocab = check_vocabulary(vocab, config, str(cache))
    print(f"[checkpoint] {path}: ranker vocabulary read from {cache.name}, written to {f.name}", file=sys.stderr)
    return vocab


def is_export(path: str | Path) -> bool:
    p = Path(path)
    return (p / "export.json").is_file() and (p / "variables").is_dir() and (p / "config.json").is_file()


def load_export(path: str | Path, target=None):
    """Loads an export. Returns (config, tree, info) where tree = {"params", "batch_stats", "prnorm"}.

    With `target` (the same dict structure built from the config, e.g. by model init), the restore is
    strict (CheckpointMismatchError lists the differences); without it the raw nested dicts come back.
    """
    path = Path(path).absolute()
    if not is_export(path):
        raise FileNotFoundError(
            f"{path} is not an exported checkpoint (expected variables/, config.json and export.json inside)")
    config = config_lib.from_json((path / "config.json").read_text())
    info = json.loads((path / "export.json").read_text())
    ckptr = ocp.StandardCheckpointer()
    raw = ckptr.restore(path / "variables")
    ckptr.close()
    tree = raw if target is None else from_plain(raw, target, str(path / "variables"))
    return config, tree, info


# --------------------------------------------------------------------------
# Loading for inference (an export or a training workdir)
# --------------------------------------------------------------------------


def _abstract_variables(config, model):
    return jax.eval_shape(lambda k: model.init(config, k), jax.random.PRNGKey(0))


def _prnorm_target(config):
    t = config.model.num_poses
    z = jax.ShapeDtypeStruct((t, 2), jnp.float32)
    return PRNormStats(r_min=z, r_max=z, gamma=float(config.residual.gamma), eps=float(config.residual.eps))


def apply_pick(config, meta: Mapping, path="checkpoint"):
    """`config` with ranker.pick set to the checkpoint meta's "pick" (chosen on val under
    training.choose_pick_on_val; absent otherwise, and `config` is returned unchanged)."""
    pick = meta.get("pick")
    if pick is None:
        return config
    if pick not in ("ranker", "decoder") or not config.ranker.enabled:
        raise ValueError(f"{path}: checkpoint meta 'pick'={pick!r}: expected 'ranker' or 'decoder' with "
                         f"ranker.enabled (it is {config.ranker.enabled})")
    if pick == config.ranker.pick:
        return config
    print(f"[checkpoint] {path}: picking with the {pick} (chosen on val, training.choose_pick_on_val)",
          file=sys.stderr)
    return config_lib.override(config, "ranker.pick", pick)


def load_for_inference(path, model_factory=None):
    """(config, variables {"params", "batch_stats"}, prnorm, info) from an export or a training workdir.

    A workdir gives its best checkpoint (highest validation score) or else its latest, with the body's
    moving average when it was trained with one (training.ema_decay). Restores are
    strict: a checkpoint that does not match the model built from its config raises
    CheckpointMismatchError listing the missing / unexpected / mismatched keys.
    """
    path = Path(path)
    if is_export(path):
        config = config_lib.from_json((path / "config.json").read_text())
        model = (model_factory or default_model)(config)
        abstract = _abstract_variables(config, model)
        target = {"params": abstract["params"], "batch_stats": abstract.get("batch_stats") or {},
                  "prnorm": _prnorm_target(config)}
        _, tree, info = load_export(path, target)
        info = dict(info, source="export", path=str(path))
        return config, {"params": tree["params"], "batch_stats": tree["batch_stats"]}, tree["prnorm"], info
    if (path / "config.json").is_file() and ((path / "checkpoints").is_dir() or (path / "best").is_dir()):
        config = config_lib.from_json((path / "config.json").read_text())
        model = (model_factory or default_model)(config)
        target = state_lib.abstract_train_state(config, model)
        mgr = CheckpointManager(path, max(config.training.keep_checkpoints, 1))
        try:
            best = mgr.best_step() is not None
            state, _, meta = mgr.restore(target, best=best)
        finally:
            mgr.close()
        config = apply_pick(config, meta, path)
        info = dict(meta, source="workdir-best" if best else "workdir-latest", path=str(path),
                    code_version=code_version(), config_hash=config_lib.config_hash(config))
        return config, state_lib.inference_variables(state), state.prnorm, info
    raise FileNotFoundError(f"{path}: neither an exported checkpoint (export.json, variables/, config.json) "
                            f"nor a training workdir (config.json + checkpoints/)")


def export_from_workdir(workdir, out, *, best: bool | None = None, overwrite: bool = False, model_factory=None) -> Path:
    """Exports the best (default when a validation ran, else the latest) train state of `workdir`."""
    workdir = Path(workdir)
    if Path(out).exists() and not overwrite:
        raise FileExistsError(f"export folder {out} already exists; pass --overwrite (overwrite=True) to replace it")
    config, variables, prnorm, info = load_for_inference(workdir, model_factory)
    if best is False:
        mgr = CheckpointManager(workdir, max(config.training.keep_checkpoints, 1))
        try:
            target = state_lib.abstract_train_state(config, (model_factory or default_model)(config))
            state, _, info = mgr.restore(target)
        finally:
            mgr.close()
        variables, prnorm = state_lib.inference_variables(state), state.prnorm
        config = apply_pick(config_lib.from_json((workdir / "config.json").read_text()), info, workdir)
    return export(out, config, variables["params"], variables["batch_stats"], prnorm, step=int(info.get("step", 0)),
                  score=info.get("score"), extra={"source": str(workdir)}, overwrite=overwrite,
                  vocabulary=_workdir_vocabulary(workdir, config))


def _workdir_vocabulary(workdir, config):
    """`load_vocabulary` of a workdir for its export; None with a warning when the ranker stage has not
    written it yet (an export taken before that stage: it cannot rank the vocabulary at inference)."""
    try:
        return load_vocabulary(workdir, config)
    except FileNotFoundError as err:
        warnings.warn(f"exporting without the ranker vocabulary: {err}", stacklevel=3)
        return None


# --------------------------------------------------------------------------
# Names that moved (importable from here for one release)
# --------------------------------------------------------------------------

_MOVED = {"main": "resad_jax.export", "_default_model": ("resad_jax.model.factory", "default_model")}


__getattr__ = deprecation.forwarder(__name__, _MOVED)


if __name__ == "__main__":
    # The old command, `python -m resad_jax.checkpoint export --workdir W --out E ...`, for one release.
    # Only when run as a program (never on import), so not an import edge of this module.
    from resad_jax.export import main

    warnings.warn("`python -m resad_jax.checkpoint export` is now `python -m resad_jax.export`",
                  DeprecationWarning, stacklevel=1)
    raise SystemExit(main(sys.argv[1:]))
