"""The one-way house (#15): no import cycle and no function-level project import in any module of
`resad_jax` (the benchmark scripts under `resad_jax/benchmarks/` included), `resad_jax.pdm` standalone (geometry, numpy and jax only), and the top
layers in one direction: model -> training (its state module first) -> checkpoint -> evaluation -> experiment.

The scan reads the source (ast), so it sees imports that never run in a test. Two kinds of
function-level import stay allowed: a module-level `__getattr__` (PEP 562: the lazy public names of
`pdm/__init__.py` and the deprecated old names a module forwards to where they moved, which may lie
downstream), and the entries of `ALLOWED` below, each with its reason. A module-level
`if __name__ == "__main__":` block counts as a function named `__main__` (it runs only when the file
is run as a program, but an import there is still hidden from a reader of the module's top).
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "resad_jax"
SCANNED = ("pdm", "data")  # subpackages held to the pdm / data rules below
EXEMPT = ()  # subpackages left out of the function-level rule (none)

# (file relative to resad_jax/, function) -> why its project import must stay lazy
ALLOWED = {
    ("data/synthetic/__main__.py", "main"): "CLI: the statistics load jax, which must not be loaded before "
                                            "`generate` forks its workers (a fork after jax started its threads "
                                            "can deadlock)",
    ("checkpoint.py", "__main__"): "the old command `python -m resad_jax.checkpoint export ...`, kept for one "
                                   "release: runs the export CLI (resad_jax.export, which imports checkpoint) "
                                   "only when checkpoint.py is run as a program, never on import",
    ("baselines.py", "__main__"): "the old command `python -m resad_jax.baselines ...`, kept for one release: "
                                  "runs the baselines CLI (resad_jax.benchmarks.baselines, which imports "
                                  "baselines) only when baselines.py is run as a program, never on import",
    ("deprecation.py", "forwarder"): "the one PEP 562 forwarder of moved names (the `__getattr__` it returns): "
                                     "imports a moved name's new home only when the old name is asked for, "
                                     "as every module-level `__getattr__` shim",
    ("pdm/deprecation.py", "forwarder"): "pdm's copy of deprecation.forwarder (pdm imports only geometry), for "
                                         "pdm.scene and pdm.metrics_v2: the same lazy import of a new home",
    ("benchmarks/pipeline.py", "main"): "resad_jax.data.pipeline loads jax, and main sets JAX_PLATFORMS=cpu (the "
                                        "benchmark measures the CPU pipeline) before jax reads it at import",
    ("benchmarks/pipeline.py", "_throughput"): "the same import as main's (data.pipeline loads jax; after main "
                                               "has set JAX_PLATFORMS)",
}

# The top layers, lowest first: each may import only those before it (and everything below them). A
# module belongs to the layer of its longest prefix here (`resad_jax.training.step` to training).
TOP_LAYERS = ("resad_jax.training.state", "resad_jax.training", "resad_jax.checkpoint",
              "resad_jax.export", "resad_jax.evaluation", "resad_jax.experiment")


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _resolve(node, module: str, is_package: bool) -> list[str]:
    """Project modules an import statement names (absolute `resad_jax...` or relative)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names if a.name.split(".")[0] == "resad_jax"]
    if node.level:
        base = module.split(".") if is_package else module.split(".")[:-1]
        base = base[: len(base) - (node.level - 1)]
        mod = ".".join(base + ([node.module] if node.module else []))
    else:
        mod = node.module or ""
    if mod.split(".")[0] != "resad_jax":
        return []
    # `from pkg import sub` imports the submodule pkg.sub when there is one
    out = [mod]
    for a in node.names:
        sub = f"{mod}.{a.name}"
        if (ROOT / Path(*sub.split("."))).with_suffix(".py").exists() or (ROOT / Path(*sub.split("."))).is_dir():
            out.append(sub)
    return out


def _is_main_block(node) -> bool:
    """`if __name__ == "__main__":`"""
    t = node.test if isinstance(node, ast.If) else None
    return (isinstance(t, ast.Compare) and isinstance(t.left, ast.Name) and t.left.id == "__name__"
            and len(t.comparators) == 1 and isinstance(t.comparators[0], ast.Constant)
            and t.comparators[0].value == "__main__")


def _is_dynamic_import(node) -> bool:
    f = node.func if isinstance(node, ast.Call) else None
    return (isinstance(f, ast.Attribute) and f.attr == "import_module") or (isinstance(f, ast.Name) and f.id == "__import__")


