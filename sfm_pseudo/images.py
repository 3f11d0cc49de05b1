"""Image files: header-only size probing and reading with clear errors."""

from __future__ import annotations

import functools
import struct
from pathlib import Path

import cv2
import numpy as np

from .errors import InputError

# OpenCV's warnings (libpng's on damaged ancillary chunks, ...) go to the terminal past every
# report; what matters about an image this module says itself, as an InputError.
cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)

_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of a PNG or JPEG from its header, without decoding the pixels.

    Other formats (and headers this parser does not understand) fall back to decoding with
    OpenCV. Raises InputError for an empty or unreadable file.
    """
    with open(path, "rb") as f:
        head = f.read(64 * 1024)
    if not head:
        raise InputError(path, "", "empty image file")
    if head[:8] == b"\x89PNG\r\n\x1a\n" and len(head) >= 24 and head[12:16] == b"IHDR":
        w, h = struct.unpack(">II", head[16:24])
        return int(w), int(h)
    if head[:2] == b"\xff\xd8":
        size = _jpeg_size(path)
        if size is not None:
            return size
    img = read_image(path, grayscale=True)
    return img.shape[1], img.shape[0]


def _jpeg_size(path: Path) -> tuple[int, int] | None:
    """Walk the JPEG markers up to the first start-of-frame segment."""
    with open(path, "rb") as f:
        f.read(2)
        while True:
            byte = f.read(1)
            while byte and byte != b"\xff":
                byte = f.read(1)
            while byte == b"\xff":
                byte = f.read(1)
            if not byte:
                return None
            marker = byte[0]
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                continue
            raw = f.read(2)
            if len(raw) < 2:
                return None
            length = struct.unpack(">H", raw)[0]
            if marker in _JPEG_SOF:
                seg = f.read(5)
                if len(seg) < 5:
                    return None
                h, w = struct.unpack(">HH", seg[1:5])
                return int(w), int(h)
            f.seek(length - 2, 1)


_REDUCED_GRAY = {
    1: cv2.IMREAD_GRAYSCALE,
    2: cv2.IMREAD_REDUCED_GRAYSCALE_2,
    4: cv2.IMREAD_REDUCED_GRAYSCALE_4,
    8: cv2.IMREAD_REDUCED_GRAYSCALE_8,
}


def read_image(path: Path, *, grayscale: bool = False, reduce: int = 1) -> np.ndarray:
    """Decode an image: (H, W) uint8 when grayscale, else (H, W, 3) uint8 RGB.

    reduce (grayscale only): 2, 4 or 8 decodes at that fraction of the size (JPEG scales in the
    DCT domain, much faster than decoding in full and resizing). Raises InputError naming the
    file when it is missing, empty or not decodable (OpenCV returns None for truncated files).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "", "image file not found")
    if path.stat().st_size == 0:
        raise InputError(path, "", "empty image file")
    _check_complete(path)
    bits = png_significant_bits(path)
    if bits is not None:
        return _read_deep_png(path, bits, grayscale=grayscale, reduce=reduce)
    flag = _REDUCED_GRAY[reduce] if grayscale else cv2.IMREAD_COLOR
    img = cv2.imread(str(path), flag)
    if img is None:
        raise InputError(path, "", "image cannot be decoded (corrupt or truncated)")
    return img if grayscale else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def png_significant_bits(path: Path) -> int | None:
    """For a 16-bit PNG, the bits its samples use: the sBIT chunk's when it has one, else None
    here (read_image then takes them from the pixels); None for any other file."""
    with open(path, "rb") as f:
        head = f.read(64 * 1024)
    if head[:8] != b"\x89PNG\r\n\x1a\n" or len(head) < 26 or head[24] != 16:
        return None
    pos = 8
    while pos + 8 <= len(head):
        length, kind = struct.unpack(">I4s", head[pos : pos + 8])
        if kind == b"sBIT":
            return max(head[pos + 8 : pos + 8 + length] or b"\x10")
        if kind == b"IDAT":
            break
        pos += 12 + length
    return 0  # 16-bit, no sBIT: from the pixels


