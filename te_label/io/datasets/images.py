"""Camera images for the stages: checks (exist, readable, the calibrated size) and one decode per frame.

``FrameImages`` holds the decoded images of one frame: each camera image is read and decoded
once, on first use, and the array is shared by every model that needs its pixels (the detector
takes BGR, a dense depth network RGB), so a frame labelled with a detector and a depth network
reads each of its images once.
"""

from __future__ import annotations

import io
import zlib
from pathlib import Path
from typing import Optional

import numpy as np
from PIL import Image, UnidentifiedImageError

from te_label.foundation.errors import FrameError
from te_label.foundation.records import CameraView
from te_label.io.datasets.values import MAX_IMAGE_BYTES, regular_file

_JPEG_EOI = b"\xff\xd9"
_JPEG_SOI = b"\xff\xd8"


def check_image(view: CameraView, frame_token: str, decode: bool = False) -> None:
    """Raise FrameError unless the image exists, is readable, is whole and has the calibrated size.

    By default (the cheap check) the header gives the size and ``structure_problem`` checks a JPEG's
    or PNG's structure without decoding it (a cut file, a block of garbage, a changed PNG byte);
    other formats are decoded. ``decode=True`` (``--strict-images``) decodes every image as well
    (JPEGs in draft mode, 1/8 scale) and runs the structure check too; the walk is the JPEG check in both
    (it supersedes an end-marker test and a scan for impossible markers after the first scan, which also
    refused the APPn / COM segments T.81 allows between the scans of a progressive JPEG).
    """
    path = view.image_path
    regular_file(path, frame_token, "image", f"{view.name} image", MAX_IMAGE_BYTES)  # a FIFO would block open()
    try:
        with open(path, "rb") as fh:  # one read for the header, the structure and the pixels
            data = fh.read()
        problem = structure_problem(data)
        with Image.open(io.BytesIO(data)) as im:
            size, fmt = im.size, im.format
            if decode or fmt not in ("JPEG", "PNG"):  # a format the structure check does not know: decode it
                if fmt == "JPEG":
                    im.draft("RGB", (max(1, size[0] // 8), max(1, size[1] // 8)))
                im.load()
        if problem:
            raise OSError(f"{fmt} data is damaged ({problem})")
    except FileNotFoundError:
        raise FrameError(frame_token, f"{view.name} image is missing", path, "image") from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise FrameError(frame_token, f"{view.name} image cannot be decoded: {exc}", path, "image") from None
    except Exception as exc:  # a third-party image plugin failing on garbage (e.g. a missing HEIF module)
        raise FrameError(
            frame_token, f"{view.name} image cannot be decoded: {type(exc).__name__}: {exc}", path, "image"
        ) from None
    cam = view.camera
    if size != (cam.width_px, cam.height_px):
        raise FrameError(
            frame_token,
            f"{view.name} image is {size[0]}x{size[1]} but the calibration says {cam.width_px}x{cam.height_px}",
            path,
            "image",
        )


# -- the cheap structural check (the default): JPEG marker walk, PNG chunk CRCs -----------------------
#
# Why our own walk and not a decoder: decoding a 1600x900 JPEG costs ~6 ms (libjpeg, even at 1/8 scale
# most of it is the Huffman decoding), about twice the lift of a frame; the walk below reads the bytes
# once with numpy. What it checks (ITU-T T.81 Annex B, the JPEG interchange format; PNG: ISO/IEC 15948
# sections 5.3-5.6):
# - JPEG: SOI first; every marker segment's length inside the file; a frame header (SOFn) before the
#   first scan; after each SOS header, the entropy-coded data may hold 0xFF only as 0xFF00 (stuffing),
#   RST0-7 (in their cyclic order 0, 1, ..., 7, 0, starting at RST0 in each scan) or fill 0xFF before
#   the marker that ends the scan; between scans only table / misc segments (DHT, DQT, DAC, DRI, COM,
#   APPn, DNL) or another SOS; EOI last (only NUL padding may follow it).
# - PNG: the signature; every chunk's length inside the file and its CRC-32 (zlib.crc32, over type and
#   data) right; IHDR first, at least one IDAT, IEND present (bytes after IEND are ignored, as decoders do).
# Measured on the probe (benchmarks/bench_image_check.py, a nuScenes CAM_FRONT JPEG 1600x900, 20 copies
# each): a PNG cut to a third, a JPEG cut in half, 1 KB of random bytes in a JPEG's middle, 3 XOR-flipped
# PNG bytes: 20/20 refused by this check and by the decode alike; 3 XOR-flipped JPEG bytes: 0/20 by both.
# Cost per image in one run: JPEG 0.56 ms vs 7.5 ms decoding (13x), PNG 0.79 ms vs 92 ms.
# What neither sees: a changed byte inside JPEG entropy-coded data that still reads as valid codes and
# markers decodes silently with any decoder (JPEG has no checksum; docs/cli.md, bad input); the PNG
# CRCs leave no such gap.

_JPEG_STANDALONE = {0x01, *range(0xD0, 0xD8)}  # TEM, RST0-7 (no length); SOI/EOI handled apart
_JPEG_SOF = {*range(0xC0, 0xC4), *range(0xC5, 0xC8), *range(0xC9, 0xCC), *range(0xCD, 0xD0)}
_JPEG_BETWEEN_SCANS = {0xC4, 0xCC, 0xDB, 0xDD, 0xDC, 0xFE, *range(0xE0, 0xF0)}  # DHT DAC DQT DRI DNL COM APPn
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def jpeg_structure_problem(data: bytes) -> str | None:
    """What is wrong with a JPEG's structure (see above), or None; ``data`` starts with SOI."""
    buf = np.frombuffer(data, dtype=np.uint8)
    n = len(buf)
    if n < 4 or data[:2] != _JPEG_SOI:
        return "no start-of-image marker"
    pos, seen_sof, scans = 2, False, 0
    while True:
        if pos >= n:
            return f"ends at byte {n} inside its headers (no end-of-image marker)"
        if buf[pos] != 0xFF:
            return f"no marker at byte {pos} where one must start"
        while pos < n and buf[pos] == 0xFF:  # fill bytes before a marker
            pos += 1
        if pos >= n:
            return "ends inside a marker (no end-of-image marker)"
        marker = int(buf[pos])
        pos += 1
        if marker == 0xD9:  # EOI
            tail = buf[pos:]
            if tail.size and tail.any():
                return f"{tail.size} byte(s) of data after the end-of-image marker at byte {pos - 2}"
            return None if scans else "no scan before the end-of-image marker"
        if marker in _JPEG_STANDALONE or marker in (0x00, 0xD8):
            return f"marker 0xFF{marker:02X} at byte {pos - 2} is not allowed outside the scan data"
        if pos + 2 > n:
            return f"segment 0xFF{marker:02X} at byte {pos - 2} is cut (no length)"
        seg_len = int(buf[pos]) << 8 | int(buf[pos + 1])
        if seg_len < 2 or pos + seg_len > n:
            return f"segment 0xFF{marker:02X} at byte {pos - 2} has length {seg_len}, past the end of the file ({n} B)"
        if marker in _JPEG_SOF:
            seen_sof = True
        elif marker == 0xDA:  # SOS: its header, then the entropy-coded data up to the next marker
            if not seen_sof:
                return f"scan at byte {pos - 2} before any frame header (SOFn)"
            scans += 1
            start = pos + seg_len
            scan = buf[start:]
            ff = np.flatnonzero(scan[:-1] == 0xFF)
            nxt = scan[ff + 1]
            is_rst = (nxt >= 0xD0) & (nxt <= 0xD7)
            ends = ff[(nxt != 0x00) & ~is_rst & (nxt != 0xFF)]
            if ends.size == 0:
                return f"scan {scans} at byte {pos - 2} runs to the end of the file (the file is cut: no end-of-image marker)"
            end = int(ends[0])  # the 0xFF of the marker after the scan (after any fill bytes)
            rst = nxt[is_rst & (ff < end)].astype(np.int64) - 0xD0
            if rst.size and np.any(rst != np.arange(rst.size) % 8):
                k = int(np.flatnonzero(rst != np.arange(rst.size) % 8)[0])
                return f"restart markers of scan {scans} out of order (RST{int(rst[k])} where RST{k % 8} belongs)"
            # the marker ending the scan: EOI, another scan or a table (progressive JPEGs), else garbage
            after = int(scan[end + 1])
            if after != 0xD9 and after != 0xDA and after not in _JPEG_BETWEEN_SCANS:
                return f"impossible marker 0xFF{after:02X} at byte {start + end} inside the image data"
            pos = start + end
            continue
        pos += seg_len


def png_structure_problem(data: bytes) -> str | None:
    """What is wrong with a PNG's chunks (see above), or None; ``data`` starts with the PNG signature."""
    if data[:8] != _PNG_SIGNATURE:
        return "no PNG signature"
    pos, n, first, idat = 8, len(data), True, False
    view = memoryview(data)
    while True:
        if pos + 12 > n:
            return f"cut at byte {n}: no IEND chunk"
        length = int.from_bytes(data[pos : pos + 4], "big")
        ctype = bytes(data[pos + 4 : pos + 8])
        end = pos + 12 + length
        if length > 0x7FFFFFFF or end > n:
            return f"chunk {ctype!r} at byte {pos} has length {length}, past the end of the file ({n} B): the file is cut"
        crc = int.from_bytes(data[end - 4 : end], "big")
        if zlib.crc32(view[pos + 4 : end - 4]) != crc:
            return f"chunk {ctype!r} at byte {pos} fails its CRC (the bytes changed)"
        if first and ctype != b"IHDR":
            return f"first chunk is {ctype!r}, not IHDR"
        first = False
        idat = idat or ctype == b"IDAT"
        if ctype == b"IEND":
            return None if idat else "no IDAT chunk before IEND"
        pos = end


def structure_problem(data: bytes) -> str | None:
    """The cheap check of an encoded image: JPEG and PNG structure; None for other formats (decode those)."""
    if data[:2] == _JPEG_SOI:
        return jpeg_structure_problem(data)
    if data[:8] == _PNG_SIGNATURE:
        return png_structure_problem(data)
    return None


def damage(data: bytes) -> str | None:
    """``"<format> data is damaged (<what>)"`` for a JPEG or PNG whose structure is broken, else None."""
    problem = structure_problem(data)
    if problem is None:
        return None
    return f"{'JPEG' if data[:2] == _JPEG_SOI else 'PNG'} data is damaged ({problem})"


def decode_checked(data: bytes) -> Optional[np.ndarray]:
    """``decode_image_bytes`` after the structure check: ValueError naming the damage (``damage``)."""
    problem = damage(data)
    if problem:
        raise ValueError(problem)
    return decode_image_bytes(data)


def decode_image_bytes(data: bytes) -> Optional[np.ndarray]:
    """BGR uint8 pixels of an encoded image, or None; a JPEG without its end marker is truncated (ValueError)."""
    import cv2

    if data[:2] == _JPEG_SOI and _JPEG_EOI not in data[-64:]:
        raise ValueError("JPEG is truncated (no end-of-image marker)")
    return cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)


def decode_bgr(view: CameraView, frame_token: str) -> np.ndarray:
    """The camera image as a BGR uint8 array; FrameError naming the frame and file when it is bad.

    One read and one OpenCV decode (which releases the GIL, so decode threads overlap the
    model); the file must be a regular one of plausible size, a JPEG's or PNG's structure whole
    (``structure_problem``, as ``check_image``), and the decoded size the calibrated one.
    """
    path = view.image_path
    # the guards of check_image, which a frame whose pixels are decoded does not run: a FIFO would block the
    # read, and libjpeg decodes a block of garbage in a JPEG with a warning only
    regular_file(path, frame_token, "image", f"{view.name} image", MAX_IMAGE_BYTES)
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise FrameError(frame_token, f"{view.name} image is missing", path, "image") from None
    except OSError as exc:
        raise FrameError(frame_token, f"{view.name} image cannot be read: {exc}", path, "image") from None
    try:
        img = decode_checked(data)
    except ValueError as exc:
        raise FrameError(frame_token, f"{view.name} image cannot be decoded: {exc}", path, "image") from None
    if img is None:
        raise FrameError(frame_token, f"{view.name} image cannot be decoded: not an image OpenCV can read", path, "image")
    cam = view.camera
    h, w = img.shape[:2]
    if (w, h) != (cam.width_px, cam.height_px):
        raise FrameError(
            frame_token, f"{view.name} image is {w}x{h} but the calibration says {cam.width_px}x{cam.height_px}", path, "image"
        )
    return img


def bgr_to_rgb(bgr: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


class FrameImages:
    """The decoded camera images of one frame, each read and decoded once and shared by the models.

    ``bgr(view)`` decodes on first use (``decode_bgr``: size and truncation checked) and returns
    the same array afterwards; ``rgb(view)`` converts that array (no second read). ``decodes``
    counts the images decoded. Arrays are shared: callers must not write into them.
    """

    def __init__(self, frame_token: str) -> None:
        self.frame_token = frame_token
        self._bgr: dict[str, np.ndarray] = {}
        self.decodes = 0

    def __contains__(self, camera: str) -> bool:
        return camera in self._bgr

    def bgr(self, view: CameraView) -> np.ndarray:
        img = self._bgr.get(view.name)
        if img is None:
            img = decode_bgr(view, self.frame_token)
            img.setflags(write=False)
            self._bgr[view.name] = img
            self.decodes += 1
        return img

    def rgb(self, view: CameraView) -> np.ndarray:
        return bgr_to_rgb(self.bgr(view))
