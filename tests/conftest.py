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
