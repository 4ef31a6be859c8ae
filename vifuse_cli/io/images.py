"""Cheap checks on encoded frames at ingest: the format from the magic bytes and the image size
from the file header (PNG IHDR, JPEG SOFn), without decoding any pixels.

Raw ``sensor_msgs/msg/Image`` frames are checked for a known encoding and ``step * height`` bytes.
"""

from __future__ import annotations

import struct

import numpy as np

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
    "yuv422": 2,  # UYVY (ROS image_encodings YUV422); converted to bgr8 at ingest
    "uyvy": 2,
    "yuv422_yuy2": 2,  # YUYV, as USB (UVC) cameras send it
    "yuyv": 2,
}

YUV422_TO_BGR = {"yuv422": "COLOR_YUV2BGR_UYVY", "uyvy": "COLOR_YUV2BGR_UYVY",
                 "yuv422_yuy2": "COLOR_YUV2BGR_YUY2", "yuyv": "COLOR_YUV2BGR_YUY2"}


def yuv422_to_bgr8(encoding: str, width: int, height: int, data: bytes | memoryview) -> bytes:
    """Tightly packed YUV 4:2:2 pixels (``encoding`` in :data:`YUV422_TO_BGR`) as bgr8 bytes."""
    import cv2

    yuv = np.frombuffer(data, np.uint8).reshape(height, width, 2)
    return cv2.cvtColor(yuv, getattr(cv2, YUV422_TO_BGR[encoding])).tobytes()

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


def jpeg_size(data: bytes | memoryview) -> tuple[int, int] | None:
    """Width and height from the first SOFn marker (scans marker segments, never the entropy data)."""
    got = _jpeg_sof(data)
    return None if got is None else (got[0], got[1])


def _jpeg_sof(data: bytes | memoryview) -> tuple[int, int, int] | None:
    """(width, height, bytes scanned): the size depends only on ``data[:bytes scanned]``."""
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
            return int(w), int(h), pos + 9
        if marker == 0xDA:  # start of scan before any SOF
            return None
        pos += 2 + seglen
    return None


class JpegSizeCache:
    """:func:`jpeg_size` that reuses the last scan when a frame starts with the same header bytes.

    One camera's encoder writes the same markers (quantization and Huffman tables, SOF) before every
    frame, so comparing that prefix (a few hundred bytes) replaces the marker scan; the result is the
    one a scan would give, since the scan reads nothing past the prefix.
    """

    def __init__(self) -> None:
        self.prefix = b""
        self.size: tuple[int, int] | None = None

    def __call__(self, data: bytes | memoryview) -> tuple[int, int] | None:
        p = self.prefix
        if p and len(data) >= len(p) and data[: len(p)] == p:
            return self.size
        got = _jpeg_sof(data)
        if got is None:
            return None
        self.prefix, self.size = bytes(data[: got[2]]), (got[0], got[1])
        return self.size


def check_compressed_batch(
    buffer: bytes, starts: np.ndarray, ends: np.ndarray, jpeg_cache: JpegSizeCache | None = None
) -> tuple[np.ndarray, list[str], np.ndarray, np.ndarray]:
    """:func:`check_compressed` for the images ``buffer[starts[i]:ends[i]]`` without copying them.

    Returns (valid mask, encoding per image ('' where invalid), widths, heights); the verdicts are
    those of :func:`check_compressed` (tested). JPEG sizes come through ``jpeg_cache``.
    """
    n = len(starts)
    valid = np.zeros(n, bool)
    widths = np.zeros(n, np.int32)
    heights = np.zeros(n, np.int32)
    encodings = [""] * n
    cache = jpeg_cache if jpeg_cache is not None else JpegSizeCache()
    view = memoryview(buffer)
    for i, (s, e) in enumerate(zip(starts.tolist(), ends.tolist(), strict=True)):
        size = None
        if e - s >= 8 and buffer[s : s + 3] == b"\xff\xd8\xff" and buffer[e - 2 : e] == b"\xff\xd9":
            kind, size = "jpeg", cache(view[s:e])
        elif e - s >= 24 and buffer[s : s + 8] == b"\x89PNG\r\n\x1a\n":
            kind, size = "png", png_size(view[s:e])
        else:  # short, trailing padding, or not JPEG/PNG: the reference check decides
            got = check_compressed("", bytes(view[s:e]))
            if not isinstance(got, str):
                kind, size = got[0], (got[1], got[2])
        if size is not None:
            valid[i], encodings[i] = True, kind
            widths[i], heights[i] = size
    return valid, encodings, widths, heights


def check_compressed(fmt_field: str, data: bytes) -> tuple[str, int, int] | str:
    """(encoding, width, height) for a valid JPEG/PNG, else the reason it is undecodable.

    The ``format`` field of CompressedImage (``jpeg``, ``png``, ``bgr8; jpeg compressed bgr8``,
    ``rgb8; compressedDepth``...) is only a hint; the magic bytes decide.
    """
    if not data:
        return "empty image data"
    kind = sniff_format(data)
    if kind is None:
        if "compresseddepth" in fmt_field.lower():
            return "compressedDepth (a depth image: a 12-byte header, then PNG or RVL) is not supported"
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
    if enc in YUV422_TO_BGR and width % 2:
        return f"odd width {width} for {encoding} (4:2:2 pixels come in pairs)"
    return None
