"""Helpers of the detection tests: boxes-file rows, IoU, one-to-one recall against a sample's truth."""

import json


def boxes_rows(path):
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def iou(a, b):
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def recall(truth, preds, class_aware):
    """One-to-one greedy matching by score at IoU >= 0.5; preds are (frame, class, xyxy, score)."""
    hit = 0
    by_frame = {}
    for p in sorted(preds, key=lambda p: -p[3]):
        by_frame.setdefault(p[0], []).append(p)
    for frame, ps in by_frame.items():
        gts = [t for t in truth if t["frame_token"] == frame]
        used = set()
        for _, cls, box, _ in ps:
            best, j = 0.5, None
            for i, t in enumerate(gts):
                if i in used or (class_aware and t["class_id"] != cls):
                    continue
                v = iou(box, (t["x_min_px"], t["y_min_px"], t["x_max_px"], t["y_max_px"]))
                if v >= best:
                    best, j = v, i
            if j is not None:
                used.add(j)
                hit += 1
    return hit / len(truth)
