"""Camera images for the stages: checks (exist, readable, the calibrated size) and one decode per frame.

``FrameImages`` holds the decoded images of one frame: each camera image is read and decoded
once, on first use, and the array is shared by every model that needs its pixels (the detector
takes BGR, a dense depth network RGB), so a frame labelled with a detector and a depth network
reads each of its images once.
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Optional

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
        with open(path, "rb") as fh:  # one open for the header, the pixels and the JPEG checks
            data = fh.read() if decode else None
            with Image.open(io.BytesIO(data) if data is not None else fh) as im:
                size, fmt = im.size, im.format
                if decode:
                    im.draft("RGB", (max(1, size[0] // 8), max(1, size[1] // 8)))
                    im.load()
            if fmt == "JPEG" and data is None:
                fh.seek(max(0, os.fstat(fh.fileno()).st_size - 64))
                if _JPEG_EOI not in fh.read():
                    raise OSError("JPEG is truncated (no end-of-image marker)")
        if fmt == "JPEG" and data is not None:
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


_JPEG_SOI = b"\xff\xd8"


def decode_image_bytes(data: bytes) -> Optional[np.ndarray]:
    """BGR uint8 pixels of an encoded image, or None; a JPEG without its end marker is truncated (ValueError)."""
    import cv2

    if data[:2] == _JPEG_SOI and _JPEG_EOI not in data[-64:]:
        raise ValueError("JPEG is truncated (no end-of-image marker)")
    return cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)


def decode_bgr(view: CameraView, frame_token: str) -> np.ndarray:
    """The camera image as a BGR uint8 array; FrameError naming the frame and file when it is bad.

    One read and one OpenCV decode (which releases the GIL, so decode threads overlap the
    model); a JPEG must end with its end-of-image marker, which catches truncated files, and
    the decoded size must be the calibrated one.
    """
    path = view.image_path
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise FrameError(frame_token, f"{view.name} image is missing", path, "image") from None
    except OSError as exc:
        raise FrameError(frame_token, f"{view.name} image cannot be read: {exc}", path, "image") from None
    try:
        img = decode_image_bytes(data)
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
