"""Image checks shared by the stages (a frame's image must exist, be readable and match its camera)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from te_label.foundation.errors import FrameError
from te_label.foundation.records import CameraView
from te_label.io.datasets.values import MAX_IMAGE_BYTES, regular_file

_JPEG_EOI = b"\xff\xd9"
# bytes that may follow 0xFF inside a JPEG's scans: stuffing (00), fill (FF), restart markers (D0-D7), end of
# image (D9), and between the scans of a progressive JPEG: DHT (C4), SOS (DA), DRI (DD), APPn/COM are never there
_JPEG_SCAN_OK = np.zeros(256, dtype=bool)
_JPEG_SCAN_OK[[0x00, 0xFF, 0xC4, 0xD9, 0xDA, 0xDB, 0xDD, *range(0xD0, 0xD8)]] = True


def jpeg_scan_problem(data: bytes) -> str | None:
    """A marker that cannot occur inside a JPEG's entropy-coded data (garbled bytes), or None.

    PIL (libjpeg) decodes such a file without an error, only a warning; the check is ours for that
    reason. It cannot see every garbled byte (entropy-coded data carries no checksum), only those that
    make an impossible marker, which is what a block of overwritten bytes nearly always does.
    """
    buf = np.frombuffer(data, dtype=np.uint8)
    sos = data.find(b"\xff\xda")
    if sos < 0:
        return "no start-of-scan marker"
    seg_len = int(buf[sos + 2]) << 8 | int(buf[sos + 3]) if sos + 3 < len(buf) else 0
    start = sos + 2 + seg_len
    scan = buf[start:]
    ff = np.flatnonzero(scan[:-1] == 0xFF)
    bad = ff[~_JPEG_SCAN_OK[scan[ff + 1]]]
    if len(bad):
        return f"impossible marker 0xFF{scan[bad[0] + 1]:02X} at byte {start + int(bad[0])} of the image data"
    return None


def check_image(view: CameraView, frame_token: str, decode: bool = False) -> None:
    """Raise FrameError unless the image exists, is readable, and has the calibrated size.

    By default the header is parsed and a JPEG must end with its end-of-image marker (which
    catches truncated files) — cheap, since stages that need pixels decode the image anyway.
    ``decode=True`` decodes the whole image (JPEGs in draft mode, 1/8 scale).
    """
    path = view.image_path
    regular_file(path, frame_token, "image", f"{view.name} image", MAX_IMAGE_BYTES)  # a FIFO would block open()
    try:
        with Image.open(path) as im:
            size, fmt = im.size, im.format
            if decode:
                im.draft("RGB", (max(1, size[0] // 8), max(1, size[1] // 8)))
                im.load()
        if fmt == "JPEG" and not decode:
            with open(path, "rb") as fh:
                fh.seek(max(0, os.path.getsize(path) - 64))
                tail = fh.read()
            if _JPEG_EOI not in tail:
                raise OSError("JPEG is truncated (no end-of-image marker)")
        elif fmt == "JPEG":
            data = Path(path).read_bytes()
            if _JPEG_EOI not in data[-64:]:
                raise OSError("JPEG is truncated (no end-of-image marker)")
            problem = jpeg_scan_problem(data)
            if problem:
                raise OSError(f"JPEG data is garbled ({problem})")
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
