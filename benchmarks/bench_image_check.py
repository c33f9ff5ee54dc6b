"""The image check of the lift path: the cheap structural check against a full decode (issue 19).

``.venv/bin/python benchmarks/bench_image_check.py [--image PATH.jpg] [--reps 200] [--json PATH]``

The probe: from one intact JPEG (default: a nuScenes-size 1600x900 image made here; ``--image``
takes a real one, e.g. a nuScenes CAM_FRONT frame) and the same pixels as a PNG, 20 damaged copies
of each kind: the PNG cut to about a third, the JPEG cut to about half, 1 KB of random bytes written
over the middle of the JPEG, and 3 bytes XOR-flipped at random places (JPEG and PNG). For each kind
it counts how many copies each check refuses:

- ``decode``: the check before this change (``check_image(decode=True)`` then: PIL decodes the whole
  image, JPEGs at 1/8 scale, plus the end-of-image marker and the impossible-marker scan);
- ``structure``: the default check now (``check_image``: PIL reads the header, ``structure_problem``
  walks the JPEG markers / PNG chunk CRCs, nothing is decoded).

and times both on the intact images (the same process, interleaved, ``--reps`` each): the ratio is
the figure to compare, the machine is shared.
"""

from __future__ import annotations

import argparse
import io
import json
import time
from pathlib import Path

import numpy as np
from PIL import Image

from te_label.foundation.errors import FrameError
from te_label.foundation.geometry import SE3, PinholeCamera
from te_label.foundation.records import CameraView
from te_label.io.datasets.images import check_image

COPIES = 20
JPEG_EOI = b"\xff\xd9"
# the old check's "bytes that may follow 0xFF after the first scan's header" (stuffing, fill, RST0-7, EOI, and
# the DHT / SOS / DQT / DRI of progressive JPEGs), kept here to time and count the check this change replaced
_SCAN_OK = np.zeros(256, dtype=bool)
_SCAN_OK[[0x00, 0xFF, 0xC4, 0xD9, 0xDA, 0xDB, 0xDD, *range(0xD0, 0xD8)]] = True


def jpeg_scan_problem(data: bytes) -> str | None:
    """The old check: a marker after the first scan's header that cannot be there, or None."""
    buf = np.frombuffer(data, dtype=np.uint8)
    sos = data.find(b"\xff\xda")
    if sos < 0:
        return "no start-of-scan marker"
    start = sos + 2 + (int(buf[sos + 2]) << 8 | int(buf[sos + 3]) if sos + 3 < len(buf) else 0)
    scan = buf[start:]
    ff = np.flatnonzero(scan[:-1] == 0xFF)
    bad = ff[~_SCAN_OK[scan[ff + 1]]]
    return f"impossible marker at byte {start + int(bad[0])}" if len(bad) else None