def _scan(path: Path):
    """(module-level project imports, [(function, line, what)] function-level project imports, the
    modules those name) -- imports in a module-level `__getattr__` are in neither."""
    module = _module_name(path)
    is_package = path.name == "__init__.py"
    tree = ast.parse(path.read_text(), filename=str(path))
    top, inner, lazy = set(), [], set()

    def visit(node, func, top_getattr):
        for ch in ast.iter_child_nodes(node):
            f = func
            if isinstance(ch, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                f = getattr(ch, "name", "<lambda>") if func is None else func
                if func is None and node is tree and getattr(ch, "name", "") == "__getattr__":
                    visit(ch, f, True)
                    continue
            elif func is None and node is tree and _is_main_block(ch):
                f = "__main__"
            if isinstance(ch, (ast.Import, ast.ImportFrom)):
                mods = _resolve(ch, module, is_package)
                if mods and f is None:
                    top.update(mods)
                elif mods and not top_getattr:
                    inner.append((f, ch.lineno, ", ".join(mods)))
                    lazy.update(mods)
            elif f is not None and not top_getattr and _is_dynamic_import(ch):
                inner.append((f, ch.lineno, "importlib.import_module / __import__"))
            visit(ch, f, top_getattr)

    visit(tree, None, False)
    return top, inner, lazy


def _files(subpackages=SCANNED):
    for sub in subpackages:
        yield from sorted((PACKAGE / sub).rglob("*.py"))


def _all_files():
    """Every module of resad_jax but the EXEMPT subpackages."""
    for path in sorted(PACKAGE.rglob("*.py")):
        if path.relative_to(PACKAGE).parts[0] not in EXEMPT:
            yield path


def test_no_function_level_project_import():
    bad = []
    for path in _all_files():
        rel = path.relative_to(PACKAGE).as_posix()
        for func, line, what in _scan(path)[1]:
            if (rel, func) not in ALLOWED:
                bad.append(f"resad_jax/{rel}:{line} in {func}(): imports {what}")
    assert not bad, "function-level project imports (move them to the top; a cycle needs a new layer):\n" + "\n".join(bad)


def test_scan_sees_function_level_and_relative_imports(tmp_path, monkeypatch):
    """The scan can fail: a lazy import in a function (absolute, relative or importlib) is found, one in
    a module-level `__getattr__` is not."""
    pkg = tmp_path / "resad_jax" / "pdm"
    pkg.mkdir(parents=True)
    (tmp_path / "resad_jax" / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text("")
    (pkg / "scene.py").write_text("")
    src = textwrap.dedent("""
        import importlib
        from resad_jax.pdm import scene

        def f():
            from resad_jax.pdm import scene as S

        class C:
            def g(self):
                from . import scene

        def h():
            return importlib.import_module("resad_jax.pdm.scene")

        def __getattr__(name):
            from resad_jax.pdm import scene
            return importlib.import_module("resad_jax.pdm.scene")
    """)
    (pkg / "m.py").write_text(src)
    monkeypatch.setitem(globals(), "ROOT", tmp_path)
    top, inner, _ = _scan(pkg / "m.py")
    assert "resad_jax.pdm.scene" in top
    assert [(f, line) for f, line, _ in inner] == [("f", 6), ("g", 10), ("h", 13)]
    (pkg / "cli.py").write_text('import sys\nif __name__ == "__main__":\n    from resad_jax.pdm import scene\n')
    top, inner, _ = _scan(pkg / "cli.py")
    assert not top and [(f, line) for f, line, _ in inner] == [("__main__", 3)]


def _graph():
    """Project imports of every module of resad_jax, module- and function-level (importing `a.b.c`
    runs `a.b` too); the `ALLOWED` lazy imports and those of `__getattr__` shims are left out."""
    graph = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        name = _module_name(path)
        rel = path.relative_to(PACKAGE).as_posix()
        top, inner, _ = _scan(path)
        mods = set(top)
        for func, _, what in inner:
            if (rel, func) not in ALLOWED and not what.startswith("importlib"):
                mods.update(what.split(", "))
        deps = set()
        for mod in mods:
            parts = mod.split(".")
            deps.update(".".join(parts[:i]) for i in range(2, len(parts) + 1))
        # a submodule needs its parent packages, which may import it back: not a cycle
        parts = name.split(".")
        deps -= {".".join(parts[:i]) for i in range(1, len(parts) + 1)}
        graph[name] = deps
    return graph


def _cycles(graph, nodes):
    """Strongly connected components with more than one module (Tarjan), among `nodes`."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def strong(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in nodes:
                continue
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(nodes):
        if v not in index:
            strong(v)
    return out


def test_no_import_cycle():
    """None in the whole package (benchmarks included, with their lazy imports as edges)."""
    graph = _graph()
    cycles = _cycles(graph, set(graph))
    assert not cycles, f"import cycles: {cycles}"


def _top_layer(module: str) -> int:
    """Index in TOP_LAYERS of the module's longest prefix there; -1 for a module below them all."""
    hits = [i for i, prefix in enumerate(TOP_LAYERS) if module == prefix or module.startswith(prefix + ".")]
    return max(hits, key=lambda i: len(TOP_LAYERS[i])) if hits else -1


def test_top_layers_import_downward():
    """training.state -> training -> checkpoint -> export -> evaluation -> experiment: no module of
    these (every module of the training package included) imports one of a later layer (training imports
    neither checkpoint nor evaluation; the state imports nothing else of training; checkpoint and
    evaluation import of training only the state)."""
    graph = _graph()
    bad = [f"{m} imports {d}" for m in sorted(graph) if _top_layer(m) >= 0
           for d in sorted(graph[m]) if _top_layer(d) > _top_layer(m)]
    assert not bad, "imports against the layer direction:\n" + "\n".join(bad)
    assert {m for m in graph if m.startswith("resad_jax.training.")} >= {
        "resad_jax.training.state", "resad_jax.training.step", "resad_jax.training.ranker_cache"}
    for mod in ("resad_jax.checkpoint", "resad_jax.evaluation"):
        # importing the state runs the package's __init__ (a parent, always imported): not a use of training
        used = {d for d in graph[mod] if d.startswith("resad_jax.training")} - {"resad_jax.training"}
        assert used <= {"resad_jax.training.state"}, f"{mod} imports {sorted(used)}"
    assert _top_layer("resad_jax.training.step") == 1 and _top_layer("resad_jax.training.state") == 0
    assert _top_layer("resad_jax.model.resad") == -1


def test_library_parses_no_arguments():
    """The argument parsing lives in train.py, evaluate.py, resad_jax.export and the benchmark scripts (#15)."""
    files = sorted((PACKAGE / "training").glob("*.py"))
    files += [PACKAGE / f"{mod}.py" for mod in ("checkpoint", "evaluation", "experiment", "model_adapter", "baselines")]
    assert PACKAGE / "training" / "step.py" in files
    for path in files:
        mod = path.relative_to(PACKAGE).with_suffix("").as_posix()
        tree = ast.parse(path.read_text())
        names = {a.name for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom)) for a in n.names}
        names |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
        assert "argparse" not in names, f"resad_jax/{mod}.py imports argparse"


