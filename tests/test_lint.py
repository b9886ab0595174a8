"""Static checks of the whole tree with ruff's pyflakes rules (pyproject.toml [tool.ruff.lint]):
an undefined name (a merge once left a subscription, naming variables of another function,
inside a callback of services/lab/monitor.py: a NameError only when a contact came), an
unused import or a dead assignment fails here, before any lab has to run into it."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_the_tree_has_no_undefined_names_unused_imports_or_dead_assignments():
    run = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", "--output-format", "concise",
                          "common", "services", "tests", "bench"], cwd=REPO, capture_output=True, text=True)
    assert run.returncode == 0, run.stdout + run.stderr
