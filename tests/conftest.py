"""Shared fixtures. ``shared_data`` is ../shared/data (skipped where a clone has none)."""
import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"

os.environ.setdefault("LP_NUM_THREADS", "2")
# One GL platform per process: tests that import pyrender directly (mesh and asset checks) must not fix
# PyOpenGL's platform before datagen.render starts its context.
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ.get("DATAGEN_GL_PLATFORM", "egl"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data is absent")
    return SHARED_DATA