def _read_deep_png(path: Path, bits: int, *, grayscale: bool, reduce: int) -> np.ndarray:
    """A 16-bit PNG as uint8 scaled by the bits its samples use: OpenCV keeps the top 8 of 16
    bits, so 12-bit data stored in 16 bits (0-4095) decodes nearly black. Without an sBIT chunk
    the bits are the fewest of 10, 12, 14, 16 that hold the image's largest sample."""
    img = cv2.imread(
        str(path), cv2.IMREAD_ANYDEPTH | (cv2.IMREAD_GRAYSCALE if grayscale else cv2.IMREAD_COLOR)
    )
    if img is None:
        raise InputError(path, "", "image cannot be decoded (corrupt or truncated)")
    if not bits:
        top = int(img.max())
        bits = next(b for b in (10, 12, 14, 16) if top < 2**b)
    img = np.clip(np.rint(img.astype(np.float32) * (255.0 / (2**bits - 1))), 0, 255).astype(
        np.uint8
    )
    if reduce > 1:
        img = cv2.resize(
            img,
            (-(-img.shape[1] // reduce), -(-img.shape[0] // reduce)),
            interpolation=cv2.INTER_AREA,
        )
    return img if grayscale else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _check_complete(path: Path) -> None:
    """Refuse PNG/JPEG files cut short: libjpeg decodes a truncated JPEG into a partly grey
    image with only a warning, which would silently become wrong matches."""
    with open(path, "rb") as f:
        head = f.read(8)
        f.seek(max(0, path.stat().st_size - 64))
        tail = f.read()
    if head[:2] == b"\xff\xd8" and b"\xff\xd9" not in tail:
        raise InputError(path, "", "truncated JPEG (no end-of-image marker)")
    if head == b"\x89PNG\r\n\x1a\n" and b"IEND" not in tail:
        raise InputError(path, "", "truncated PNG (no IEND chunk)")


def read_mask(path: Path, *, size: tuple[int, int]) -> np.ndarray:
    """Occlusion mask as (H, W) bool, True = valid; InputError naming the file unless it is one
    (mask_problem)."""
    problem = mask_problem(path, size)
    if problem:
        raise InputError(path, "", problem)
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED) > 127


def mask_problem(path: Path, size: tuple[int, int]) -> str | None:
    """Why `path` is not an occlusion mask of a (width, height) camera, or None: a mask is an
    8-bit single-channel image of that size holding 0 (masked) and 255 (valid) only, with some
    valid pixels. A 0/1 mask, a colour image or an all-zero one would mask the whole camera."""
    path = Path(path)
    try:
        stat = path.stat()
    except OSError as exc:
        return f"cannot be read ({exc.strerror or exc})"
    return _mask_problem(str(path), stat.st_mtime_ns, stat.st_size, tuple(size))


@functools.lru_cache(maxsize=256)  # every manifest load checks each camera's mask
def _mask_problem(path: str, _mtime: int, _bytes: int, size: tuple[int, int]) -> str | None:
    try:
        _check_complete(Path(path))
    except InputError as exc:
        return exc.reason
    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if img is None:
        return "not a readable image"
    if img.ndim != 2 or img.dtype != np.uint8:
        channels = 1 if img.ndim == 2 else img.shape[2]
        return (
            f"a mask is 8-bit single-channel (0 = masked, 255 = valid), this is {channels}-"
            f"channel {img.dtype}"
        )
    if (img.shape[1], img.shape[0]) != tuple(size):
        return f"mask is {img.shape[1]}x{img.shape[0]}, camera is {size[0]}x{size[1]}"
    counts = np.bincount(img.ravel(), minlength=256)
    other = np.flatnonzero(counts[1:255]) + 1
    if len(other):
        return f"holds {other[0]}, not only 0 (masked) and 255 (valid): a 0/1 mask masks all"
    if counts[255] == 0:
        return "masks every pixel (no 255 in it)"
    return None
