"""Background images: photos from a folder (SUN397, VOC, COCO, ... searched recursively) or procedural clutter.

Every source has ``width``, ``height`` and ``sample(rng) -> (H, W, 3) uint8 RGB``; the output depends only on
``rng`` (and the files), never on what the source produced before, so images do not change with the number of
workers or the order of work (docs/design.md, Seeds and determinism).
"""

from __future__ import annotations

import logging
import math
from collections import OrderedDict
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from ..config.pipeline import is_procedural
from ..errors import DatagenError

__all__ = ["BackgroundError", "IMAGE_EXTENSIONS", "FolderBackgrounds", "ProceduralBackgrounds",
           "background_source", "image_size", "image_size_from_header"]

logger = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")


class BackgroundError(DatagenError, ValueError):
    """A background source cannot give images (missing or empty folder, every file unreadable)."""


def _check_size(width: int, height: int) -> tuple[int, int]:
    if int(width) <= 0 or int(height) <= 0:
        raise BackgroundError(f"background size must be positive, got width={width} height={height}")
    return int(width), int(height)


# ----------------------------------------------------------------------------------------------- headers


def image_size(path: str | Path) -> tuple[int, int] | None:
    """(width, height) of a JPEG or PNG file from its header (no decoding); None when unreadable or another
    format."""
    try:
        with open(path, "rb") as f:
            return image_size_from_header(f.read(1 << 16))
    except OSError:
        return None


def image_size_from_header(data: bytes) -> tuple[int, int] | None:
    """(width, height) read from a PNG or JPEG header without decoding; None for other or broken data."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24 and data[12:16] == b"IHDR":
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if data[:2] != b"\xff\xd8":
        return None
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:                        # fill byte
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # stand-alone markers, no length
            i += 2
            continue
        length = int.from_bytes(data[i + 2:i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # SOFn: P, height, width
            if i + 9 > n:
                return None
            return int.from_bytes(data[i + 7:i + 9], "big"), int.from_bytes(data[i + 5:i + 7], "big")
        if length < 2:
            return None
        i += 2 + length
    return None


# ------------------------------------------------------------------------------------------------ folder


class Backgrounds(Protocol):
    """A background source: ``sample(rng)`` gives one (H, W, 3) uint8 RGB image at the camera's size."""

    def sample(self, rng: np.random.Generator) -> np.ndarray: ...