def test_no_import_cycle_in_pdm_and_data():
    graph = _graph()
    # pdm, data and what they import (geometry, config, residual)
    nodes = {m for m in graph if m.split(".")[1:2] and m.split(".")[1] in SCANNED}
    nodes |= {d for m in list(nodes) for d in graph[m]}
    cycles = _cycles(graph, nodes)
    assert not cycles, f"import cycles: {cycles}"
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}, {"a", "b", "c", "d"}) == [["a", "b", "c"]]


def test_pdm_imports_only_geometry():
    """Statically: every project import in resad_jax/pdm/ is resad_jax.geometry or resad_jax.pdm.*."""
    bad = []
    for path in _files(("pdm",)):
        for mod in _scan(path)[0]:
            if mod != "resad_jax" and mod != "resad_jax.geometry" and not mod.startswith("resad_jax.pdm"):
                bad.append(f"{path.relative_to(ROOT)}: {mod}")
    assert not bad, f"resad_jax.pdm imports outside geometry: {bad}"


def test_pdm_standalone_at_runtime():
    """Importing the scorer (all of it: the lazy public names, score, the CLI module) loads no
    experiment config, data or model module."""
    code = textwrap.dedent("""
        import importlib, json, sys
        import resad_jax.pdm as pdm
        pdm.score_trajectories, pdm.scene_from_json, pdm.ScoringConfig  # the lazy public names
        for m in ("score", "pdm_closed", "metrics_v2", "tables", "__main__"):
            importlib.import_module("resad_jax.pdm." + m)
        print(json.dumps(sorted(k for k in sys.modules if k.startswith("resad_jax"))))
    """)
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert res.returncode == 0, res.stderr
    loaded = set(json.loads(res.stdout.strip().splitlines()[-1]))
    assert {"resad_jax.pdm.score", "resad_jax.pdm.scene", "resad_jax.pdm.__main__"} <= loaded
    outside = sorted(m for m in loaded if m not in ("resad_jax", "resad_jax.geometry") and not m.startswith("resad_jax.pdm"))
    assert not outside, f"importing resad_jax.pdm loaded {outside}"


