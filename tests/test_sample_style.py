"""Render styles of the sample: default unchanged, random varied, holdout outside the random draws."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL import Image

from te_label.sample import generate_sample
from te_label.sample import style as st
from te_label.sample.glyphs import SIGN_FACES


def _images(root):
    return sorted((root / "nuscenes" / "samples" / "CAM_FRONT").glob("*.jpg"))


@pytest.fixture(scope="module")
def samples(tmp_path_factory):
    out = {}
    for name in st.STYLES:
        d = tmp_path_factory.mktemp(name)
        generate_sample(d, frames=3, seed=4, frames_per_scene=3, style=name)
        out[name] = d
    return out


def test_default_style_is_the_unstyled_sample(samples, tmp_path):
    generate_sample(tmp_path, frames=3, seed=4, frames_per_scene=3)
    for a, b in zip(_images(tmp_path), _images(samples["default"]), strict=True):
        assert a.read_bytes() == b.read_bytes()
    assert pq.read_table(tmp_path / "truth.parquet").equals(pq.read_table(samples["default"] / "truth.parquet"))


def test_holdout_keeps_the_layout_and_changes_the_look(samples):
    d, h = samples["default"], samples["holdout"]
    # holdout draws element sizes (its own stream), so the worlds differ; both are annotated
    assert pq.read_table(h / "truth.parquet").num_rows > 0
    a = np.asarray(Image.open(_images(d)[0]), dtype=np.float32)
    b = np.asarray(Image.open(_images(h)[0]), dtype=np.float32)
    assert a.shape == b.shape and np.abs(a - b).mean() > 10


def test_random_style_varies_between_scenes():
    rng = np.random.default_rng(0)
    looks = [st.scene_style("random", rng, [1, 2, 3, 5, 7]) for _ in range(20)]
    assert len({s.sky_top_rgb for s in looks}) == 20
    assert len({s.light(0).housing_rgb for s in looks}) == 20
    cams = [st.camera_look("random", rng) for _ in range(50)]
    q = [c.jpeg_quality for c in cams]
    assert min(q) >= 20 and max(q) <= 95 and max(q) - min(q) > 40


def test_holdout_settings_are_never_drawn_by_random():
    rng = np.random.default_rng(1)
    hold = st.scene_style("holdout", np.random.default_rng(2), [1, 2, 3])
    hold_cam = st.camera_look("holdout", np.random.default_rng(2))
    for _ in range(300):
        r = st.scene_style("random", rng, [1, 2, 3, 4])
        c = st.camera_look("random", rng)
        assert c.noise_std < hold_cam.noise_std and c.chroma_noise_std < hold_cam.chroma_noise_std
        for k in range(3):
            assert r.light(k).shape != "square" and r.light(k).housing_rgb != hold.light(k).housing_rgb
            on_r, on_h = np.array(r.lamp_on_rgb[k]), np.array(hold.lamp_on_rgb[k])
            assert np.abs(on_r - on_h).max() > 14
        assert hold.building_tint == (1.0, 1.0, 1.0) and max(r.building_tint) < 1.2
        assert r.halo_scale < hold.halo_scale
        assert r.sign_faces[5].polygons[0][0].tolist() != hold.sign_faces[5].polygons[0][0].tolist()
    # the held-out artwork lies outside the random ranges
    assert st.HOLDOUT_ARTWORK.shaft_width > 0.26 and st.HOLDOUT_ARTWORK.ring < 0.18 and st.HOLDOUT_ARTWORK.notched


@pytest.mark.parametrize("name", ["random", "holdout"])
def test_semantic_pairs_differ_only_in_what_distinguishes_them(name):
    rng = np.random.default_rng(3)
    for _ in range(5):
        faces = st.scene_style(name, rng, [4, 5]).sign_faces
        mirror = np.array([-1.0, 1.0])
        n_arrow = len(faces[5].polygons)
        for left, right in ((5, 6), (7, 8), (11, 12)):  # right's arrow = mirror image of left's; same slash
            pairs = list(zip(faces[left].polygons, faces[right].polygons, strict=True))
            for k, ((p, c), (q, d)) in enumerate(pairs):
                assert c == d and np.allclose(p * mirror if k < n_arrow else p, q)
            assert faces[left].discs == faces[right].discs
        for mandatory, prohibitory in ((5, 7), (9, 10)):  # same arrow, other colours plus a slash
            arrow = [p for p, _ in faces[mandatory].polygons]
            prohib = [p for p, _ in faces[prohibitory].polygons]
            assert len(prohib) > len(arrow)
            for p, q in zip(arrow, prohib):
                assert np.array_equal(p, q)


def test_default_artwork_is_the_shipped_one():
    faces = st.DEFAULT_STYLE.sign_faces
    assert faces is SIGN_FACES


def test_random_off_lamps_stay_neutral():
    rng = np.random.default_rng(5)
    for _ in range(100):
        off = np.array(st.scene_style("random", rng, [0, 1]).lamp_off_rgb)
        assert off.max() - off.min() <= 6  # a tinted off lamp would read as a lit one (unknown vs green)


def _lit_green_blue_ratio(root) -> list[float]:
    """Per lit green light (class 2) box at least 12 px wide: B/G of its greenest pixel."""
    import json

    sd = json.loads((root / "nuscenes" / "v1.0-mini" / "sample_data.json").read_text())
    image_of = {r["sample_token"]: r["filename"] for r in sd if r["filename"].startswith("samples/CAM_FRONT/")}
    out = []
    for r in pq.read_table(root / "truth.parquet").to_pylist():
        if r["class_id"] != 2 or r["x_max_px"] - r["x_min_px"] < 12 or r["occluded_fraction"] > 0.2:
            continue
        img = np.asarray(Image.open(root / "nuscenes" / image_of[r["frame_token"]]), dtype=np.float64)
        crop = img[int(r["y_min_px"]) : int(r["y_max_px"]) + 1, int(r["x_min_px"]) : int(r["x_max_px"]) + 1].reshape(-1, 3)
        g = crop[np.argmax(crop[:, 1] - crop[:, 0])]
        out.append(g[2] / max(g[1], 1.0))
    return out


def test_style_combines_with_realistic_realism(tmp_path):
    """--realism realistic --style holdout: realism's layout and truth, the holdout look on its heads."""
    real, styled = tmp_path / "real", tmp_path / "styled"
    generate_sample(real, frames=6, seed=4, frames_per_scene=6, realism="realistic")
    generate_sample(styled, frames=6, seed=4, frames_per_scene=6, realism="realistic", style="holdout")
    t_real, t_styled = pq.read_table(real / "truth.parquet"), pq.read_table(styled / "truth.parquet")
    assert t_real.num_rows > 0 and t_styled.equals(t_real)  # realistic sizes win over the style's size draws
    diffs = [
        np.abs(np.asarray(Image.open(a), dtype=np.float32) - np.asarray(Image.open(b), dtype=np.float32)).mean()
        for a, b in zip(_images(real), _images(styled), strict=True)
    ]
    assert min(diffs) > 10
    # the lit green lamp is drawn in the holdout's cyan-green (40, 232, 215), not the default (30, 240, 120)
    a, b = _lit_green_blue_ratio(real), _lit_green_blue_ratio(styled)
    assert a and len(a) == len(b)
    assert np.median(a) < 0.65 < np.median(b)


