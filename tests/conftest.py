"""Shared pytest fixtures."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def rum_dir() -> Path:
    """The folder of real RUM validation paths (`testpaths_*_d_v0.pkl`):
    `$HANDPLAN_RUM_DIR`, else `<repo>/../shared/data/rum/validation`."""
    env = os.environ.get("HANDPLAN_RUM_DIR")
    path = Path(env) if env else REPO.parent / "shared" / "data" / "rum" / "validation"
    if not path.is_dir() or not any(path.glob("testpaths_*.pkl")):
        pytest.skip(f"RUM validation files not found at {path} (set HANDPLAN_RUM_DIR to the folder)")
    return path
