"""Reading one OpenLane-V2 per-frame info JSON (``{split}/{segment}/info/{timestamp}.json``).

Used by the OpenLane-V2 adapter, the OpenLane-V2 box source and the topology sources.
"""

from __future__ import annotations

import json
from pathlib import Path

from te_label.foundation.errors import FrameError


def read_info(path: Path, frame_token: str, stage: str = "topo") -> dict:
    """An OpenLane-V2 per-frame info JSON object; FrameError (of ``stage``) when unreadable or not an object."""
    try:
        with Path(path).open("rb") as fh:
            info = json.load(fh)
    except (OSError, ValueError) as exc:
        raise FrameError(frame_token, f"OpenLane-V2 info file cannot be read: {exc}", path, stage) from None
    if not isinstance(info, dict):
        raise FrameError(frame_token, "OpenLane-V2 info file is not a JSON object", path, stage)
    return info
