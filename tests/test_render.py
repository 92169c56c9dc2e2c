"""datagen.render.renderer against an independent reference rasteriser (tests/raster_reference.py).

Runs on Mesa's software EGL; skipped only where no libEGL is installed. OSMesa runs in a subprocess (one GL
platform per process).
"""
import ast
import ctypes.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from raster_reference import rasterize
from scipy.spatial.transform import Rotation

from datagen.config.pipeline import LightingConfig, MaterialConfig
from datagen.render import renderer as render
from datagen.render.gl import ENV_PLATFORM, RENDERERS, RendererError, available_backends, resolve_platform
from datagen.render.lighting import Light, Lighting, kelvin_to_rgb, sample_lighting, sample_material

pytestmark = pytest.mark.gl

ROOT = Path(__file__).resolve().parents[1]
W, H = 640, 480
K_LM = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])


def blob_mesh() -> trimesh.Trimesh:
    """An asymmetric closed mesh in mm (5120 faces, ~80 x 56 x 36 mm): a deformed icosphere."""
    ico = trimesh.creation.icosphere(subdivisions=4)
    v = ico.vertices * [40.0, 28.0, 18.0]
    v[:, 0] += 0.01 * v[:, 1] ** 2
    v[:, 2] += 5.0 * np.sin(v[:, 0] / 10.0)
    return trimesh.Trimesh(v, ico.faces, process=False)


def random_poses(seed: int, n: int, z_range=(300.0, 900.0)):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        R = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
        z = rng.uniform(*z_range)
        t = np.array([rng.uniform(-0.12, 0.12) * z, rng.uniform(-0.1, 0.1) * z, z])
        out.append((R, t))
    return out


def iou(a, b) -> float:
    return (a & b).sum() / max((a | b).sum(), 1)


def centroid(mask) -> np.ndarray:
    ys, xs = np.nonzero(mask)
    return np.array([xs.mean(), ys.mean()])


@pytest.fixture(scope="module")
def renderer():
    if "egl" not in available_backends():
        pytest.skip("libEGL is not installed (apt-get install libegl1)")
    r = render.Renderer(W, H, platform="egl")
    r.add_object(1, blob_mesh())
    yield r
    r.close()


@pytest.fixture(scope="module")
def ape(shared_data) -> trimesh.Trimesh:
    m = trimesh.load(shared_data / "lm_models" / "ape" / "textured.obj", process=False)
    m.vertices *= 1000.0
    return m


def check_against_reference(r, obj_id, mesh, poses):
    """Masks and depth of ``poses`` against the reference; returns nothing, asserts."""
    shifted_K = K_LM.copy()
    shifted_K[:2, 2] += 0.5                      # what an uncompensated GL renderer would draw
    xor_ok, xor_shifted, offsets = [], [], []
    for R, t in poses:
        out = r.render([(obj_id, R, t)], K_LM, need_color=False)
        mask = out.masks[0]
        ref, ref_depth = rasterize(mesh.vertices, mesh.faces, R, t, K_LM, W, H)
        ref_sh, _ = rasterize(mesh.vertices, mesh.faces, R, t, shifted_K, W, H)
        assert ref.sum() > 500
        assert iou(mask, ref) >= 0.99
        assert np.array_equal(out.masks_visib[0], mask)
        assert np.array_equal(mask, out.depth > 0)
        xor_ok.append((mask ^ ref).sum())
        xor_shifted.append((mask ^ ref_sh).sum())
        offsets.append(centroid(mask) - centroid(ref))
        both = mask & ref
        err = np.abs(out.depth[both] - ref_depth[both])
        assert np.mean(err > 1.0 + 0.005 * ref_depth[both]) <= 1e-3
        assert np.median(err) < 0.05
    assert np.all(np.abs(np.mean(offsets, axis=0)) < 0.05), np.mean(offsets, axis=0)
    # a half-pixel error would disagree along the whole silhouette
    assert 10 * np.mean(xor_ok) < np.mean(xor_shifted)


