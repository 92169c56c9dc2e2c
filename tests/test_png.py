"""The PNG encoder of depth maps and masks reads back bit-exactly through libpng (OpenCV)."""
import struct
import zlib

import cv2
import numpy as np
import pytest

from datagen.bop.png import encode_png


def decode(data: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert img is not None, "libpng refused the file"
    return img


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, bool])
def test_random_bands_round_trip(dtype):
    rng = np.random.default_rng(3)
    hi = {np.uint8: 256, np.uint16: 65536, bool: 2}[dtype]
    for trial in range(150):
        H, W = (int(v) for v in rng.integers(1, 70, 2))
        img = np.zeros((H, W), dtype)
        if trial % 5:                         # a filled box anywhere, touching the borders or not
            y0, y1 = np.sort(rng.integers(0, H + 1, 2))
            x0, x1 = np.sort(rng.integers(0, W + 1, 2))
            img[y0:y1, x0:x1] = rng.integers(0, hi, (y1 - y0, x1 - x0)).astype(dtype)
        if trial % 7 == 0:                    # scattered pixels: several bands of rows with zero rows between
            img.flat[rng.integers(0, H * W, 5)] = 1
        back = decode(encode_png(img))
        ref = img.astype(np.uint8) * 255 if dtype == bool else img
        assert back.dtype == ref.dtype and back.shape == ref.shape
        assert np.array_equal(back, ref), (trial, H, W)


def test_full_size_depth_and_edge_cases():
    d = np.zeros((480, 640), np.uint16)
    yy, xx = np.mgrid[100:300, 200:420]
    d[100:300, 200:420] = (5000 + 3 * xx + 7 * yy).astype(np.uint16)
    for img in (d, np.zeros_like(d), np.full((480, 640), 65535, np.uint16), d[::-1, ::2],
                np.zeros((1, 1), np.uint8), np.full((1, 1), 7, np.uint8), np.eye(600, dtype=bool)):
        ref = img.astype(np.uint8) * 255 if img.dtype == bool else img
        assert np.array_equal(decode(encode_png(img)), ref)
    # a depth map compresses about as well as libpng's own encoder does
    ok, ref = cv2.imencode(".png", d, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    assert len(encode_png(d)) < 2 * len(ref)


def test_stream_structure():
    """One IHDR with the right header fields, a zlib stream whose Adler-32 and CRCs check."""
    img = np.zeros((50, 40), np.uint16)
    img[20:30, 5:9] = 1234
    data = encode_png(img)
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, chunks = 8, []
    while pos < len(data):
        n, tag = struct.unpack(">I4s", data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + n]
        assert struct.unpack(">I", data[pos + 8 + n:pos + 12 + n])[0] == zlib.crc32(tag + body)
        chunks.append((tag, body))
        pos += 12 + n
    assert [t for t, _ in chunks] == [b"IHDR", b"IDAT", b"IEND"]
    assert struct.unpack(">IIBBBBB", chunks[0][1]) == (40, 50, 16, 0, 0, 0, 0)
    raw = zlib.decompress(chunks[1][1])              # checks the Adler-32 too
    assert len(raw) == 50 * (1 + 40 * 2)


def test_bad_input():
    with pytest.raises(ValueError, match="uint8, uint16 or bool"):
        encode_png(np.zeros((4, 4), np.float32))
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        encode_png(np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        encode_png(np.zeros((0, 4), np.uint8))
