"""Image checks shared by the stages (a frame's image must exist, decode and match its camera)."""

from __future__ import annotations

from PIL import Image, UnidentifiedImageError

from te_label.errors import FrameError
from te_label.records import CameraView


def check_image(view: CameraView, frame_token: str) -> None:
    """Raise FrameError unless the image exists, decodes, and has the calibrated size.

    JPEGs are decoded in draft mode (1/8 scale), which reads every block and so detects
    truncation, at a fraction of the cost of a full decode.
    """
    path = view.image_path
    try:
        with Image.open(path) as im:
            size = im.size
            im.draft("RGB", (max(1, size[0] // 8), max(1, size[1] // 8)))
            im.load()
    except FileNotFoundError:
        raise FrameError(frame_token, f"{view.name} image is missing", path, "image") from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise FrameError(frame_token, f"{view.name} image cannot be decoded: {exc}", path, "image") from None
    cam = view.camera
    if size != (cam.width_px, cam.height_px):
        raise FrameError(
            frame_token,
            f"{view.name} image is {size[0]}x{size[1]} but the calibration says {cam.width_px}x{cam.height_px}",
            path,
            "image",
        )