def test_blob_masks_and_depth_match_reference(renderer):
    check_against_reference(renderer, 1, blob_mesh(), random_poses(0, 10))


def test_ape_masks_and_depth_match_reference(renderer, ape):
    renderer.add_object(2, ape)
    check_against_reference(renderer, 2, ape, random_poses(1, 10, z_range=(400.0, 1000.0)))


def test_several_instances(renderer):
    blob = blob_mesh()
    box = trimesh.creation.box(extents=[60.0, 30.0, 20.0])
    renderer.add_object(3, box)
    R1, R2, R3 = (Rotation.from_euler("xyz", e, degrees=True).as_matrix()
                  for e in ([10, 20, 30], [-40, 15, 70], [90, 0, -20]))
    insts = [(1, R1, np.array([0.0, 0.0, 600.0])),
             (3, R2, np.array([25.0, 10.0, 520.0])),
             (1, R3, np.array([-30.0, -5.0, 650.0]))]        # object 1 twice
    out = renderer.render(insts, K_LM)
    n = len(insts)
    assert out.masks.shape == out.masks_visib.shape == (n, H, W)
    assert out.color.shape == (H, W, 3)
    # visible masks: disjoint, inside the full masks, covering exactly what is drawn
    assert out.masks_visib.sum(axis=0).max() == 1
    assert not np.any(out.masks_visib & ~out.masks)
    assert np.array_equal(out.masks_visib.any(axis=0), out.depth > 0)
    # each instance is really occluded somewhere and visible somewhere
    for i in range(n):
        assert 0 < out.masks_visib[i].sum() < out.masks[i].sum() or i == 1
    # full masks equal single-object renders; depth equals the nearest lone depth
    lone_depths = []
    for i, inst in enumerate(insts):
        single = renderer.render([inst], K_LM)
        assert np.array_equal(out.masks[i], single.masks[0])
        lone_depths.append(np.where(single.depth > 0, single.depth, np.inf))
        visible = out.masks_visib[i]
        np.testing.assert_array_equal(out.depth[visible], single.depth[visible])
    nearest = np.min(lone_depths, axis=0)
    np.testing.assert_allclose(out.depth[out.depth > 0], nearest[out.depth > 0], rtol=1e-6)
    # against the reference: z-buffer the reference depths
    meshes = {1: blob, 3: box}
    ref = [rasterize(meshes[o].vertices, meshes[o].faces, R, t, K_LM, W, H) for o, R, t in insts]
    ref_d = np.stack([np.where(m, d, np.inf) for m, d in ref])
    owner = np.argmin(ref_d, axis=0)
    drawn = np.isfinite(ref_d.min(axis=0))
    for i in range(n):
        assert iou(out.masks[i], ref[i][0]) >= 0.99
        assert iou(out.masks_visib[i], drawn & (owner == i)) >= 0.99


def test_full_masks_at_the_border_outside_and_across_the_near_plane(renderer):
    """The lone passes of the full masks are cleared, drawn and read in each instance's box of pixels: the
    masks equal whole-image single renders for an instance inside, one cut by the image's right edge, one wholly
    outside (no pass) and one reaching behind the near plane (a whole-image pass)."""
    blob = blob_mesh()
    R1, R2, R3 = (Rotation.from_euler("xyz", e, degrees=True).as_matrix()
                  for e in ([10, 20, 30], [-40, 15, 70], [90, 0, -20]))
    insts = [(1, R1, np.array([0.0, 0.0, 600.0])),
             (1, R2, np.array([320.0, 20.0, 600.0])),          # across the right edge (u = W at x ~ 330)
             (1, R3, np.array([-2000.0, 0.0, 600.0])),         # wholly left of the image
             (1, R1, np.array([5.0, 5.0, 30.0]))]              # nearer than its own size: behind the near plane
    boxes = [render._pixel_box(blob.vertices, R, t, K_LM, W, H, renderer.znear) for _, R, t in insts]
    assert boxes[0] is not None and boxes[0][1] - boxes[0][0] < H / 2 and boxes[1][3] == W
    assert boxes[2] is not None and boxes[2][3] <= boxes[2][2] and boxes[3] is None
    out = renderer.render(insts, K_LM)
    for i, inst in enumerate(insts):
        single = renderer.render([inst], K_LM)
        assert np.array_equal(out.masks[i], single.masks[0]), i
    assert out.masks[1][:, W - 1].any() and out.masks[1].sum() > 500
    assert out.masks[2].sum() == 0 and out.masks[3].sum() > 0
    for (r0, r1, c0, c1), m in zip(boxes[:2], out.masks[:2]):   # every pixel of the mask inside its box
        rows, cols = np.nonzero(m)
        assert rows.min() >= r0 and rows.max() < r1 and cols.min() >= c0 and cols.max() < c1


