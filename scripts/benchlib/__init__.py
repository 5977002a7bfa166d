"""Helpers shared by the benchmark scripts in ``scripts/`` (not part of the installed packages)."""

from __future__ import annotations

import os
from pathlib import Path


def default_data() -> Path:
    """``$NEARRIGID_DATA``, else ``shared/data`` beside the clone or beside a folder above it."""
    if os.environ.get("NEARRIGID_DATA"):
        return Path(os.environ["NEARRIGID_DATA"])
    root = Path(__file__).resolve().parents[2]
    for up in root.parents:
        if (up / "shared" / "data").is_dir():
            return up / "shared" / "data"
    return root.parent / "shared" / "data"
