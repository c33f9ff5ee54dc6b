"""The image check (issue 19): a structural check of JPEG / PNG instead of a decode, shown on the probe.

The probe is ``benchmarks/bench_image_check.py``'s: 20 damaged copies of each case (a PNG cut to a
third, a JPEG cut in half, 1 KB of random bytes in the middle of a JPEG, 3 XOR-flipped bytes of a
JPEG and of a PNG), checked by the old decode check and by the structural one.
"""

from __future__ import annotations

import io
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from te_label.foundation.errors import FrameError
from te_label.io.datasets.images import check_image, jpeg_structure_problem, png_structure_problem, structure_problem

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_image_check as probe_lib  # noqa: E402


@pytest.fixture(scope="module")
def jpeg() -> bytes:
    return probe_lib.synthetic_jpeg(640, 360, seed=1)


def test_the_probe_is_caught_by_the_structure_check_as_by_the_decode(tmp_path, jpeg):
    result = probe_lib.probe(tmp_path, jpeg)  # raises if either check refuses an intact image
    for kind in ("png_cut_to_a_third", "jpeg_cut_in_half", "jpeg_1kb_random_in_the_middle", "png_3_bytes_xor_flipped"):
        assert result[kind]["structure_refused"] == result[kind]["copies"] == 20, (kind, result[kind])
    for kind, r in result.items():  # nowhere weaker than the decode it replaces
        assert r["structure_refused"] >= r["decode_refused"], (kind, r)


def test_the_structure_check_is_much_cheaper_than_a_decode(tmp_path):
    jpeg = probe_lib.synthetic_jpeg(1600, 900)
    path = tmp_path / "cam.jpg"
    path.write_bytes(jpeg)
    view = probe_lib.view_of(path, (1600, 900))
    cpu = {"decode": [], "structure": []}
    for _ in range(15):
        for name, check in probe_lib.CHECKS.items():
            t0 = time.process_time()
            check(view, "f0")
            cpu[name].append(time.process_time() - t0)
    ratio = np.median(cpu["decode"]) / np.median(cpu["structure"])
    assert ratio > 3.0, f"decode / structure CPU = {ratio:.1f} (measured ~13 on the dev machine)"


def _jpeg(**save) -> bytes:
    buf = io.BytesIO()
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 255, (64, 96, 3), dtype=np.uint8)).save(buf, "JPEG", **save)
    return buf.getvalue()


def test_valid_variants_pass():
    import cv2

    assert jpeg_structure_problem(_jpeg(quality=90)) is None
    assert jpeg_structure_problem(_jpeg(progressive=True)) is None  # several scans, tables between them
    img = np.random.default_rng(1).integers(0, 255, (64, 96, 3), dtype=np.uint8)
    ok, rst = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_RST_INTERVAL, 1])
    assert ok and b"\xff\xd0" in rst.tobytes() and jpeg_structure_problem(rst.tobytes()) is None  # restart markers
    assert jpeg_structure_problem(_jpeg() + b"\x00" * 16) is None  # NUL padding after EOI
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, "PNG")
    assert png_structure_problem(buf.getvalue()) is None
    assert png_structure_problem(buf.getvalue() + b"trailing") is None  # after IEND: ignored, as decoders do
    assert structure_problem(b"GIF89a...") is None  # not ours: the check decodes it


def test_damaged_jpeg_structures_are_named():
    import cv2

    good = _jpeg()
    assert "after the end-of-image" in jpeg_structure_problem(good + b"junk")
    assert "no end-of-image" in jpeg_structure_problem(good[:-2])
    sos = good.find(b"\xff\xda")
    assert "past the end of the file" in jpeg_structure_problem(good[: sos - 30])  # cut inside a header
    bad = bytearray(good)
    bad[sos + 40] = 0xFF
    bad[sos + 41] = 0x12  # a marker that cannot be inside scan data
    assert "impossible marker 0xFF12" in jpeg_structure_problem(bytes(bad))
    img = np.random.default_rng(1).integers(0, 255, (64, 96, 3), dtype=np.uint8)
    rst = bytearray(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_RST_INTERVAL, 1])[1].tobytes())
    at = rst.find(b"\xff\xd1")
    rst[at + 1] = 0xD3  # RST1 -> RST3
    assert "restart markers of scan 1 out of order" in jpeg_structure_problem(bytes(rst))


def test_a_changed_png_byte_fails_its_chunk_crc():
    buf = io.BytesIO()
    Image.fromarray(np.zeros((8, 8, 3), dtype=np.uint8)).save(buf, "PNG")
    data = bytearray(buf.getvalue())
    data[40] ^= 0x01
    assert "fails its CRC" in png_structure_problem(bytes(data))