def uniform_mesh() -> trimesh.Trimesh:
    m = blob_mesh()
    m.visual = trimesh.visual.ColorVisuals(m, vertex_colors=np.tile([200, 150, 60, 255], (len(m.vertices), 1)))
    return m


def test_msaa_off_gives_hard_edges_and_on_soft(renderer):
    mesh = uniform_mesh()
    r_ms = render.Renderer(W, H, platform="egl", msaa=True)
    try:
        renderer.add_object(4, mesh)
        r_ms.add_object(4, mesh)
        for R, t in random_poses(2, 3, z_range=(350.0, 500.0)):
            hard = renderer.render([(4, R, t)], K_LM)
            soft = r_ms.render([(4, R, t)], K_LM)
            mask = hard.masks[0]
            ref, _ = rasterize(mesh.vertices, mesh.faces, R, t, K_LM, W, H)
            assert iou(mask, ref) >= 0.99 and iou(soft.masks[0], ref) >= 0.99
            assert np.array_equal(soft.masks[0], mask)          # masks stay exact with MSAA
            assert np.array_equal(soft.depth, hard.depth)
            assert hard.masks.dtype == bool
            # off: nothing outside the mask, every mask pixel is lit
            assert not hard.color[~mask].any()
            assert hard.color[mask].max(axis=1).min() > 0
            # on: partial coverage bleeds out along the silhouette
            outside = soft.color[~mask].max(axis=1) > 0
            ring = _ring(mask)
            assert outside.sum() > 0.2 * ring.sum()
            interior = _erode(mask, 3)
            diff = np.abs(soft.color[interior].astype(int) - hard.color[interior].astype(int))
            assert diff.mean() < 1.0
    finally:
        r_ms.close()


def _erode(mask, k):
    import cv2
    return cv2.erode(mask.astype(np.uint8), np.ones((2 * k + 1, 2 * k + 1), np.uint8)).astype(bool)


def _ring(mask):
    import cv2
    return cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool) & ~mask


