"""Fixtures shared by test modules."""
from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    """DIR/run.mcap of the session's one loopback-lab run (tests/run_helpers.py), for the
    analyze, replay and recover tests."""
    from tests.run_helpers import lab_recording

    return lab_recording(tmp_path_factory)
