"""Cheap checks on encoded frames at ingest: the format from the magic bytes and the image size
from the file header (PNG IHDR, JPEG SOFn), without decoding any pixels.

Raw ``sensor_msgs/msg/Image`` frames are checked for a known encoding and ``step * height`` bytes.
"""

from __future__ import annotations

import struct

RAW_CHANNELS = {
    "mono8": 1,
    "8uc1": 1,
    "rgb8": 3,
    "bgr8": 3,
    "8uc3": 3,
    "rgba8": 4,
    "bgra8": 4,
    "8uc4": 4,
    "mono16": 2,
    "16uc1": 2,
    "bayer_rggb8": 1,
    "bayer_bggr8": 1,
    "bayer_gbrg8": 1,
    "bayer_grbg8": 1,
}

_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def sniff_format(data: bytes) -> str | None:
    """'jpeg', 'png' or None from the first bytes."""
    if data[:3] == b"\xff\xd8\xff":
        return "jpeg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    return None


def png_size(data: bytes) -> tuple[int, int] | None:
    if len(data) < 24 or data[12:16] != b"IHDR":
        return None
    w, h = struct.unpack_from(">II", data, 16)
    return int(w), int(h)


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """Width and height from the first SOFn marker (scans marker segments, never the entropy data)."""
    pos, n = 2, len(data)
    while pos + 4 <= n:
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            pos += 2
            continue
        (seglen,) = struct.unpack_from(">H", data, pos + 2)
        if marker in _JPEG_SOF:
            if pos + 9 > n:
                return None
            h, w = struct.unpack_from(">HH", data, pos + 5)
            return int(w), int(h)
        if marker == 0xDA:  # start of scan before any SOF
            return None
        pos += 2 + seglen
    return None


def check_compressed(fmt_field: str, data: bytes) -> tuple[str, int, int] | str:
    """(encoding, width, height) for a valid JPEG/PNG, else the reason it is undecodable.

    The ``format`` field of CompressedImage (``jpeg``, ``png``, ``bgr8; jpeg compressed bgr8``,
    ``rgb8; compressedDepth``...) is only a hint; the magic bytes decide.
    """
    if not data:
        return "empty image data"
    kind = sniff_format(data)
    if kind is None:
        return f"not JPEG or PNG data (format field {fmt_field!r})"
    size = png_size(data) if kind == "png" else jpeg_size(data)
    if size is None:
        return f"{kind} header unreadable"
    if kind == "jpeg" and not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
        return "jpeg data truncated (no end-of-image marker)"
    return kind, size[0], size[1]


def check_raw(encoding: str, width: int, height: int, step: int, nbytes: int) -> str | None:
    """None if a raw Image is consistent, else why not."""
    enc = encoding.lower()
    if enc not in RAW_CHANNELS:
        return f"unsupported raw encoding {encoding!r} (supported: {', '.join(sorted(RAW_CHANNELS))})"
    if width <= 0 or height <= 0:
        return f"image size {width}x{height}"
    if step < width * RAW_CHANNELS[enc]:
        return f"step {step} < width {width} x {RAW_CHANNELS[enc]} bytes"
    if nbytes != step * height:
        return f"{nbytes} data bytes, expected step x height = {step * height}"
    return None
