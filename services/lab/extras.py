"""Which pyproject extra provides which optional package (one extra per machine role).

A robot host installs `covfleet[bridge]` only, so a command it does not need (e.g. `covfleet
analyze`, which needs matplotlib) fails with a ModuleNotFoundError; the CLI turns that into a
message naming the extra to install (missing_extra_message) and exit status 2.
"""
from __future__ import annotations

# top-level module -> (extra, distribution pip installs); keep in step with pyproject.toml
EXTRA_FOR_MODULE: dict[str, tuple[str, str]] = {
    "cv2": ("tracker", "opencv-python-headless"),
    "serial": ("bridge", "pyserial"),
    "daqp": ("bridge", "daqp"),
    "mcap": ("recorder", "mcap"),
    "matplotlib": ("analysis", "matplotlib"),
    "foxglove": ("view", "foxglove-sdk"),
}

# deploy/install.sh ROLE installs these extras (and enables that role's units)
ROLE_EXTRAS: dict[str, tuple[str, ...]] = {
    "router": (),
    "planner": ("recorder",),          # planner + recorder units
    "camera": ("tracker",),
    "robot-host": ("bridge",),
}


def install_hint(module: str, extra: str | None = None) -> str:
    """`pip install 'covfleet[EXTRA]'` for the optional `module`: its own extra (EXTRA_FOR_MODULE),
    or `extra` when the caller's role has the package in that one (the recorder's foxglove-sdk
    comes with covfleet[recorder])."""
    top = module.split(".")[0]
    return f"pip install 'covfleet[{extra or EXTRA_FOR_MODULE[top][0]}]'"


def missing_extra_message(exc: ModuleNotFoundError) -> str | None:
    """'needs X: install covfleet[extra]' for an optional package of an extra, else None."""
    top = (exc.name or "").split(".")[0]
    if top not in EXTRA_FOR_MODULE:
        return None
    _extra, dist = EXTRA_FOR_MODULE[top]
    return (f"this command needs {dist} (module {top}), which this machine's install does not have: "
            f"{install_hint(top)} (deploy/install.sh installs only its role's extras)")