class FolderBackgrounds:
    """Photos from ``folder`` and every folder below it, cropped and scaled to ``width`` x ``height``.

    Files with the extensions in :data:`IMAGE_EXTENSIONS` (any case) are used, sorted by their path relative to
    ``folder``. ``sample`` draws a file uniformly; a file that does not decode is logged once, counted in
    :attr:`skipped` and another file is drawn (a draw among all files again, so the result does not depend on
    which files this instance met before). The crop keeps the aspect ratio: the largest W:H window that fits
    the image, scaled by a factor uniform in [``min_scale``, 1], placed uniformly, resized to W x H (images
    smaller than the output are upscaled), flipped left-right with probability 0.5 when ``flip``.

    Decoded images are kept in an LRU cache of ``cache_size`` images (0: none). A PNG or JPEG at least 2, 4 or 8
    times the output size in both directions is decoded at that reduction (``cv2.IMREAD_REDUCED_COLOR_*``),
    never below the output size.
    """

    def __init__(self, folder: str | Path, width: int, height: int, min_scale: float = 0.5, flip: bool = True,
                 cache_size: int = 64):
        self.folder = Path(folder)
        self.width, self.height = _check_size(width, height)
        if not 0.0 < float(min_scale) <= 1.0:
            raise BackgroundError(f"min_scale must be in (0, 1], got {min_scale}")
        self.min_scale = float(min_scale)
        self.flip = bool(flip)
        self.cache_size = max(0, int(cache_size))
        if not self.folder.is_dir():
            raise BackgroundError(f"{self.folder}: background folder not found")
        files = [p for p in self.folder.rglob("*") if p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file()]
        if not files:
            raise BackgroundError(f"{self.folder}: no background images ({', '.join(IMAGE_EXTENSIONS)}) found "
                                  f"in the folder or below it")
        self.files = sorted(files, key=lambda p: p.relative_to(self.folder).as_posix())
        self._bad: set[int] = set()
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()

    def __len__(self) -> int:
        return len(self.files)

    @property
    def skipped(self) -> int:
        """Number of files found unreadable so far (each logged once)."""
        return len(self._bad)

    def _decode(self, path: Path) -> np.ndarray | None:
        """(h, w, 3) uint8 RGB, or None when the file cannot be read or decoded."""
        try:
            data = np.fromfile(path, dtype=np.uint8)
        except OSError:
            return None
        if data.size == 0:
            return None
        flag = cv2.IMREAD_COLOR
        size = image_size_from_header(data[:65536].tobytes())
        if size is not None:
            w, h = size
            for f, reduced in ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4),
                               (2, cv2.IMREAD_REDUCED_COLOR_2)):
                if w // f >= self.width and h // f >= self.height:
                    flag = reduced
                    break
        img = cv2.imdecode(data, flag)
        if img is None and flag != cv2.IMREAD_COLOR:
            img = cv2.imdecode(data, cv2.IMREAD_COLOR)
        if img is None or img.ndim != 3 or img.shape[0] == 0 or img.shape[1] == 0:
            return None
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    def _image(self, idx: int) -> np.ndarray | None:
        img = self._cache.get(idx)
        if img is not None:
            self._cache.move_to_end(idx)
            return img
        img = self._decode(self.files[idx])
        if img is None:
            self._bad.add(idx)
            logger.warning("%s: unreadable background image, skipped", self.files[idx])
            return None
        if self.cache_size:
            self._cache[idx] = img
            while len(self._cache) > self.cache_size:
                self._cache.popitem(last=False)
        return img

    def _pick(self, rng: np.random.Generator) -> np.ndarray:
        n = len(self.files)
        while True:
            if len(self._bad) == n:
                raise BackgroundError(f"{self.folder}: none of the {n} background images could be read")
            idx = int(rng.integers(n))
            if idx in self._bad:
                continue
            img = self._image(idx)
            if img is not None:
                return img

    def crop(self, img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Random aspect-preserving crop of ``img`` (h, w, 3), resized to (H, W, 3)."""
        h, w = img.shape[:2]
        aspect = self.width / self.height
        cw, ch = min(w, h * aspect), min(h, w / aspect)   # largest window of the output's aspect
        s = rng.uniform(self.min_scale, 1.0)
        cw_i = int(np.clip(round(cw * s), 1, w))
        ch_i = int(np.clip(round(ch * s), 1, h))
        x0 = int(rng.integers(0, w - cw_i + 1))
        y0 = int(rng.integers(0, h - ch_i + 1))
        flip = self.flip and rng.random() < 0.5
        patch = img[y0:y0 + ch_i, x0:x0 + cw_i]
        interp = cv2.INTER_AREA if cw_i > self.width else cv2.INTER_LINEAR
        out = cv2.resize(patch, (self.width, self.height), interpolation=interp)
        if flip:
            out = np.ascontiguousarray(out[:, ::-1])
        return out

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        """(H, W, 3) uint8 RGB background."""
        return self.crop(self._pick(rng), rng)


# -------------------------------------------------------------------------------------------- procedural


class ProceduralBackgrounds:
    """Procedural clutter, the embedded default: no files needed.

    :meth:`make` builds an image from scratch: at quarter resolution, multi-octave value noise (random colours
    per octave) mixed with a linear gradient and, often, a stripe or checker pattern in a random region; then
    upscaled to W x H, 4..24 random shapes drawn on it (rectangles, circles, ellipses, lines, polygons; filled
    or outlined; random colours) and blurred slightly (about 2.5 ms for 640x480).

    With ``pool`` > 0 (the default), :meth:`sample` works like a folder of ``pool`` such images made at 1.25
    times the output size: it draws one, takes a W x H window of it at a random place, maps its colours by
    a random saturation, gain and offset per channel, flips it half the time and draws 0..6 fresh shapes on it
    (about 0.5 ms). Pool image ``i`` is made from the seed ``(seed..., i)`` alone, on first use, so every
    process holds the same pool and the output depends only on ``rng`` and ``seed``. ``pool=0``: every sample
    is a :meth:`make`.
    """

    BASE_SCALE = 1.25           # pool images are this much larger than the output: room for the window

    def __init__(self, width: int, height: int, seed: int | tuple = 0, pool: int = 64):
        self.width, self.height = _check_size(width, height)
        if int(pool) < 0:
            raise BackgroundError(f"procedural pool size must be >= 0, got {pool}")
        self.pool = int(pool)
        self.seed = tuple(int(v) for v in np.atleast_1d(seed))
        self.lw = max(2, math.ceil(self.width / 4))
        self.lh = max(2, math.ceil(self.height / 4))
        yy, xx = np.mgrid[0:self.lh, 0:self.lw].astype(np.float32)
        self._xx, self._yy = xx / self.lw, yy / self.lh       # [0, 1) coordinates of the low-res grid
        self._bases: dict[int, np.ndarray] = {}
        self._base_maker: ProceduralBackgrounds | None = None

    def _noise(self, rng: np.random.Generator) -> np.ndarray:
        """(lh, lw, 3) float32 in about [0, 1]: value noise, octaves of doubling frequency, weight x persistence.

        The octaves are summed on the finest octave's lattice and upscaled once (bicubic)."""
        base = int(rng.integers(2, 6))
        octaves = int(rng.integers(3, 6))
        persistence = float(rng.uniform(0.35, 0.7))
        fw = min(self.lw, base * 2 ** (octaves - 1)) + 1
        fh = min(self.lh, max(1, round((fw - 1) * self.lh / self.lw))) + 1
        acc = np.zeros((fh, fw, 3), np.float32)
        total, amp = 0.0, 1.0
        for o in range(octaves):
            gw = min(fw - 1, base * 2 ** o)
            gh = min(fh - 1, max(1, round(gw * self.lh / self.lw)))
            grid: np.ndarray = rng.random((gh + 1, gw + 1, 3), dtype=np.float32)
            if rng.random() < 0.5:  # grey octave: luminance texture rather than colour blotches
                grid[:] = grid[..., :1]
            if grid.shape[:2] != acc.shape[:2]:
                grid = cv2.resize(grid, (fw, fh), interpolation=cv2.INTER_CUBIC)
            acc += amp * grid
            total += amp
            amp *= persistence
        acc *= 1.0 / total
        return cv2.resize(acc, (self.lw, self.lh), interpolation=cv2.INTER_CUBIC)

    def _gradient(self, rng: np.random.Generator) -> np.ndarray:
        a = float(rng.uniform(0, 2 * np.pi))
        proj = math.cos(a) * self._xx + math.sin(a) * self._yy
        lo, hi = float(proj.min()), float(proj.max())
        proj = (proj - lo) * (1.0 / max(hi - lo, 1e-6))
        c0, c1 = rng.random(3, dtype=np.float32), rng.random(3, dtype=np.float32)
        return c0 + proj[..., None] * (c1 - c0)

    def _pattern(self, rng: np.random.Generator) -> np.ndarray:
        """(lh, lw) float32 in [0, 1]: stripes (sine or hard) or a checkerboard at a random angle and period."""
        a = float(rng.uniform(0, np.pi))
        inv_period = 1.0 / float(rng.uniform(0.02, 0.2))
        u = (math.cos(a) * inv_period) * self._xx + (math.sin(a) * inv_period) * self._yy
        kind = int(rng.integers(3))
        if kind == 0:
            return 0.5 + 0.5 * np.sin((2 * math.pi) * u)
        if kind == 1:
            return (np.floor(u) % 2).astype(np.float32)
        v = (-math.sin(a) * inv_period) * self._xx + (math.cos(a) * inv_period) * self._yy
        return ((np.floor(u) + np.floor(v)) % 2).astype(np.float32)

    def _shapes(self, img: np.ndarray, rng: np.random.Generator, lo: int = 4, hi: int = 25) -> None:
        """Draw lo..hi-1 random shapes on ``img`` (H, W, 3) uint8 in place."""
        H, W = img.shape[:2]
        scale = max(W, H)
        for _ in range(int(rng.integers(lo, hi))):
            colour = tuple(int(c) for c in rng.integers(0, 256, 3))
            filled = rng.random() < 0.6
            thick = -1 if filled else int(rng.integers(1, max(2, scale // 80)))
            kind = int(rng.integers(5))
            cx, cy = int(rng.integers(0, W)), int(rng.integers(0, H))
            size = int(scale * rng.uniform(0.02, 0.25))
            if kind == 0:
                w2, h2 = int(size * rng.uniform(0.3, 1.5)), int(size * rng.uniform(0.3, 1.5))
                cv2.rectangle(img, (cx - w2, cy - h2), (cx + w2, cy + h2), colour, thick)
            elif kind == 1:
                cv2.circle(img, (cx, cy), max(1, size), colour, thick, cv2.LINE_AA)
            elif kind == 2:
                axes = (max(1, size), max(1, int(size * rng.uniform(0.2, 1.0))))
                cv2.ellipse(img, (cx, cy), axes, float(rng.uniform(0, 180)), 0, 360, colour, thick, cv2.LINE_AA)
            elif kind == 3:
                end = (cx + int(rng.normal() * size * 2), cy + int(rng.normal() * size * 2))
                cv2.line(img, (cx, cy), end, colour, int(rng.integers(1, max(2, scale // 60))), cv2.LINE_AA)
            else:
                n = int(rng.integers(3, 8))
                ang = np.sort(rng.uniform(0, 2 * np.pi, n))
                rad = size * rng.uniform(0.4, 1.0, n)
                pts = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], 1).round().astype(np.int32)
                if filled:
                    cv2.fillPoly(img, [pts], colour, cv2.LINE_AA)
                else:
                    cv2.polylines(img, [pts], True, colour, thick, cv2.LINE_AA)

    def make(self, rng: np.random.Generator) -> np.ndarray:
        """(H, W, 3) uint8 RGB background made from scratch."""
        low = self._noise(rng)
        g = float(rng.uniform(0.0, 0.8))
        low = (1.0 - g) * low + g * self._gradient(rng)
        if rng.random() < 0.6:
            pat = self._pattern(rng)[..., None]
            c0, c1 = rng.random(3, dtype=np.float32), rng.random(3, dtype=np.float32)
            x0, x1 = np.sort(rng.integers(0, self.lw + 1, 2))
            y0, y1 = np.sort(rng.integers(0, self.lh + 1, 2))
            if x1 - x0 < self.lw // 4:
                x0, x1 = 0, self.lw
            if y1 - y0 < self.lh // 4:
                y0, y1 = 0, self.lh
            alpha = float(rng.uniform(0.4, 1.0))
            region = low[y0:y1, x0:x1]
            region *= 1.0 - alpha
            region += alpha * (c0 + pat[y0:y1, x0:x1] * (c1 - c0))
        contrast = float(rng.uniform(0.6, 1.6))
        low = low * (255.0 * contrast) + (127.5 * (1.0 - contrast) + 0.5)  # contrast about mid-grey, rounded
        low8 = np.clip(low, 0.0, 255.0).astype(np.uint8)
        img = cv2.resize(low8, (self.width, self.height), interpolation=cv2.INTER_LINEAR)
        self._shapes(img, rng)
        img = cv2.GaussianBlur(img, (3, 3), float(rng.uniform(0.3, 1.0)))
        return img

    def _base(self, i: int) -> np.ndarray:
        """Pool image ``i``: (ceil(1.25 H), ceil(1.25 W), 3) uint8, made from the seed (seed..., i)."""
        img = self._bases.get(i)
        if img is None:
            if self._base_maker is None:
                self._base_maker = ProceduralBackgrounds(math.ceil(self.width * self.BASE_SCALE),
                                                         math.ceil(self.height * self.BASE_SCALE), pool=0)
            img = self._bases[i] = self._base_maker.make(np.random.default_rng([*self.seed, i]))
        return img

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        """(H, W, 3) uint8 RGB background."""
        if not self.pool:
            return self.make(rng)
        base = self._base(int(rng.integers(self.pool)))
        y0 = int(rng.integers(0, base.shape[0] - self.height + 1))
        x0 = int(rng.integers(0, base.shape[1] - self.width + 1))
        sat = rng.uniform(0.4, 1.6)                               # saturation about the luminance
        mix = sat * np.eye(3) + (1.0 - sat) * np.array([[0.299, 0.587, 0.114]])
        M = np.empty((3, 4), np.float32)
        M[:, :3] = rng.uniform(0.6, 1.4, 3)[:, None] * mix          # then a gain per channel
        M[:, 3] = rng.uniform(-40.0, 40.0, 3)                       # and an offset
        img = cv2.transform(base[y0:y0 + self.height, x0:x0 + self.width], M)
        if rng.random() < 0.5:
            img = cv2.flip(img, int(rng.integers(-1, 2)))      # left-right, up-down or both
        self._shapes(img, rng, 0, 7)
        return img


# ------------------------------------------------------------------------------------------------ choice


def background_source(spec: str, width: int, height: int, base_dir: str | Path = ".", seed: int | tuple = 0,
                      procedural_pool: int = 64, **kwargs):
    """'procedural' -> :class:`ProceduralBackgrounds` (with ``seed`` and ``procedural_pool``); anything else is
    a folder (relative to ``base_dir``, the pipeline file's folder) -> :class:`FolderBackgrounds` (``kwargs``
    go to it)."""
    if not isinstance(spec, str) or not spec.strip():
        raise BackgroundError(f"background source must be 'procedural' or a folder path, got {spec!r}")
    if is_procedural(spec):
        return ProceduralBackgrounds(width, height, seed=seed, pool=procedural_pool)
    path = Path(spec).expanduser()
    if not path.is_absolute():
        path = Path(base_dir) / path
    return FolderBackgrounds(path, width, height, **kwargs)