def test_config_and_synthetic_world_stay_jax_free():
    """`resad_jax.config` (which re-exports pdm's ScoringConfig) and the synthetic generator (which forks
    its workers only while jax is not loaded) import pdm.config / pdm.constants without jax."""
    code = ("import sys, resad_jax.config, resad_jax.data.synthetic, resad_jax.pdm.constants; "
            "from resad_jax.config import ScoringConfig; from resad_jax.pdm.config import ScoringConfig as S; "
            "assert ScoringConfig is S; print('jax' in sys.modules)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "False"


def test_moved_names_warn_and_forward():
    import warnings

    from resad_jax.data import synthetic
    from resad_jax.data.synthetic import stats as synthetic_stats
    from resad_jax.pdm import metrics_v2, score

    for mod, new, names in ((metrics_v2, score, ("score_v2", "epdms", "human_penalty_filter")),
                            (synthetic, synthetic_stats, ("dataset_stats", "expert_pdm_scores", "format_stats",
                                                          "scene_behaviour", "BEHAVIOURS", "PDMS_OK", "EP_FAIL"))):
        for name in names:
            with pytest.warns(DeprecationWarning, match=f"{mod.__name__}.{name} moved to {new.__name__}.{name}"):
                assert getattr(mod, name) is getattr(new, name)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        from resad_jax.config import ScoringConfig
        from resad_jax.data import navsim
        from resad_jax.data.format import read_jpeg, read_log, read_pcd
        from resad_jax.pdm.config import ScoringConfig as S

        assert ScoringConfig is S and navsim.read_jpeg is read_jpeg and navsim.read_pcd is read_pcd
        assert navsim.read_log is read_log
    with pytest.warns(DeprecationWarning) as record:
        metrics_v2.score_v2
    assert record[0].filename == __file__  # the warning names the line that used the old name
    with pytest.raises(AttributeError):
        metrics_v2.no_such_name


def test_old_synthetic_modules_warn_and_forward():
    """The modules of the synthetic world moved into `resad_jax.data.synthetic` (#15); the old module
    paths forward every name of the new modules for one release, and so does the package for the
    command line's `main` (now in its `__main__`)."""
    import importlib

    from resad_jax.data import synthetic
    from resad_jax.data.synthetic import __main__ as cli

    for old, names in (("world", ("WorldMap", "TURN_LEFT", "LANES_PER_DIR")),
                       ("sim", ("simulate", "SCENARIOS", "EGO_HEIGHT")),
                       ("render", ("CameraRig", "Lidar", "_cuboid")),
                       ("stats", ("dataset_stats", "scene_behaviour", "BEHAVIOURS"))):
        shim = importlib.import_module(f"resad_jax.data.synthetic_{old}")
        new = importlib.import_module(f"resad_jax.data.synthetic.{old}")
        for name in names:
            with pytest.warns(DeprecationWarning, match=f"{shim.__name__}.{name} moved to {new.__name__}.{name}"):
                assert getattr(shim, name) is getattr(new, name)
        with pytest.raises(AttributeError):
            shim.no_such_name
    with pytest.warns(DeprecationWarning, match="resad_jax.data.synthetic.main moved to "
                                                "resad_jax.data.synthetic.__main__.main"):
        assert synthetic.main is cli.main
    with pytest.raises(AttributeError):
        synthetic.no_such_name


def test_top_layer_moved_names_warn_and_forward():
    """The names the top layers moved (#15) still import from their old modules for one release."""
    from resad_jax import checkpoint, evaluation, experiment, export, model_adapter, training
    from resad_jax.model import factory, resad
    from resad_jax.pdm import score
    from resad_jax.training import state

    moved = [(training, state, n) for n in ("TrainState", "StepPlan", "make_step_plan", "make_optimizer",
                                            "clip_by_group_norm", "param_labels", "create_train_state")]
    moved += [(training, factory, "default_model"), (model_adapter, factory, "default_model"),
              (model_adapter, resad, "ResADModel"), (training, score, "score_candidates"),
              (training, experiment, "train_and_evaluate"), (training, experiment, "_check_workdir_config"),
              (evaluation, checkpoint, "load_for_inference"), (checkpoint, export, "main")]
    for old, new, name in moved:
        with pytest.warns(DeprecationWarning, match=f"{old.__name__}.{name} moved to {new.__name__}.{name}"):
            assert getattr(old, name) is getattr(new, name)
    with pytest.warns(DeprecationWarning, match="resad_jax.evaluation._abstract_train_state moved to "
                                                "resad_jax.training.state.abstract_train_state"):
        assert evaluation._abstract_train_state is state.abstract_train_state
    with pytest.warns(DeprecationWarning, match="resad_jax.checkpoint._default_model moved to "
                                                "resad_jax.model.factory.default_model"):
        assert checkpoint._default_model is factory.default_model
    for name in ("_abstract_variables", "_prnorm_target"):
        with pytest.warns(DeprecationWarning, match=f"resad_jax.evaluation.{name} moved to resad_jax.checkpoint.{name}"):
            assert getattr(evaluation, name) is getattr(checkpoint, name)
    with pytest.warns(DeprecationWarning, match="resad_jax.evaluation._zeros_prnorm moved to "
                                                "resad_jax.training.state.zeros_prnorm"):
        assert evaluation._zeros_prnorm is state.zeros_prnorm
    with pytest.warns(DeprecationWarning, match="resad_jax.evaluation.main moved to evaluate.py") as record:
        main = evaluation.main
    assert record[0].filename == __file__  # the warning names the line that used the old name
    with pytest.warns(DeprecationWarning, match="resad_jax.evaluation.build_parser moved to evaluate.py"):
        args = evaluation.build_parser().parse_args(["--checkpoint", "c", "--out", "o", "--k-sweep", "1,2"])
    assert callable(main) and args.checkpoint == "c" and args.k_sweep == "1,2"
    for mod in (training, evaluation, checkpoint, model_adapter):
        with pytest.raises(AttributeError):
            mod.no_such_name


def test_old_training_modules_warn_and_forward():
    """`resad_jax.state` and `resad_jax.losses` moved into the `resad_jax.training` package (#15); the old
    module paths forward every name of the new modules for one release. The package itself keeps the
    public names `resad_jax.training` had as a module, without a warning."""
    import importlib
    import warnings

    from resad_jax import training
    from resad_jax.training import ranker_cache, sharding, step

    for old, names in (("state", ("TrainState", "make_optimizer", "abstract_train_state", "_gated")),
                       ("losses", ("diffusion_loss", "agent_loss", "ranker_loss", "_bce_with_logits"))):
        shim = importlib.import_module(f"resad_jax.{old}")
        new = importlib.import_module(f"resad_jax.training.{old}")
        for name in names:
            with pytest.warns(DeprecationWarning, match=f"{shim.__name__}.{name} moved to {new.__name__}.{name}"):
                assert getattr(shim, name) is getattr(new, name)
        with pytest.raises(AttributeError):
            shim.no_such_name
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert training.make_train_step is step.make_train_step and training.check_finite is step.check_finite
        assert training.build_ranker_cache is ranker_cache.build_ranker_cache
        assert training.make_mesh is sharding.make_mesh and training.losses.ranker_loss is training.ranker_loss
        for name in training.__all__:
            getattr(training, name)


def test_pdm_scene_moved_names_warn_and_forward():
    """pdm/scene.py is the ScoringScene pytree only (#15); the names it held before still import from
    it for one release: the build from pdm.build, padding / stacking from pdm.batch, the host polygon
    geometry from resad_jax.geometry (renamed), the constants it re-exported from pdm.constants."""
    import re
    import warnings

    from resad_jax import geometry
    from resad_jax.pdm import batch, build, constants, edge_grid, route, scene

    moved = [(build, n, n) for n in ("BASE_SIZES", "bucket_size", "scene_from_json", "candidate_arrays",
                                     "synthesize_history")]
    moved += [(route, n, n) for n in ("correct_route", "ego_corners_np")]
    moved += [(edge_grid, n, n) for n in ("edge_grid", "GRID_MARGIN", "GRID_PAD")]
    moved += [(batch, n, n) for n in ("pad_scene", "common_sizes", "stack_scenes", "with_pdm_closed",
                                      "align_pdm_closed")]
    moved += [(geometry, "TOUCH_EPS", "TOUCH_EPS"), (geometry, "BOX_MARGIN", "BOX_MARGIN"),
              (geometry, "_PolySet", "PolygonSet"), (geometry, "_point_in_set", "point_in_polygon_set"),
              (geometry, "_point_set_distance", "point_polygon_set_distance"),
              (geometry, "_set_polygon_distance", "polygon_set_distance"),
              (geometry, "_set_touches_polygon", "polygon_set_touches")]
    moved += [(constants, n, n) for n in ("AGENT_TYPES", "ALL_TYPES", "AREA_CARPARK", "AREA_INTERSECTION",
                                          "AREA_ROADBLOCK", "DEFAULT_SPEED_LIMIT", "EGO_FRONT_LENGTH", "EGO_LENGTH",
                                          "EGO_REAR_AXLE_TO_CENTER", "EGO_REAR_LENGTH", "EGO_WHEEL_BASE",
                                          "EGO_WIDTH", "MAP_RADIUS", "STATIC_TYPES")]
    for new_mod, old, new in moved:
        with pytest.warns(DeprecationWarning,
                          match=re.escape(f"resad_jax.pdm.scene.{old} moved to {new_mod.__name__}.{new}")):
            assert getattr(scene, old) is getattr(new_mod, new)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for name in ("ScoringScene", "SceneError", "ARRAY_FIELDS", "SIZE_FIELDS", "scene_sizes",
                     "NUM_REFERENCE_POSES", "grid_index_dtype"):
            getattr(scene, name)
    with pytest.raises(AttributeError):
        scene.no_such_name


def test_old_export_command_still_works(tmp_path):
    """`python -m resad_jax.checkpoint export` (README before #15) and `python -m resad_jax.export`
    parse the same flags (a missing workdir: exit status 2 with the message, no traceback)."""
    for cmd in (["-m", "resad_jax.export"], ["-m", "resad_jax.checkpoint", "export"]):
        res = subprocess.run([sys.executable, *cmd, "--workdir", str(tmp_path / "none"), "--out", str(tmp_path / "e")],
                             capture_output=True, text=True, cwd=ROOT, timeout=300)
        assert res.returncode == 2, (cmd, res.stderr)
        assert "export: " in res.stderr and "Traceback" not in res.stderr, res.stderr


# The README's Layout picture, bottom first: a module may import only modules of its own level or below.
# (Shims that only forward moved names, `model_adapter`, `data_source`, `state` and `losses`, import nothing
# at module top.)
README_LEVELS = (
    ("resad_jax.geometry", "resad_jax.residual", "resad_jax.diffusion", "resad_jax.assignment", "resad_jax.progress",
     "resad_jax.deprecation"),
    ("resad_jax.pdm",),
    ("resad_jax.config",),
    ("resad_jax.data", "resad_jax.compile_cache"),  # compile_cache finds its folder through data.scoring's cache root
    ("resad_jax.model",),
    ("resad_jax.training.state",),
    ("resad_jax.training",),
    ("resad_jax.checkpoint",),
    ("resad_jax.export", "resad_jax.viz", "resad_jax.baselines"),
    ("resad_jax.evaluation",),
    ("resad_jax.experiment",),
    ("resad_jax.benchmarks", "resad_jax.model_adapter", "resad_jax.data_source",  # shims: top, lazy forwarding only
     "resad_jax.state", "resad_jax.losses"),
)


def _readme_level(module: str) -> int:
    best = None
    for i, group in enumerate(README_LEVELS):
        for prefix in group:
            if module == prefix or module.startswith(prefix + "."):
                if best is None or len(prefix) > best[1]:
                    best = (i, len(prefix))
    return -1 if best is None else best[0]


def test_imports_follow_the_readme_layout_picture():
    """Every project import goes down (or sideways within a level of) the README's Layout picture,
    so the picture is the code's shape, not a wish."""
    graph = _graph()
    unplaced = sorted(m for m in graph if m != "resad_jax" and _readme_level(m) < 0)
    assert not unplaced, f"modules missing from README_LEVELS (place them in the README picture too): {unplaced}"
    up = [f"{m} (level {_readme_level(m)}) imports {d} (level {_readme_level(d)})"
          for m in sorted(graph) if m != "resad_jax" for d in sorted(graph[m])
          if d != "resad_jax" and _readme_level(d) > _readme_level(m)]
    assert not up, "imports against the README's Layout picture:\n" + "\n".join(up)
    readme = (ROOT / "README.md").read_text()
    for name in ("experiment.py", "evaluation.py", "checkpoint.py", "training/", "state.py", "model/", "data/",
                 "config.py", "pdm/", "geometry.py"):
        assert f" {name} " in readme.split("## Layout", 1)[1].split("```")[1], name