def test_colour_is_lit_textured_and_responds_to_light_and_material(renderer, ape, shared_data):
    from PIL import Image

    textured = ape.copy()
    textured.visual = trimesh.visual.TextureVisuals(
        uv=ape.visual.uv, image=Image.open(shared_data / "lm_models" / "ape" / "texture_map.png"))
    renderer.add_object(2, ape)        # vertex colours from the 'v x y z r g b' lines
    renderer.add_object(5, textured)
    R = Rotation.from_euler("xyz", [20, -30, 10], degrees=True).as_matrix()
    t = np.array([0.0, 0.0, 450.0])
    by_vc = renderer.render([(2, R, t)], K_LM)
    by_tex = renderer.render([(5, R, t)], K_LM)
    mask = by_vc.masks[0]
    assert np.array_equal(by_tex.masks[0], mask)
    for out in (by_vc, by_tex):
        px = out.color[mask].astype(float)
        assert 40 < px.mean() < 200                              # lit, neither black nor blown out
        assert np.mean(px.max(axis=1) >= 255) < 0.01
        assert px[:, 0].mean() > px[:, 2].mean() + 20             # the ape is reddish brown
        assert not out.color[~mask].any()
    # texture and vertex colours come from the same scan: same look where mapped right
    assert np.abs(by_tex.color[mask].mean(0) - by_vc.color[mask].mean(0)).max() < 15
    # brighter light and lower colour gain move the image the right way
    dim = renderer.render([(2, R, t)], K_LM, materials={"color_gain": 0.5})
    lit = renderer.render([(2, R, t)], K_LM, lighting=Lighting(0.6, [Light("directional", 4.0, direction=[0, 0, 1])]))
    assert dim.color[mask].mean() < by_vc.color[mask].mean() - 10
    assert lit.color[mask].mean() > by_vc.color[mask].mean() + 10
    # a point light at the camera in mm units, of irradiance 3 at the object, lights it like a frontal
    # directional light of irradiance 3
    d = float(np.linalg.norm(t))
    at_camera = Lighting(0.3, [Light("point", 3.0 * d * d, position=[0, 0, 0])])
    frontal = Lighting(0.3, [Light("directional", 3.0, direction=t / d)])
    point = renderer.render([(2, R, t)], K_LM, lighting=at_camera)
    direc = renderer.render([(2, R, t)], K_LM, lighting=frontal)
    assert abs(point.color[mask].mean() - direc.color[mask].mean()) < 6
    # sampled lighting and materials render sensibly
    rng = np.random.default_rng(5)
    means = []
    for _ in range(8):
        out = renderer.render([(5, R, t)], K_LM, lighting=sample_lighting(rng, LightingConfig(), t),
                              materials=sample_material(rng, MaterialConfig()))
        means.append(out.color[mask].mean())
        assert np.array_equal(out.masks[0], mask)
    assert 15 < min(means) and max(means) < 230


def test_need_color_false_and_empty(renderer):
    R, t = random_poses(3, 1)[0]
    full = renderer.render([(1, R, t)], K_LM)
    depth_only = renderer.render([(1, R, t)], K_LM, need_color=False)
    assert depth_only.color is None
    assert np.array_equal(depth_only.depth, full.depth)
    empty = renderer.render([], K_LM)
    assert empty.masks.shape == (0, H, W) and not empty.depth.any() and not empty.color.any()


def test_get_renderer_is_shared_and_resizes(renderer):
    r = render.get_renderer(W, H)
    r.add_object(1, blob_mesh())
    assert render.get_renderer(W, H) is r
    small = render.get_renderer(320, 240)
    assert small is r
    K = K_LM.copy()
    K[:2] /= 2.0
    R, t = random_poses(4, 1)[0]
    out = small.render([(1, R, t)], K)
    assert out.depth.shape == (240, 320) and out.color.shape == (240, 320, 3)
    mesh = blob_mesh()
    ref, _ = rasterize(mesh.vertices, mesh.faces, R, t, K, 320, 240)
    assert iou(out.masks[0], ref) >= 0.99
    assert render.get_renderer(W, H).render([(1, R, t)], K_LM).depth.shape == (H, W)


def test_bad_input_gives_one_line_errors(renderer, monkeypatch):
    with pytest.raises(RendererError, match="unknown GL platform 'vulkan'.*egl, osmesa") as e:
        render.Renderer(64, 48, platform="vulkan")
    assert "\n" not in str(e.value)
    monkeypatch.setenv(ENV_PLATFORM, "metal")
    with pytest.raises(RendererError, match=f"'metal' \\(from {ENV_PLATFORM}\\)"):
        resolve_platform()
    monkeypatch.delenv(ENV_PLATFORM)
    assert resolve_platform() == "egl"
    # a second platform in the same process is refused with the fix
    with pytest.raises(RendererError, match="already uses 'egl'.*DATAGEN_GL_PLATFORM=osmesa") as e:
        render.Renderer(64, 48, platform="osmesa")
    assert "\n" not in str(e.value)
    with pytest.raises(RendererError, match="object id 99 was not added"):
        renderer.render([(99, np.eye(3), [0, 0, 500])], K_LM)
    # K and the image size are checked once, when the pipeline loads (test_input_errors), not per frame
    with pytest.raises(RendererError, match="unknown material key 'shininess'"):
        renderer.render([(1, np.eye(3), [0, 0, 500])], K_LM, materials={"shininess": 1.0})
    with pytest.raises(RendererError, match="mesh must be a trimesh.Trimesh"):
        renderer.add_object(7, "ape.ply")
    assert issubclass(RendererError, ValueError) and issubclass(RendererError, RuntimeError)