def test_check_image_default_and_strict(tmp_path, jpeg):
    path = tmp_path / "cam.jpg"
    size = Image.open(io.BytesIO(jpeg)).size
    view = probe_lib.view_of(path, size)
    path.write_bytes(jpeg)
    check_image(view, "f0")
    check_image(view, "f0", decode=True)
    path.write_bytes(jpeg[: len(jpeg) // 2])
    for decode in (False, True):
        with pytest.raises(FrameError, match=f"frame f0: CAM image cannot be decoded.*{path.name}"):
            check_image(view, "f0", decode=decode)


def test_a_progressive_jpeg_with_segments_between_its_scans_passes_both_checks(tmp_path):
    """T.81 (B.2.4) allows tables and misc segments (COM, APPn) between scans: both checks accept them, and so
    does the decoder. The strict check once also ran a scan for impossible markers that refused them."""
    good = _jpeg(progressive=True)
    sos = [i for i in range(len(good) - 1) if good[i : i + 2] == b"\xff\xda"]
    assert len(sos) >= 3  # several scans
    com = b"\xff\xfe\x00\x07hello"
    app = b"\xff\xe5\x00\x06ab\x00\x01"
    data = good[: sos[1]] + com + good[sos[1] : sos[2]] + app + good[sos[2] :]
    assert jpeg_structure_problem(data) is None
    assert Image.open(io.BytesIO(data)).convert("RGB").size == (96, 64)  # libjpeg decodes it
    path = tmp_path / "cam.jpg"
    path.write_bytes(data)
    view = probe_lib.view_of(path, (96, 64))
    check_image(view, "f0")
    check_image(view, "f0", decode=True)
    garbled = bytearray(data)
    at = [i for i in range(len(data) - 1) if data[i : i + 2] == b"\xff\xda"]
    mid = (at[1] + at[2]) // 2  # inside the second scan's data
    garbled[mid], garbled[mid + 1] = 0xFF, 0x12  # a marker that cannot be there
    path.write_bytes(bytes(garbled))
    with pytest.raises(FrameError, match="impossible marker 0xFF12"):
        check_image(view, "f0")
    with pytest.raises(FrameError, match="cannot be decoded"):  # here the decoder fails first
        check_image(view, "f0", decode=True)


def test_decoding_for_a_model_runs_the_same_guards(tmp_path, jpeg):
    """decode_bgr (detector, depth network) refuses what check_image refuses, though libjpeg decodes it."""
    pytest.importorskip("cv2", reason="decoding for a model uses OpenCV (te-label[models])")
    import os

    from te_label.io.datasets.images import decode_bgr, decode_image_bytes

    path = tmp_path / "cam.jpg"
    view = probe_lib.view_of(path, Image.open(io.BytesIO(jpeg)).size)
    path.write_bytes(jpeg)
    assert decode_bgr(view, "f0").shape[:2] == (360, 640)
    rng = np.random.default_rng(0)
    garbled = bytearray(jpeg)
    mid = len(garbled) // 2
    garbled[mid : mid + 1024] = rng.integers(0, 256, 1024, dtype=np.uint8).tobytes()
    assert decode_image_bytes(bytes(garbled)) is not None  # OpenCV alone decodes it
    path.write_bytes(bytes(garbled))
    with pytest.raises(FrameError, match=f"frame f0: CAM image cannot be decoded: JPEG data is damaged.*{path.name}"):
        decode_bgr(view, "f0")
    # training's pseudo-labelling reads images with decode_image_file: the same check
    from te_label.stages.detect.yolo import decode_image_file

    with pytest.raises(ValueError, match=f"{path.name}: JPEG data is damaged"):
        decode_image_file(path)
    fifo = tmp_path / "fifo.jpg"
    os.mkfifo(fifo)  # reading it would block forever
    with pytest.raises(FrameError, match="not a regular file"):
        decode_bgr(probe_lib.view_of(fifo, (640, 360)), "f0")


def test_strict_images_reaches_the_labeller_and_only_then_changes_the_hash(sample20, tmp_path):
    from conftest import run_cli, sample_config

    from te_label.pipeline.labeller import Worker

    plain = sample_config(sample20, tmp_path / "a", frames_per_shard=5)
    strict = sample_config(sample20, tmp_path / "b", frames_per_shard=5, strict_images=True)
    assert plain.config_hash() == sample_config(sample20, tmp_path / "c", frames_per_shard=5, strict_images=False).config_hash()
    assert plain.config_hash() != strict.config_hash()  # it decides which frames are error rows
    assert Worker(strict).labeller.strict_images and not Worker(plain).labeller.strict_images
    assert "--strict-images" in run_cli("run", "--help").stdout
