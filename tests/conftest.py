"""Shared fixtures: the real WOMD samples and golden reference outputs in ../shared/data/womd."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

WOMD_DIR = Path(os.environ.get("OFMPNET_WOMD_SAMPLES", Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "womd")).resolve()


@pytest.fixture(scope="session")
def womd_dir() -> Path:
    """The folder of real WOMD samples; tests that need it skip, saying why, when it is absent."""
    if not (WOMD_DIR / "golden").is_dir():
        pytest.skip(f"real WOMD samples not found at {WOMD_DIR} (set OFMPNET_WOMD_SAMPLES)")
    return WOMD_DIR
