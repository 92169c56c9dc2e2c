"""What the generated splits hold, observed in the files: the test split's visible masks are occluded where
objects overlap, and with a folder of photos the test split's backgrounds are photos that training never
sees (every 10th file, sorted, is held out: datagen.render.context.background_sources)."""
import cv2
import numpy as np
import pytest
from gen_fixture import OBJECTS, small_config

from datagen.bop import format as bop
from datagen.run.generate import generate

pytestmark = pytest.mark.gl


def test_overlapping_test_objects_have_smaller_visible_masks(tmp_path):
    """Both objects' origins on the optical axis at different depths, so the nearer one covers part of the
    farther one in every test image: the farther one's mask_visib is its full mask minus the nearer one's."""
    cfg = small_config(tmp_path, rendered=0, test=3, poses={"center_window": [0.5, 0.5, 0.5, 0.5],
                                                              "distance_mm": [400.0, 1100.0]})
    generate(cfg, out=tmp_path / "d", progress=False)
    recs = bop.load_split(tmp_path / "d" / "test")
    assert len(recs) == 3
    occluded = 0
    for rec in recs:
        assert sorted(i.obj_id for i in rec.instances) == [1, 2]
        full = [cv2.imread(str(i.mask), cv2.IMREAD_GRAYSCALE) > 127 for i in rec.instances]
        vis = [cv2.imread(str(i.mask_visib), cv2.IMREAD_GRAYSCALE) > 127 for i in rec.instances]
        near, far = np.argsort([i.t_m2c[2] for i in rec.instances])
        overlap = full[near] & full[far]
        assert overlap.sum() > 50, "the poses were meant to overlap"
        assert np.array_equal(vis[near], full[near])                      # nothing in front of the nearer one
        assert np.array_equal(vis[far], full[far] & ~full[near])          # hidden exactly where the nearer is
        assert vis[far].sum() < full[far].sum()                           # strictly smaller
        assert not (vis[near] & vis[far]).any()
        occluded += 1
    assert occluded == 3


def _photo_folder(folder, n=20):
    """``n`` plain-coloured photos; file i has colour i, far from every other (at least 40 levels apart)."""
    folder.mkdir()
    colours = []
    for i in range(n):
        c = (40 + 40 * (i % 5), 40 + 40 * ((i // 5) % 5), 60 + 120 * (i // 10))   # RGB, distinct for i < 50
        colours.append(c)
        img = np.zeros((60, 80, 3), np.uint8)
        img[:] = c[::-1]                                                    # BGR for cv2
        cv2.imwrite(str(folder / f"photo_{i:02d}.png"), img)
    return np.array(colours, np.float64)


def _background_file(rgb_path, masks, colours):
    """Index of the photo an image's background came from: the colour of the pixels far from every object."""
    img = cv2.cvtColor(cv2.imread(str(rgb_path)), cv2.COLOR_BGR2RGB).astype(np.float64)
    objects = np.zeros(img.shape[:2], np.uint8)
    for m in masks:
        objects |= (cv2.imread(str(m), cv2.IMREAD_GRAYSCALE) > 0).astype(np.uint8)
    far = cv2.dilate(objects, np.ones((15, 15), np.uint8)) == 0
    assert far.sum() > 0.5 * far.size
    c = np.median(img[far], axis=0)
    d = np.linalg.norm(colours - c, axis=1)
    assert d.min() < 8 and np.sort(d)[1] > 25, (c, d.min())            # plainly one of the photos
    return int(np.argmin(d))


def test_photo_backgrounds_of_the_test_split_are_held_out(tmp_path):
    colours = _photo_folder(tmp_path / "photos")
    cfg = small_config(tmp_path, rendered=6, test=6, objects=OBJECTS[:2],
                       backgrounds={"source": str(tmp_path / "photos")})
    generate(cfg, out=tmp_path / "d", progress=False)
    held_out = {i for i in range(len(colours)) if i % 10 == 9}
    used = {}
    for split in ("train_render", "test"):
        recs = bop.load_split(tmp_path / "d" / split)
        assert len(recs) == (12 if split == "train_render" else 6)
        used[split] = [_background_file(r.rgb, [i.mask for i in r.instances], colours) for r in recs]
    assert set(used["test"]) <= held_out, used
    assert not set(used["train_render"]) & held_out, used
    assert len(set(used["train_render"])) >= 4                              # several photos were drawn
