"""The installed covfleet's version: `covfleet --version` and every service's status (light: no zenoh)."""
from __future__ import annotations


def package_version() -> str:
    try:
        from importlib.metadata import version
        return version("covfleet")
    except Exception:  # running from a source tree without installation
        return "0.0.0+source"
