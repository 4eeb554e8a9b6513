"""Shared fixtures: where the real data and nuPlan's metric fixtures live.

Tests that need ``../shared/data`` skip with a clear reason only when it is absent; set
DIFFPLAN_DATA (and DIFFPLAN_FIXTURES) to read them from elsewhere.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _resolve(env: str, default: Path) -> Path:
    return Path(os.environ.get(env, str(default))).resolve()


DATA_ROOT = _resolve("DIFFPLAN_DATA", REPO.parent / "shared" / "data")
FIXTURES_ROOT = _resolve("DIFFPLAN_FIXTURES", REPO.parent / "shared" / "fixtures")


@pytest.fixture(scope="session")
def data_root() -> Path:
    if not DATA_ROOT.is_dir():
        pytest.skip(f"real driving data not found at {DATA_ROOT} (set DIFFPLAN_DATA)")
    return DATA_ROOT


@pytest.fixture(scope="session")
def fixtures_root() -> Path:
    if not FIXTURES_ROOT.is_dir():
        pytest.skip(f"nuPlan metric fixtures not found at {FIXTURES_ROOT} (set DIFFPLAN_FIXTURES)")
    return FIXTURES_ROOT
