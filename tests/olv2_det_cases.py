"""Randomised OpenLane-V2 traffic-element cases for the DET_t parity test (standard library only).

A case is a list of frames, each ``{"gt": [(x1, y1, x2, y2, attribute)], "pred": [(x1, y1, x2, y2,
attribute, score)]}``. The cases stress what makes DET_t differ between implementations: equal
scores within and across frames, recalls of exactly k/10 (10 or 20 ground truths of an
attribute), IoU of exactly 0.25 (distance 0.75, not a match), duplicates, boxes partly outside a
1550 x 2048 image, zero-area and corner-swapped ground truth (used as given), frames with only
predictions or nothing. Coordinates are multiples of 1/4 px and scores multiples of 1/20, so
float32 holds the corners exactly (scores are rounded to float32 by both sides).

``random.Random`` is used (not numpy's generators) so that the same seed gives the same cases
under any numpy: the official numbers in ``data/olv2_det_t_official.json`` were computed from
these cases by the devkit's own functions under numpy 1.23.5 (see that file's ``how``).
"""

from __future__ import annotations

import random

SEED = 13
N_CASES = 400
SCORES_TIED = (0.1, 0.25, 0.5, 0.5, 0.75, 0.9, 1.0)


def _q(v: float) -> float:
    return round(v * 4) / 4


def _box(rng: random.Random) -> tuple[float, float, float, float]:
    x, y = _q(rng.uniform(-30, 1540)), _q(rng.uniform(-30, 2040))
    w, h = _q(rng.uniform(4, 120)), _q(rng.uniform(4, 120))
    return (x, y, x + w, y + h)


def _score(rng: random.Random, tied: bool) -> float:
    return rng.choice(SCORES_TIED) if tied else rng.randrange(1, 21) / 20


def make_case(rng: random.Random) -> list[dict]:
    n_frames = rng.randint(1, 8)
    attrs = rng.sample(range(13), rng.randint(1, 4))
    tied = rng.random() < 0.6
    frames = [{"gt": [], "pred": []} for _ in range(n_frames)]
    # ground truth: per attribute 10 or 20 boxes (recalls k/10) or a few
    for a in attrs:
        n_gt = rng.choice([0, 1, 3, 5, 10, 10, 20])
        for _ in range(n_gt):
            f = frames[rng.randrange(n_frames)]
            kind = rng.random()
            if kind < 0.04:  # zero area
                x, y = _q(rng.uniform(0, 1500)), _q(rng.uniform(0, 2000))
                f["gt"].append((x, y, x, y + 8.0, a))
            elif kind < 0.07:  # corners swapped
                x1, y1, x2, y2 = _box(rng)
                f["gt"].append((x2, y1, x1, y2, a))
            else:
                f["gt"].append((*_box(rng), a))
    # predictions: hits, loose hits, IoU exactly 0.25, duplicates, wrong attribute, false positives
    for f in frames:
        for x1, y1, x2, y2, a in list(f["gt"]):
            r = rng.random()
            s = _score(rng, tied)
            if r < 0.45:
                f["pred"].append((x1, y1, x2, y2, a, s))
            elif r < 0.6:
                d = _q(rng.uniform(-6, 6))
                f["pred"].append((x1 + d, y1 - d, x2 + d, y2, a, s))
            elif r < 0.68:  # a quarter of the box's height: IoU 0.25 exactly, distance 0.75
                f["pred"].append((x1, y1, x2, y1 + (y2 - y1) / 4, a, s))
            elif r < 0.74:
                f["pred"].append((x1, y1, x2, y2, a, s))
                f["pred"].append((x1 + 0.25, y1, x2, y2, a, _score(rng, tied)))
            elif r < 0.78:
                f["pred"].append((x1, y1, x2, y2, rng.choice(attrs), s))
            elif r < 0.8 and x1 == x2:  # zero-area prediction on a zero-area truth: 0 / 0
                f["pred"].append((x1, y1, x2, y2, a, s))
        for _ in range(rng.choice([0, 0, 1, 2, 4])):
            f["pred"].append((*_box(rng), rng.choice(attrs), _score(rng, tied)))
        rng.shuffle(f["pred"])
    return frames


def cases(seed: int = SEED, n: int = N_CASES) -> list[list[dict]]:
    rng = random.Random(seed)
    return [make_case(rng) for _ in range(n)]


def argsort_cases(seed: int = 20240613, n: int = 120) -> list[tuple[str, list[float]]]:
    """Tie-heavy score arrays (dtype name, values) of 1 to 6000 elements, for the tie-order check."""
    rng = random.Random(seed)
    out = []
    for _ in range(n):
        size = rng.choice([1, 2, 3, 16, 17, 18, 33, 100, 500, 2000, 6000])
        k = rng.choice([1, 2, 3, 7, 20, 1000])
        out.append((rng.choice(["float32", "float64"]), [rng.randrange(k) / 20 for _ in range(size)]))
    return out
