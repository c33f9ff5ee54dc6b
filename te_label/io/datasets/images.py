"""Image checks shared by the stages (a frame's image must exist, be readable and match its camera)."""

from __future__ import annotations

import os

from PIL import Image, UnidentifiedImageError

from te_label.foundation.errors import FrameError
from te_label.foundation.records import CameraView

_JPEG_EOI = b"\xff\xd9"


def check_image(view: CameraView, frame_token: str, decode: bool = False) -> None:
    """Raise FrameError unless the image exists, is readable, and has the calibrated size.

    By default the header is parsed and a JPEG must end with its end-of-image marker (which
    catches truncated files) — cheap, since stages that need pixels decode the image anyway.
    ``decode=True`` decodes the whole image (JPEGs in draft mode, 1/8 scale).
    """
    path = view.image_path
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