def test_random_housings_take_dark_tints_but_never_the_held_out_greens():
    import colorsys

    rng = np.random.default_rng(7)
    lo, hi = st.HOUSING_HUE_EXCLUDED_DEG
    hsv = np.array([colorsys.rgb_to_hsv(*(c / 255.0 for c in st._tinted_housing(rng))) for _ in range(2000)])
    hue = 360.0 * hsv[:, 0]
    assert not np.any((hue > lo) & (hue < hi))
    assert hue.min() < 20 and hue.max() > 340 and np.any((hue > 220) & (hue < 260))  # reds, purples, blues
    assert hsv[:, 1].min() > 0.2 and hsv[:, 2].max() < 0.32  # dark, tinted
    # scenes draw them for some lights
    drawn = {look.housing_rgb for _ in range(200) for look in st.scene_style("random", rng, [0, 1, 2]).lights.values()}
    assert any(colorsys.rgb_to_hsv(*(c / 255.0 for c in rgb))[1] > 0.5 and max(rgb) > 50 for rgb in drawn)
    # the held-out housings lie in the excluded band
    for look in st.scene_style("holdout", np.random.default_rng(0), [0, 1, 2]).lights.values():
        h, _, _ = colorsys.rgb_to_hsv(*(c / 255.0 for c in look.housing_rgb))
        assert lo < 360.0 * h < hi
