"""An image's bytes depend on its seed alone: not on what its process rendered before, nor on the machine's
load or the worker a shard went to (issue 13, item 1).

The cause found: pyrender hands its renderer the lights as a set, iterated in the order of the nodes' hashes
(memory addresses), and the shader adds the lights up in that order. Float addition is not associative, so a
frame with two or more lights of one kind came out a pixel level apart in a few pixels depending on the
allocation history of the process. datagen.render.renderer's scene lists its lights (and meshes) in the order they
were added.
"""
import hashlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from gen_fixture import small_pipeline

from datagen.config.pipeline import LINEMOD_K, load_pipeline
from datagen.render import renderer as render
from datagen.render.lighting import Light, Lighting
from datagen.render.pyrender_ext import gl_classes
from datagen.run.generate import generate

pytestmark = pytest.mark.gl



def test_lights_are_bound_in_the_order_given(monkeypatch):
    """Whatever the nodes' hashes, pyrender binds the lights of every frame in the order of Lighting.lights."""
    import trimesh
    rend = render.Renderer(160, 120)
    rend.add_object(1, trimesh.creation.icosphere(subdivisions=2, radius=40.0))
    _, fbo_cls, _ = gl_classes()
    seen = []
    original = fbo_cls._bind_lighting

    def spy(self, scene, program, node, flags):
        seen.append([rend._light_nodes.index(n) for n in scene.light_nodes])
        return original(self, scene, program, node, flags)

    monkeypatch.setattr(fbo_cls, "_bind_lighting", spy)
    K = np.array([[200.0, 0.0, 79.5], [0.0, 200.0, 59.5], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(3)
    try:
        for _ in range(20):
            lights = [Light("point", 2e5, position=rng.normal(size=3) * 200 + [0, 0, 100]) for _ in range(2)]
            lights += [Light("directional", 1.0, direction=rng.normal(size=3) + [0, 0, 2]) for _ in range(2)]
            rend.render([(1, np.eye(3), np.array([0.0, 0.0, 500.0]))], K, Lighting(0.2, lights))
    finally:
        rend.close()
    assert len(seen) == 20 and all(order == [0, 1, 2, 3] for order in seen), seen


# A sphere filling a 640x480 frame, lit by three point and three directional lights of random colours: over
# that many pixels, some land so near a level boundary that the order the lights are summed in shows.
_FRAMES = r"""
import hashlib
import numpy as np
import trimesh
from datagen.render import renderer as render
from datagen.render.lighting import Light, Lighting

def frames_renderer():
    rend = render.Renderer(640, 480)
    rend.add_object(1, trimesh.creation.icosphere(subdivisions=4, radius=150.0))
    return rend

def lighting(seed, n_point=3, n_dir=3):
    rng = np.random.default_rng(seed)
    lights = [Light("point", float(rng.uniform(1e5, 4e5)), position=rng.normal(size=3) * 300 + [0, 0, 100],
                           color=rng.uniform(0.3, 1.0, 3)) for _ in range(n_point)]
    lights += [Light("directional", float(rng.uniform(0.3, 1.5)), direction=rng.normal(size=3) + [0, 0, 2],
                            color=rng.uniform(0.3, 1.0, 3)) for _ in range(n_dir)]
    return Lighting(0.1, lights)

def frame_hash(rend, lit):
    K = np.array([[572.4, 0.0, 319.5], [0.0, 573.6, 239.5], [0.0, 0.0, 1.0]])
    out = rend.render([(1, np.eye(3), np.array([0.0, 0.0, 400.0]))], K, lit, {"metallic": 0.1, "roughness": 0.5})
    return hashlib.sha1(out.color.tobytes()).hexdigest()
"""
TARGETS = list(range(100, 112))


def test_same_frames_give_the_same_bytes_in_a_fresh_process_and_after_50_others():
    """Frames rendered first thing in a fresh process, and here (a process that has done much else) after 50
    other frames, in the reverse order: the same bytes."""
    script = _FRAMES + f"\nrend = frames_renderer()\nprint(' '.join(frame_hash(rend, lighting(s)) for s in {TARGETS}))\n"
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    fresh = r.stdout.split()
    ns: dict = {}
    exec(_FRAMES, ns)
    rend = ns["frames_renderer"]()
    try:
        for s in range(50):
            ns["frame_hash"](rend, ns["lighting"](1000 + s, n_point=s % 4 + 1, n_dir=(s * 7) % 5))
        after = [ns["frame_hash"](rend, ns["lighting"](s)) for s in TARGETS[::-1]][::-1]
    finally:
        rend.close()
    assert len(fresh) == len(TARGETS)
    assert [i for i, (a, b) in enumerate(zip(fresh, after)) if a != b] == []


def _tree(root: Path) -> dict:
    return {p.relative_to(root).as_posix(): hashlib.sha1(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != "dataset.yaml"}


def test_two_runs_with_two_workers_under_load_give_identical_trees(tmp_path):
    """Two runs (2 workers each) while a CPU-bound process runs beside them: every file identical, and
    dataset.yaml differs in nothing but run-only keys and versions."""
    s = 0.5
    (fx, _, cx), (_, fy, cy), _ = LINEMOD_K
    K = [[fx * s, 0.0, (cx + 0.5) * s - 0.5], [0.0, fy * s, (cy + 0.5) * s - 0.5], [0.0, 0.0, 1.0]]
    p = small_pipeline(tmp_path, rendered=8, fused=8, test=2,
                       camera={"width": 320, "height": 240, "K": K},
                       render={"lighting": {"num_lights": [3, 4], "point_fraction": 0.7}},
                       generate={"workers": 2, "scene_size": 4, "shard_size": 2})
    cfg = load_pipeline(p)
    burner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        a = generate(cfg, out=tmp_path / "a", progress=False)
        b = generate(cfg, out=tmp_path / "b", progress=False)
    finally:
        burner.kill()
        burner.wait()
    assert a["written"] == b["written"] == 8 * 2 + 8 + 2
    ta, tb = _tree(tmp_path / "a"), _tree(tmp_path / "b")
    assert sorted(ta) == sorted(tb)
    assert [k for k in ta if ta[k] != tb[k]] == []
    ya, yb = (yaml.safe_load((tmp_path / d / "dataset.yaml").read_text()) for d in "ab")
    for y in (ya, yb):
        y.pop("versions")
        y["config"].pop("output")
    assert ya == yb
