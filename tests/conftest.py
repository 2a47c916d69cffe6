"""Shared test fixtures.

`shared_dir` is the workplace's `shared/` folder (design notes and official NAVSIM fixtures):
`$RESAD_SHARED` if set, else `../shared` next to the repository, else `/work/shared`.
"""

import faulthandler
import os
import sys
from pathlib import Path

import pytest

TEST_TIMEOUT_S = 900


@pytest.fixture(autouse=True)
def _hang_watchdog():
    """A test that runs longer than TEST_TIMEOUT_S dumps every thread's stack and ends the run
    (a hang becomes a fast, diagnosable failure instead of a CI timeout)."""
    faulthandler.dump_traceback_later(TEST_TIMEOUT_S, exit=True, file=sys.stderr)
    yield
    faulthandler.cancel_dump_traceback_later()


@pytest.fixture(autouse=True, scope="session")
def _hermetic_caches(tmp_path_factory):
    """Tests write the scoring cache into a session folder (not ~/.cache), and JAX's persistent
    compilation cache goes to a fresh session folder too.

    The session compilation cache is what lets tests share compiled programs: the same program
    traced from different Python functions (a lambda in each test, `score_trajectories_jit` called
    with other keyword arguments, a new `jax.jit` wrapper) misses JAX's in-memory caches but has the
    same HLO, so the second one is read from disk (~10x cheaper than an XLA compile on CPU). It
    starts empty every session, so no test depends on an earlier run. `RESAD_COMPILE_CACHE` stays
    "off": `compile_cache.enable` (train / evaluate) does not move the folder, and subprocesses a
    test starts compile without a cache unless the test turns it on itself."""
    import jax

    old = {k: os.environ.get(k) for k in ("RESAD_CACHE_DIR", "RESAD_COMPILE_CACHE")}
    old_jax = jax.config.jax_compilation_cache_dir
    os.environ["RESAD_CACHE_DIR"] = str(tmp_path_factory.mktemp("resad_cache"))
    os.environ["RESAD_COMPILE_CACHE"] = "off"
    jax.config.update("jax_compilation_cache_dir", str(tmp_path_factory.mktemp("jax_compile")))
    yield
    jax.config.update("jax_compilation_cache_dir", old_jax)
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


REPO = Path(__file__).resolve().parent.parent


def find_shared_dir() -> Path | None:
    candidates = []
    if os.environ.get("RESAD_SHARED"):
        candidates.append(Path(os.environ["RESAD_SHARED"]))
    candidates += [REPO.parent / "shared", Path("/work/shared")]
    for c in candidates:
        if (c / "fixtures").is_dir():
            return c
    return None


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    d = find_shared_dir()
    if d is None:
        pytest.skip("the shared/ fixtures folder was not found (set RESAD_SHARED=/path/to/shared)")
    return d


@pytest.fixture(scope="session")
def fixtures_dir(shared_dir) -> Path:
    return shared_dir / "fixtures"
