"""Tests that need a program outside Python: skipped with the install line when it is missing, or,
with GRAPPLE_REQUIRE_SYSTEM_TESTS=1 (set by .ci/run, which installs them), failed, so CI always runs them."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest


def require_program(*names: str, install: str) -> str:
    """The first of `names` on PATH (or in ~/.cargo/bin); else skip, or fail under CI, saying `install`."""
    for name in names:
        found = shutil.which(name) or shutil.which(name, path=str(Path.home() / ".cargo" / "bin"))
        if found:
            return found
    reason = f"{names[0]} is not installed: {install}"
    if os.environ.get("GRAPPLE_REQUIRE_SYSTEM_TESTS") == "1":
        pytest.fail(reason)
    pytest.skip(reason)


def require_file(path: Path, install: str) -> Path:
    """A file a program outside Python makes (a third-party FMU); else skip, or fail under CI, saying `install`."""
    if path.is_file():
        return path
    reason = f"{path} is missing: {install}"
    if os.environ.get("GRAPPLE_REQUIRE_SYSTEM_TESTS") == "1":
        pytest.fail(reason)
    pytest.skip(reason)
