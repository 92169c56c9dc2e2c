"""Small pipelines over the shipped demo objects, for generation tests."""
from pathlib import Path

import yaml

from datagen.config.pipeline import load_pipeline

ROOT = Path(__file__).resolve().parents[1]
OBJECTS = [
    {"id": 1, "name": "gourd", "mesh": str(ROOT / "assets/objects/demo_01_gourd.obj"), "units": "mm"},
    {"id": 2, "name": "horn", "mesh": str(ROOT / "assets/objects/demo_02_horn.obj"), "units": "mm"},
    {"id": 3, "name": "tuber", "mesh": str(ROOT / "assets/objects/demo_03_tuber.obj"), "units": "mm"},
]


def small_pipeline(tmp_path: Path, rendered: int = 6, fused: int = 0, test: int = 2, objects=None,
                   name: str = "p.yaml", val: int = 0, **sections) -> Path:
    """Write a pipeline YAML into ``tmp_path`` and return its path (no val split unless ``val`` > 0)."""
    data = {"seed": 5, "output": str(tmp_path / "out"), "objects": objects or OBJECTS[:2],
            "train_render": {"count": rendered}, "train_fuse": {"count": fused}, "test": {"count": test},
            "val": {"count": val},
            "generate": {"workers": 1, "scene_size": 4, "shard_size": 2}}
    for k, v in sections.items():
        data[k] = {**data.get(k, {}), **v} if isinstance(v, dict) else v
    p = tmp_path / name
    p.write_text(yaml.safe_dump(data))
    return p


def small_config(tmp_path: Path, **kw):
    return load_pipeline(small_pipeline(tmp_path, **kw))

# a 160x120 camera for fast generation tests (LINEMOD's K scaled by a quarter, rounded)
SMALL_CAM = {"width": 160, "height": 120, "K": [[143.1, 0.0, 81.3], [0.0, 143.4, 60.5], [0.0, 0.0, 1.0]]}


def one_line_error(res, *needles) -> str:
    """The one line of a datagen command that failed on bad input: ``res`` = (rc, stdout, stderr) of the
    ``run`` fixture; exit 2, one non-empty stderr line starting ``datagen: error: `` and holding every needle."""
    rc, _, err = res
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1, err
    assert lines[0].startswith("datagen: error: "), lines[0]
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


def file_tree(root: Path) -> dict:
    """{relative path: bytes} of the files under ``root`` (through links; dataset.yaml left out)."""
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != "dataset.yaml"}
