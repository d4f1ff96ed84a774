"""Image files of a dataset: PNG and JPEG read and checked (a truncated or corrupt file is one line naming it,
never a silent black image) and written atomically. Arrays are (H, W, 3) uint8 RGB."""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np

from snapseg.infra.atomic import atomic_path
from snapseg.infra.errors import InputError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_problem(data: bytes) -> str | None:
    """Why a PNG file is incomplete or corrupt (its chunks walked, CRCs checked), or None."""
    pos = len(PNG_SIGNATURE)
    while pos + 12 <= len(data):
        n = int.from_bytes(data[pos : pos + 4], "big")
        kind = data[pos + 4 : pos + 8]
        end = pos + 12 + n
        if end > len(data):
            break
        if zlib.crc32(data[pos + 4 : end - 4]) != int.from_bytes(data[end - 4 : end], "big"):
            return f"corrupt PNG (CRC mismatch in its {kind.decode('latin-1')!r} chunk at byte {pos})"
        if kind == b"IEND":
            return None
        pos = end
    return f"truncated PNG ({len(data)} bytes end before its IEND chunk)"


def _jpeg_problem(data: bytes) -> str | None:
    """Why a JPEG file is incomplete (no end-of-image marker after its first scan), or None."""
    pos = 2
    while pos + 4 <= len(data) and data[pos] == 0xFF:
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
        elif 0xD0 <= marker <= 0xD8 or marker == 0x01:  # markers without a length
            pos += 2
        elif marker == 0xDA:  # start of scan: entropy-coded data never holds FF D9 (FF is stuffed as FF 00)
            return (
                None
                if data.find(b"\xff\xd9", pos) >= 0
                else f"truncated JPEG ({len(data)} bytes end before its end-of-image marker)"
            )
        else:
            pos += 2 + int.from_bytes(data[pos + 2 : pos + 4], "big")
    if pos + 4 <= len(data):
        return f"corrupt JPEG (no marker at byte {pos})"
    return f"truncated JPEG ({len(data)} bytes end before its image data)"


def read_image(path: str | Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB image; InputError if missing, truncated or unreadable. PNG and JPEG files are
    checked to be complete before decoding: the decoders would write a warning of their own to stderr and
    a truncated JPEG would decode as a grey-padded image."""
    import cv2  # lazy: 0.3 s, and `snapseg validate --help` reaches this module

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "image file does not exist")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror or e}") from None
    problem = (
        "empty file (0 bytes)"
        if not data
        else _png_problem(data)
        if data.startswith(PNG_SIGNATURE)
        else _jpeg_problem(data)
        if data.startswith(b"\xff\xd8")
        else None
    )
    if problem is not None:
        raise InputError(path, f"not a readable image: {problem}")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)  # EXIF orientation applied as imread
    if img is None:
        raise InputError(path, "not a readable image (corrupt or unknown format)")
    return img[..., ::-1].copy()


def write_image(path: str | Path, rgb: np.ndarray, quality: int = 92) -> None:
    """Write an (H, W, 3) uint8 RGB (or (H, W) gray/label) image atomically; format from the suffix."""
    import cv2  # lazy: 0.3 s, and `snapseg validate --help` reaches this module

    arr = rgb[..., ::-1] if rgb.ndim == 3 else rgb
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if str(path).lower().endswith((".jpg", ".jpeg")) else []
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(arr), params):
            raise OSError(f"cannot write image {path}")