_OSMESA_SCRIPT = r"""
import json, sys
import numpy as np, trimesh
from datagen.render import renderer as render
from datagen.render.gl import RENDERERS
spec = json.load(open(sys.argv[1]))
mesh = trimesh.load(spec["mesh"], process=False)
r = render.Renderer(spec["w"], spec["h"], recreate_every=2)
assert r.platform == "osmesa" and r.recreate_every == 2
r.add_object(1, mesh)
masks, colors = [], []
for _ in range(5):   # crosses two context recreations
    out = r.render([(1, np.array(spec["R"]), np.array(spec["t"]))], np.array(spec["K"]))
    masks.append(out.masks[0]); colors.append(out.color)
np.savez(spec["out"], masks=np.stack(masks), colors=np.stack(colors), depth=out.depth)
print(RENDERERS[r.platform].default_recreate_every)
r2 = render.get_renderer(spec["w"], spec["h"], recreate_every=0)
r2.add_object(1, mesh)
for _ in range(12):   # pyrender's own cache misses on OSMesa: one new shader program per pass
    r2.render([(1, np.array(spec["R"]), np.array(spec["t"]))], np.array(spec["K"]))
print("programs", len(r2._gl._program_cache._program_cache))
"""


def test_osmesa_in_subprocess_matches_egl(renderer, tmp_path):
    if ctypes.util.find_library(RENDERERS["osmesa"].library) is None:
        pytest.skip("libOSMesa is not installed (apt-get install libosmesa6)")
    mesh = blob_mesh()
    mesh.export(tmp_path / "blob.ply")
    R, t = random_poses(6, 1)[0]
    spec = {"mesh": str(tmp_path / "blob.ply"), "w": W, "h": H, "R": R.tolist(), "t": t.tolist(),
            "K": K_LM.tolist(), "out": str(tmp_path / "out.npz")}
    (tmp_path / "spec.json").write_text(json.dumps(spec))
    env = dict(os.environ, DATAGEN_GL_PLATFORM="osmesa", PYTHONPATH=str(ROOT))
    env.pop("PYOPENGL_PLATFORM", None)
    proc = subprocess.run([sys.executable, "-c", _OSMESA_SCRIPT, str(tmp_path / "spec.json")], env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split()[-3] == "300"
    assert int(proc.stdout.split()[-1]) <= 4          # shader programs are reused, not one per frame
    res = np.load(tmp_path / "out.npz")
    egl = renderer.render([(1, R, t)], K_LM)
    for m in res["masks"]:
        assert iou(m, egl.masks[0]) > 0.999
    assert all(np.array_equal(c, res["colors"][0]) for c in res["colors"])   # same after recreation
    assert res["colors"][0][egl.masks[0]].mean() > 40
    both = res["masks"][0] & egl.masks[0]
    np.testing.assert_allclose(res["depth"][both], egl.depth[both], atol=0.05)


def test_kelvin_to_rgb():
    white = kelvin_to_rgb(6600.0)
    assert np.allclose(white, 1.0, atol=0.05)
    warm, cool = kelvin_to_rgb(3000.0), kelvin_to_rgb(9000.0)
    assert warm[0] > warm[1] > warm[2]
    assert cool[2] > cool[1] > cool[0]
    lum = np.array([0.2126, 0.7152, 0.0722])
    for c in (white, warm, cool):
        assert abs(c @ lum - 1.0) < 1e-9


def test_sample_lighting_follows_config():
    cfg = LightingConfig(ambient=[0.2, 0.4], num_lights=[1, 4], intensity=[2.0, 3.0],
                         point_intensity=[4.0, 6.0], temperature_k=[4000.0, 5000.0], point_fraction=0.5)
    t = np.array([50.0, -30.0, 700.0])
    axis = -t / np.linalg.norm(t)
    counts, kinds = set(), set()
    for seed in range(40):
        a = sample_lighting(np.random.default_rng(seed), cfg, t)
        b = sample_lighting(np.random.default_rng(seed), cfg, t)
        assert a.ambient == b.ambient and len(a.lights) == len(b.lights)       # seeded
        assert 0.2 <= a.ambient <= 0.4 and 1 <= len(a.lights) <= 4
        n = len(a.lights)
        counts.add(n)
        for light in a.lights:
            kinds.add(light.kind)
            assert 4000.0 <= light.temperature_k <= 5000.0
            np.testing.assert_allclose(light.color, kelvin_to_rgb(light.temperature_k))
            if light.kind == "directional":
                assert light.direction @ axis <= 0                  # travels away from the camera side
                assert 2.0 / n <= light.intensity <= 3.0 / n
            else:
                offset = light.position - t
                r = np.linalg.norm(offset)
                assert 0.5 * np.linalg.norm(t) <= r <= np.linalg.norm(t)
                assert offset @ axis >= 0                            # on the camera's side of the object
                assert 4.0 / n <= light.intensity / r ** 2 <= 6.0 / n
    assert counts == {1, 2, 3, 4} and kinds == {"directional", "point"}
    no_t = sample_lighting(np.random.default_rng(0), cfg)
    assert all(light.kind == "directional" for light in no_t.lights)
    with pytest.raises(ValueError, match="render.lighting.num_lights"):
        sample_lighting(np.random.default_rng(0), LightingConfig(num_lights=[3, 1]))


def test_sample_material_follows_config():
    cfg = MaterialConfig(metallic=[0.0, 0.2], roughness=[0.4, 1.0], color_gain=[0.8, 1.2])
    rng = np.random.default_rng(0)
    for _ in range(50):
        m = sample_material(rng, cfg)
        assert set(m) == {"metallic", "roughness", "color_gain"}
        assert 0.0 <= m["metallic"] <= 0.2 and 0.4 <= m["roughness"] <= 1.0 and 0.8 <= m["color_gain"] <= 1.2
    with pytest.raises(ValueError, match="render.material.roughness"):
        sample_material(rng, MaterialConfig(roughness=[0.5, 1.5]))


def test_platform_that_cannot_start_gives_one_line_error(tmp_path):
    env = dict(os.environ, DATAGEN_GL_PLATFORM="egl", EGL_DEVICE_ID="99", PYTHONPATH=str(ROOT))
    env.pop("PYOPENGL_PLATFORM", None)
    script = ("from datagen.render import renderer as render\nfrom datagen.render.gl import RendererError\n"
              "try:\n    render.Renderer(64, 48)\n"
              "except RendererError as e:\n    print(repr(str(e)))\n")
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr[-2000:]
    message = ast.literal_eval(proc.stdout.strip().splitlines()[-1])
    assert message.startswith("GL platform 'egl' cannot start") and "\n" not in message
    assert "apt-get install" in message


def test_the_pyrender_extension_refuses_another_pyrender_version():
    """The subclasses override pyrender 0.1.45's private API: another version is one line, not a wrong frame."""
    import types

    from datagen.render.pyrender_ext import PATCHED_PYRENDER, _check_version
    _check_version(types.SimpleNamespace(__version__=PATCHED_PYRENDER[0]))
    with pytest.raises(RendererError, match=r"pyrender 0\.2\.0 is installed.*pip install pyrender==0\.1\.45"):
        _check_version(types.SimpleNamespace(__version__="0.2.0"))
