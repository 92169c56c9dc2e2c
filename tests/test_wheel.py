"""Packaging as users meet it: the wheel built from the repository holds every module of the packages and their
subpackages and, installed into a fresh venv outside the checkout, carries the demo objects and pipelines
(`datagen examples`) and generates images from them."""
import json
import os
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_the_wheel_installs_and_generates_demo_images_outside_the_checkout(tmp_path):
    dist = tmp_path / "dist"
    subprocess.run([sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(dist)], check=True, capture_output=True, text=True, timeout=300)
    (wheel,) = dist.glob("innovcnn-*.whl")
    # every module of the two packages and their subpackages (datagen.bop, innovcnn.nets, ...) is in the wheel
    modules = {p.relative_to(ROOT).as_posix() for pkg in ("datagen", "innovcnn") for p in (ROOT / pkg).rglob("*.py")}
    missing = modules - set(zipfile.ZipFile(wheel).namelist())
    assert not missing, sorted(missing)
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    py = venv / "bin" / "python"
    # the dependencies come from this environment's site-packages (a path, not its .pth files: the editable
    # install of the checkout stays out); the package itself only from the wheel
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          check=True, capture_output=True, text=True).stdout.strip()
    Path(site, "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([str(py), "-m", "pip", "install", "--no-deps", "--no-index", "-q", str(wheel)], check=True,
                   capture_output=True, text=True, timeout=300)
    work = tmp_path / "work"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYOPENGL_PLATFORM")}

    def run(*args):
        return subprocess.run([str(venv / "bin" / args[0]), *args[1:]], cwd=work, env=env, capture_output=True,
                              text=True, timeout=600)
    where = run("python", "-c", "import datagen, innovcnn; print(datagen.__file__, innovcnn.__file__)")
    assert where.returncode == 0 and str(ROOT) not in where.stdout and str(venv) in where.stdout, where
    r = run("datagen", "-q", "examples", "ex")
    assert r.returncode == 0, r.stderr
    demo = yaml.safe_load((work / "ex" / "pipelines" / "demo.yaml").read_text())
    demo.update({"output": "../out/tiny", "train_render": {"count": 2}, "train_fuse": {"count": 2},
                 "val": {"count": 0}, "test": {"count": 1}, "generate": {"workers": 1, "scene_size": 2,
                                                                          "shard_size": 1},
                 "camera": {"width": 160, "height": 120,
                            "K": [[143.1, 0.0, 81.3], [0.0, 143.4, 60.5], [0.0, 0.0, 1.0]]}})
    (work / "ex" / "pipelines" / "tiny.yaml").write_text(yaml.safe_dump(demo))
    r = run("datagen", "-q", "generate", "ex/pipelines/tiny.yaml")
    assert r.returncode == 0, r.stderr[-2000:]
    out = work / "ex" / "out" / "tiny"
    assert json.loads(r.stdout.strip().splitlines()[-1])["written"] == 3 * 2 + 2 + 1
    assert len(list(out.rglob("rgb/*.jpg"))) == 9 and (out / "keypoints.json").is_file()
    assert run("innovcnn", "--help").returncode == 0
    # the examples refuse to overwrite a folder that has them
    again = run("datagen", "-q", "examples", "ex")
    assert again.returncode != 0 and "already exists" in again.stderr
