"""Copy-paste of traffic elements onto background windows (``train-detector --copy-paste N``).

With ``--crop``, every background window (one without a labelled TE) gets up to ``N`` elements
pasted from a pool of element patches cut from the training images seen so far (the box with a
context margin of 25 % of its side), each rescaled so that its box's longer side lands at a
random size in ``size_px`` (10-40 px by default: the distant elements a detector misses) and
placed where it overlaps no label already in the window. Its label is the pasted box. The
elements then appear on backgrounds and at sizes their own scenes never showed them at, which is
what transfer to other scenes needs; colours and left/right are never changed (no HSV, no flip:
they are the classes).
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

Box = tuple[int, float, float, float, float]  # class id, x1, y1, x2, y2 (pixels)

POOL_SIZE = 400
CONTEXT = 0.25


@dataclass
class ElementPool:
    rng: random.Random
    size_px: tuple[float, float] = (10.0, 40.0)
    patches: list = None  # type: ignore[assignment]  # (PIL image, box inside the patch)

    def __post_init__(self) -> None:
        self.patches = []

    def add_from(self, image, boxes) -> None:
        """Cut the element patches of one image (a PIL RGB image, boxes in its pixels)."""
        for cls, x1, y1, x2, y2 in boxes:
            w, h = x2 - x1, y2 - y1
            if w < 4 or h < 4:
                continue
            m = CONTEXT * max(w, h)
            a, b = max(0, int(x1 - m)), max(0, int(y1 - m))
            c, d = min(image.width, int(math.ceil(x2 + m))), min(image.height, int(math.ceil(y2 + m)))
            patch = image.crop((a, b, c, d))
            entry = (patch, (int(cls), x1 - a, y1 - b, x2 - a, y2 - b))
            if len(self.patches) < POOL_SIZE:
                self.patches.append(entry)
            else:
                self.patches[self.rng.randrange(POOL_SIZE)] = entry

    def paste(self, tile, labels: list, n: int) -> list[Box]:
        """Paste up to ``n`` pooled elements into ``tile`` (in place); the new labels."""
        from PIL import Image

        out: list[Box] = []
        if not self.patches or n <= 0:
            return out
        taken = [tuple(b[1:]) for b in labels]
        for _ in range(n):
            patch, (cls, bx1, by1, bx2, by2) = self.patches[self.rng.randrange(len(self.patches))]
            side = max(bx2 - bx1, by2 - by1)
            lo, hi = self.size_px
            target = math.exp(self.rng.uniform(math.log(lo), math.log(hi)))
            s = target / side
            pw, ph = max(1, round(patch.width * s)), max(1, round(patch.height * s))
            if pw >= tile.width or ph >= tile.height:
                continue
            scaled = patch.resize((pw, ph), Image.BILINEAR)
            for _try in range(10):
                x, y = self.rng.randint(0, tile.width - pw), self.rng.randint(0, tile.height - ph)
                box = (
                    x + bx1 * pw / patch.width,
                    y + by1 * ph / patch.height,
                    x + bx2 * pw / patch.width,
                    y + by2 * ph / patch.height,
                )
                if all(box[2] < t[0] - 2 or t[2] < box[0] - 2 or box[3] < t[1] - 2 or t[3] < box[1] - 2 for t in taken):
                    tile.paste(scaled, (x, y))
                    taken.append(box)
                    out.append((cls, *box))
                    break
        return out