def decode_check(view: CameraView, token: str) -> None:
    """The decode check as it was (a full decode; JPEG: end marker and impossible markers)."""
    data = Path(view.image_path).read_bytes()
    try:
        with Image.open(io.BytesIO(data)) as im:
            size, fmt = im.size, im.format
            im.draft("RGB", (max(1, size[0] // 8), max(1, size[1] // 8)))
            im.load()
        if fmt == "JPEG":
            if JPEG_EOI not in data[-64:]:
                raise OSError("JPEG is truncated")
            if jpeg_scan_problem(data):
                raise OSError("garbled")
    except Exception as exc:  # noqa: BLE001 - anything the decoder raises is a refusal
        raise FrameError(token, f"cannot be decoded: {exc}", view.image_path, "image") from None
    if size != (view.camera.width_px, view.camera.height_px):
        raise FrameError(token, "size", view.image_path, "image")


def structure_check(view: CameraView, token: str) -> None:
    check_image(view, token)


CHECKS = {"decode": decode_check, "structure": structure_check}


def synthetic_jpeg(width: int = 1600, height: int = 900, seed: int = 0) -> bytes:
    """A camera-like frame: smooth gradients, edges and sensor noise (compresses like a photo)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    img = np.stack([120 + 60 * np.sin(xx / 97 + k) * np.cos(yy / 61 - k) for k in range(3)], -1)
    for _ in range(40):
        x0, y0 = rng.integers(0, width - 100), rng.integers(0, height - 100)
        img[y0 : y0 + rng.integers(20, 100), x0 : x0 + rng.integers(20, 100)] = rng.uniform(0, 255, 3)
    img += rng.normal(0, 6, img.shape)
    buf = io.BytesIO()
    Image.fromarray(np.clip(img, 0, 255).astype(np.uint8)).save(buf, "JPEG", quality=90)
    return buf.getvalue()


def damaged(kind: str, jpeg: bytes, png: bytes, rng: np.random.Generator) -> tuple[str, bytes]:
    """(suffix, bytes) of one damaged copy of the probe's ``kind``."""
    if kind == "png_cut_to_a_third":
        return ".png", png[: int(len(png) * rng.uniform(0.30, 0.36))]
    if kind == "jpeg_cut_in_half":
        return ".jpg", jpeg[: int(len(jpeg) * rng.uniform(0.45, 0.55))]
    if kind == "jpeg_1kb_random_in_the_middle":
        at = int(len(jpeg) * rng.uniform(0.4, 0.6))
        out = bytearray(jpeg)
        out[at : at + 1024] = rng.integers(0, 256, 1024, dtype=np.uint8).tobytes()
        return ".jpg", bytes(out)
    src, suffix = (jpeg, ".jpg") if kind == "jpeg_3_bytes_xor_flipped" else (png, ".png")
    out = bytearray(src)
    for at in rng.choice(np.arange(2, len(src) - 2), 3, replace=False):
        out[int(at)] ^= int(rng.integers(1, 256))
    return suffix, bytes(out)


KINDS = (
    "png_cut_to_a_third",
    "jpeg_cut_in_half",
    "jpeg_1kb_random_in_the_middle",
    "jpeg_3_bytes_xor_flipped",
    "png_3_bytes_xor_flipped",
)


def view_of(path: Path, size: tuple[int, int]) -> CameraView:
    w, h = size
    K = np.array([[1000.0, 0, w / 2], [0, 1000.0, h / 2], [0, 0, 1]])
    return CameraView(PinholeCamera.from_K("CAM", K, w, h, SE3.identity()), path, path.name, 0, SE3.identity())


def refused(check, view: CameraView) -> bool:
    try:
        check(view, "probe")
    except FrameError:
        return True
    return False


def probe(folder: Path, jpeg: bytes, seed: int = 0) -> dict:
    """Per kind: copies refused by each check (of COPIES)."""
    size = Image.open(io.BytesIO(jpeg)).size
    png_buf = io.BytesIO()
    Image.open(io.BytesIO(jpeg)).save(png_buf, "PNG")
    png = png_buf.getvalue()
    folder.mkdir(parents=True, exist_ok=True)
    out: dict = {}
    for name, data in (("intact.jpg", jpeg), ("intact.png", png)):
        (folder / name).write_bytes(data)
        for c, check in CHECKS.items():
            if refused(check, view_of(folder / name, size)):
                raise SystemExit(f"the {c} check refuses the intact {name}")
    for k, kind in enumerate(KINDS):
        rng = np.random.default_rng([seed, k])
        counts = dict.fromkeys(CHECKS, 0)
        for i in range(COPIES):
            suffix, data = damaged(kind, jpeg, png, rng)
            path = folder / f"{kind}-{i}{suffix}"
            path.write_bytes(data)
            for c, check in CHECKS.items():
                counts[c] += refused(check, view_of(path, size))
        out[kind] = {"copies": COPIES, **{f"{c}_refused": n for c, n in counts.items()}}
    return out


def costs(folder: Path, size: tuple[int, int], reps: int) -> dict:
    """Per-image wall time of each check on the intact JPEG and PNG, interleaved in one process."""
    out = {}
    for name in ("intact.jpg", "intact.png"):
        view = view_of(folder / name, size)
        times = {c: [] for c in CHECKS}
        for _ in range(reps):
            for c, check in CHECKS.items():
                t0 = time.perf_counter()
                check(view, "probe")
                times[c].append(time.perf_counter() - t0)
        med = {c: float(np.median(v)) for c, v in times.items()}
        out[name] = {
            **{f"{c}_ms": round(1e3 * med[c], 3) for c in CHECKS},
            "decode_over_structure": round(med["decode"] / med["structure"], 1),
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--image", type=Path, default=None, help="an intact JPEG (default: a synthetic 1600x900 one)")
    ap.add_argument("--reps", type=int, default=200)
    ap.add_argument("--out", type=Path, default=Path("bench_out/image_probe"))
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    jpeg = args.image.read_bytes() if args.image else synthetic_jpeg()
    size = Image.open(io.BytesIO(jpeg)).size
    result = {
        "benchmark": "image_check",
        "image": str(args.image) if args.image else "synthetic 1600x900 JPEG (quality 90)",
        "size_px": list(size),
        "jpeg_bytes": len(jpeg),
        "probe": probe(args.out, jpeg),
        "cost_per_image": costs(args.out, size, args.reps),
    }
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
