"""Shared test fixtures.

`shared_dir` is the workplace's `shared/` folder (design notes and official NAVSIM fixtures):
`$RESAD_SHARED` if set, else `../shared` next to the repository, else `/work/shared`.
"""

import os
from pathlib import Path

import pytest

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
