"""Background sources: folder photos (recursive, greyscale, corrupt files, crops) and procedural clutter."""
import logging
import os

import cv2
import numpy as np
import pytest

from datagen.scene.backgrounds import (
    BackgroundError,
    FolderBackgrounds,
    ProceduralBackgrounds,
    background_source,
    image_size_from_header,
)

W, H = 640, 480


def write_rgb(path, rgb):
    """Write an RGB image with cv2 (which stores BGR)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def solid(h, w, rgb):
    img = np.zeros((h, w, 3), np.uint8)
    img[:] = rgb
    return img


def link_shared(shared_data, tmp_path, names):
    """A folder holding only ``names`` of the shared backgrounds (symlinks, nothing copied)."""
    d = tmp_path / "bg"
    d.mkdir()
    for n in names:
        os.symlink(shared_data / "backgrounds" / n, d / n)
    return d


def test_shared_photos_give_full_size_rgb(shared_data):
    src = FolderBackgrounds(shared_data / "backgrounds", W, H)
    assert [p.name for p in src.files] == sorted(p.name for p in (shared_data / "backgrounds").iterdir())
    seen_colour = False
    for seed in range(30):
        img = src.sample(np.random.default_rng(seed))
        assert img.shape == (H, W, 3) and img.dtype == np.uint8 and img.flags.c_contiguous
        assert img.std() > 5.0
        seen_colour |= bool(np.abs(img[..., 0].astype(int) - img[..., 2]).mean() > 5)
    assert seen_colour and src.skipped == 0


def test_greyscale_becomes_three_equal_channels(shared_data, tmp_path):
    src = FolderBackgrounds(link_shared(shared_data, tmp_path, ["brick.png", "grass.png", "gravel.png"]), W, H)
    for seed in range(6):
        img = src.sample(np.random.default_rng(seed))
        assert img.shape == (H, W, 3)
        assert np.array_equal(img[..., 0], img[..., 1]) and np.array_equal(img[..., 1], img[..., 2])
        assert img.std() > 5.0


def test_rgb_order_and_full_crop_is_a_plain_resize(tmp_path):
    rgb = np.zeros((60, 80, 3), np.uint8)  # 4:3, colours in RGB order
    rgb[..., 0] = 200
    rgb[:, :40, 1] = 90
    rgb[30:, :, 2] = 30
    write_rgb(tmp_path / "a.png", rgb)
    src = FolderBackgrounds(tmp_path, W, H, min_scale=1.0, flip=False)
    img = src.sample(np.random.default_rng(0))
    ref = cv2.resize(rgb, (W, H), interpolation=cv2.INTER_LINEAR)
    assert np.array_equal(img, ref)
    assert img[..., 0].mean() > 150 and img[..., 2].mean() < 20  # red stays red


def test_aspect_ratio_preserved(tmp_path):
    # a 2:1 image with a centred disc: any 4:3 full-height crop contains the disc, which must stay round
    img = solid(100, 200, (255, 255, 255))
    cv2.circle(img, (100, 50), 30, (0, 0, 0), -1)
    write_rgb(tmp_path / "wide.png", img)
    src = FolderBackgrounds(tmp_path, W, H, min_scale=1.0)
    for seed in range(10):
        out = src.sample(np.random.default_rng(seed))
        ys, xs = np.nonzero(out[..., 0] < 128)
        w, h = xs.max() - xs.min() + 1, ys.max() - ys.min() + 1
        assert abs(w - h) <= 4, (w, h)
        assert abs(h - 61 * 4.8) <= 6  # scaled by 480 / 100


def test_crops_vary_and_cover_smaller_scales(tmp_path):
    rng = np.random.default_rng(0)
    write_rgb(tmp_path / "noise.png", rng.integers(0, 256, (300, 400, 3), dtype=np.uint8))
    src = FolderBackgrounds(tmp_path, W, H)
    outs = [src.sample(np.random.default_rng(s)) for s in range(5)]
    assert all(o.shape == (H, W, 3) for o in outs)
    assert len({o.tobytes() for o in outs}) == 5


def test_recursive_search_voc_style(tmp_path):
    root = tmp_path / "VOC2012"
    write_rgb(root / "JPEGImages" / "2008_000001.jpg", solid(48, 64, (10, 200, 10)))
    write_rgb(root / "JPEGImages" / "nested" / "deeper" / "B.PNG", solid(48, 64, (200, 10, 10)))
    write_rgb(root / "Annotations" / "c.Jpeg", solid(48, 64, (10, 10, 200)))
    (root / "Annotations" / "2008_000001.xml").write_text("<annotation/>")
    (root / "JPEGImages" / "notes.txt").write_text("not an image")
    src = background_source("VOC2012", W, H, base_dir=tmp_path)
    assert isinstance(src, FolderBackgrounds)
    assert [p.relative_to(root).as_posix() for p in src.files] == [
        "Annotations/c.Jpeg", "JPEGImages/2008_000001.jpg", "JPEGImages/nested/deeper/B.PNG"]
    colours = {tuple(np.round(src.sample(np.random.default_rng(s))[H // 2, W // 2] / 100).astype(int))
               for s in range(40)}
    assert colours == {(0, 2, 0), (2, 0, 0), (0, 0, 2)}


def test_empty_or_missing_folder(tmp_path):
    empty = tmp_path / "empty"
    (empty / "sub").mkdir(parents=True)
    (empty / "sub" / "readme.txt").write_text("x")
    with pytest.raises(BackgroundError, match="no background images") as exc:
        FolderBackgrounds(empty, W, H)
    assert str(empty) in str(exc.value)
    with pytest.raises(BackgroundError, match="not found") as exc:
        background_source("missing", W, H, base_dir=tmp_path)
    assert str(tmp_path / "missing") in str(exc.value)


def test_corrupt_file_skipped_once_and_counted(tmp_path, caplog):
    write_rgb(tmp_path / "a.png", solid(48, 64, (10, 200, 10)))
    write_rgb(tmp_path / "c.jpg", solid(48, 64, (200, 10, 10)))
    (tmp_path / "b.jpg").write_bytes(b"\xff\xd8\xff\xe0 this is not a jpeg" + bytes(range(256)))
    src = FolderBackgrounds(tmp_path, W, H)
    with caplog.at_level(logging.WARNING, logger="datagen.scene.backgrounds"):
        outs = [src.sample(np.random.default_rng(s)) for s in range(40)]
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "b.jpg" in warnings[0].getMessage()
    assert src.skipped == 1
    for o in outs:
        assert o.shape == (H, W, 3) and o.dtype == np.uint8
        assert o[H // 2, W // 2].max() > 150  # one of the good images


def test_history_does_not_change_output(tmp_path):
    rng = np.random.default_rng(0)
    for i in range(5):
        write_rgb(tmp_path / f"{i}.png", rng.integers(0, 256, (200 + 30 * i, 300, 3), dtype=np.uint8))
    (tmp_path / "5.png").write_bytes(b"broken")
    a = FolderBackgrounds(tmp_path, W, H, cache_size=2)
    b = FolderBackgrounds(tmp_path, W, H, cache_size=64)
    seeds = list(range(25))
    out_a = {s: a.sample(np.random.default_rng(s)) for s in seeds}
    out_b = {s: b.sample(np.random.default_rng(s)) for s in reversed(seeds)}
    assert all(np.array_equal(out_a[s], out_b[s]) for s in seeds)
    assert a.skipped == b.skipped == 1
    assert len(a._cache) <= 2


def test_all_corrupt_raises(tmp_path):
    for n in ("a.jpg", "b.png"):
        (tmp_path / n).write_bytes(b"garbage")
    src = FolderBackgrounds(tmp_path, W, H)
    with pytest.raises(BackgroundError, match="none of the 2"):
        src.sample(np.random.default_rng(0))
    assert src.skipped == 2


def test_header_sizes_and_reduced_decode(tmp_path):
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (1500, 2100, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "big.png"), img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    cv2.imwrite(str(tmp_path / "big.jpg"), img)
    cv2.imwrite(str(tmp_path / "prog.jpg"), img[:700, :900], [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    for name, size in (("big.png", (2100, 1500)), ("big.jpg", (2100, 1500)), ("prog.jpg", (900, 700))):
        assert image_size_from_header((tmp_path / name).read_bytes()) == size
    assert image_size_from_header(b"GIF89a....") is None
    src = FolderBackgrounds(tmp_path, W, H)
    # 2100x1500 is more than 2x but not 4x the output: decoded at half size; 900x700 at full size
    assert src._decode(tmp_path / "big.png").shape == (750, 1050, 3)
    assert src._decode(tmp_path / "big.jpg").shape == (750, 1050, 3)
    assert src._decode(tmp_path / "prog.jpg").shape == (700, 900, 3)
    assert src.sample(np.random.default_rng(0)).shape == (H, W, 3)


def test_procedural_deterministic_varied():
    src = background_source("procedural", W, H)
    assert isinstance(src, ProceduralBackgrounds)
    a = src.sample(np.random.default_rng(42))
    b = ProceduralBackgrounds(W, H).sample(np.random.default_rng(42))
    assert a.shape == (H, W, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    outs = [src.sample(np.random.default_rng(s)) for s in range(20)]
    assert len({o.tobytes() for o in outs}) == 20
    for o in outs:
        assert o.std() > 10.0
        assert len(np.unique(o.reshape(-1, 3)[::37], axis=0)) > 50  # cluttered, not a few flat colours
    means = np.array([o.reshape(-1, 3).mean(0) for o in outs])
    assert means.std(0).min() > 10.0  # colours vary across images
    pair = np.abs(outs[0].astype(int) - outs[1]).mean()
    assert pair > 20.0


def test_procedural_other_sizes():
    for w, h in ((64, 48), (33, 17), (1280, 720)):
        img = ProceduralBackgrounds(w, h).sample(np.random.default_rng(0))
        assert img.shape == (h, w, 3) and img.dtype == np.uint8
    with pytest.raises(BackgroundError, match="positive"):
        ProceduralBackgrounds(0, 480)


def test_procedural_pool_is_order_and_instance_independent():
    """A sample depends on its rng and the pool seed alone: not on what the source made before, nor on
    which instance (worker process) makes it."""
    a = ProceduralBackgrounds(W, H, seed=(7, 0), pool=16)
    b = ProceduralBackgrounds(W, H, seed=(7, 0), pool=16)
    fwd = [a.sample(np.random.default_rng(s)) for s in range(12)]
    back = [b.sample(np.random.default_rng(s)) for s in reversed(range(12))][::-1]
    for x, y in zip(fwd, back):
        assert x.shape == (H, W, 3) and x.dtype == np.uint8
        assert np.array_equal(x, y)
    assert len(a._bases) <= 16
    other = ProceduralBackgrounds(W, H, seed=(7, 1), pool=16).sample(np.random.default_rng(0))
    assert np.abs(other.astype(int) - fwd[0]).mean() > 10.0     # another seed: another pool


def test_procedural_pool_images_vary():
    src = ProceduralBackgrounds(W, H, seed=3, pool=4)              # few pool images: the remix still varies
    outs = [src.sample(np.random.default_rng(s)) for s in range(20)]
    assert len({o.tobytes() for o in outs}) == 20
    means = np.array([o.reshape(-1, 3).mean(0) for o in outs])
    assert means.std(0).min() > 8.0
    assert min(np.abs(outs[i].astype(int) - outs[j]).mean() for i in range(10) for j in range(i)) > 5.0
    fresh = ProceduralBackgrounds(W, H, pool=0)
    assert np.array_equal(fresh.sample(np.random.default_rng(5)), fresh.make(np.random.default_rng(5)))
    with pytest.raises(BackgroundError, match="pool size must be >= 0"):
        ProceduralBackgrounds(W, H, pool=-1)
