"""Shared fixtures. ``shared_data`` is ../shared/data (skipped where a clone has none; a failure under CI)."""
import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"

os.environ.setdefault("LP_NUM_THREADS", "2")
# One GL platform per process: tests that import pyrender directly (mesh and asset checks) must not fix
# PyOpenGL's platform before datagen.render starts its context.
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ.get("DATAGEN_GL_PLATFORM", "egl"))


def shared_data_dir(path: Path = SHARED_DATA) -> Path:
    """``path`` if it is a folder; otherwise the test fails where the environment sets ``CI`` (a CI run must
    not pass by skipping what needs the data) and is skipped elsewhere (a clone without the data)."""
    if path.is_dir():
        return path
    ci = os.environ.get("CI", "").strip().lower()
    if ci not in ("", "0", "false", "no"):
        pytest.fail(f"{path} is absent and CI={os.environ['CI']} is set: the tests that need it cannot run",
                    pytrace=False)
    pytest.skip(f"{path} is absent")


@pytest.fixture(scope="session")
def shared_data() -> Path:
    return shared_data_dir()


@pytest.fixture
def run(capsys):
    """``datagen -q ARGS`` in this process: (exit code, stdout, stderr)."""
    from datagen import cli

    def go(*args):
        rc = cli.main(["-q", *map(str, args)])
        out, err = capsys.readouterr()
        return rc, out, err
    return go
