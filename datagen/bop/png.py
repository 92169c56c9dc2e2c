"""A fast PNG encoder for greyscale images that are mostly zero: BOP depth maps and instance masks.

The object of a generated image covers a band of its rows; the rows above and below are zero. Generic
encoders (libpng through OpenCV) run their filters and zlib over every row, which costs more than the rest of
writing an image. Here the zero rows are emitted as pre-compressed deflate segments (cached per row length
and count), and only the band of rows that holds something is filtered (PNG filter Up) and compressed
(zlib level 1). The result is a standard PNG (8- or 16-bit greyscale, one zlib stream in one IDAT chunk) that
any decoder reads back bit-exactly.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

__all__ = ["encode_png"]

_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_ZLIB_HEADER = b"\x78\x01"                                  # deflate, 32 KiB window, fastest
_FINAL_BLOCK = zlib.compressobj(1, zlib.DEFLATED, -15).flush()   # an empty last deflate block
_ADLER_MOD = 65521
_zero_segments: dict[tuple[int, int], bytes] = {}           # (row bytes, 2**i rows) -> raw deflate segment


def _chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(data, zlib.crc32(tag)))


def _deflate_segment(data) -> bytes:
    """Raw deflate blocks of ``data``, byte-aligned and not final (a sync flush), so segments concatenate."""
    c = zlib.compressobj(1, zlib.DEFLATED, -15)
    return c.compress(data) + c.flush(zlib.Z_SYNC_FLUSH)


def _zero_rows(row_bytes: int, n: int) -> list[bytes]:
    """Deflate segments for ``n`` all-zero scanlines (filter byte 0 and zero samples), from cached
    power-of-two runs."""
    out, i = [], 0
    while n:
        if n & 1:
            key = (row_bytes, i)
            seg = _zero_segments.get(key)
            if seg is None:
                seg = _zero_segments[key] = _deflate_segment(bytes(row_bytes << i))
            out.append(seg)
        n >>= 1
        i += 1
    return out


def _adler_zeros(adler: int, n: int) -> int:
    """Adler-32 ``adler`` continued over ``n`` zero bytes (a stays, b grows by n * a)."""
    a, b = adler & 0xFFFF, adler >> 16
    return (((b + (n % _ADLER_MOD) * a) % _ADLER_MOD) << 16) | a


def encode_png(img: np.ndarray) -> bytes:
    """PNG file bytes of a greyscale image ``img`` (H, W) uint8, uint16 or bool (stored as 0/255 8-bit)."""
    img = np.ascontiguousarray(img)
    if img.ndim != 2 or img.shape[0] < 1 or img.shape[1] < 1:
        raise ValueError(f"encode_png needs a non-empty (H, W) image, got shape {img.shape}")
    if img.dtype == bool:
        img = img.view(np.uint8) * np.uint8(255)
    if img.dtype == np.uint8:
        bpp, rows = 1, img
    elif img.dtype == np.uint16:
        bpp, rows = 2, img.astype(">u2")
    else:
        raise ValueError(f"encode_png needs uint8, uint16 or bool, got {img.dtype}")
    H, W = img.shape
    row_bytes = 1 + W * bpp
    used = np.flatnonzero(img.any(axis=1))
    r0, r1 = (int(used[0]), int(used[-1]) + 1) if used.size else (H, H)

    segments = _zero_rows(row_bytes, r0)
    adler = _adler_zeros(1, r0 * row_bytes)
    if r1 > r0:
        band = rows[r0:r1].view(np.uint8)            # (rows, W * bpp), big-endian samples
        raw = np.empty((r1 - r0, row_bytes), np.uint8)
        raw[:, 0] = 2                                           # filter Up: byte minus the byte above
        raw[0, 1:] = band[0]                                    # the row above the band is zero
        np.subtract(band[1:], band[:-1], out=raw[1:, 1:])
        segments.append(_deflate_segment(raw))
        adler = zlib.adler32(raw.data, adler)
    segments += _zero_rows(row_bytes, H - r1)
    adler = _adler_zeros(adler, (H - r1) * row_bytes)
    idat = b"".join([_ZLIB_HEADER, *segments, _FINAL_BLOCK, struct.pack(">I", adler)])
    ihdr = struct.pack(">IIBBBBB", W, H, 8 * bpp, 0, 0, 0, 0)
    return b"".join([_SIGNATURE, _chunk(b"IHDR", ihdr), _chunk(b"IDAT", idat), _chunk(b"IEND", b"")])
