"""Render styles of the sample: the fixed default look, domain randomisation, and a held-out look.

``te-label sample --style default|random|holdout``:

- ``default``: the look the tests read figures off (the renderer's constants, luminance noise of
  2 grey levels, JPEG quality 90). Choosing it changes nothing in the output.
- ``random`` (for training data): every scene draws its sky and sun, road, sidewalk, ground and
  window colours, a facade tint, a road/facade texture, the housing colour of each light (black, yellow or grey
  families, or a dark colour of any hue outside 75-195 deg: the held-out greens), backplates (none, black, black with a white or yellow border), the lamp look (on/off
  colours jittered around red/yellow/green, glow strength, shape per light: circles, arrows or
  pedestrian figures) and a sign artwork variant (arrow shaft and head proportions, ring and rim
  widths, blue and red shades) with per-sign wear (fading, dirt); every frame draws exposure,
  white balance, gamma, defocus, motion blur, sensor noise (luminance and chroma), vignetting
  and JPEG quality 20-95, and partial occluders (foliage, poles) over some TE boxes. Element
  sizes vary from 0.7x to 1.4x the nominal ones.
- ``holdout`` (for evaluation only): settings the ``random`` draws never take: a violet-grey
  overcast sky, dark-green housings, rounded-square lamps with amber-shifted red, cyan-shifted
  green and lemon yellow, a sign artwork with a wide notched arrow, teal-blue mandatory discs and
  thin prohibitory rings, stronger sensor noise (luminance 8, chroma 4) and JPEG quality 30.

Semantic pairs stay pairs in every style: a scene's artwork variant is one set of proportions
used by all its signs, left/right variants are exact mirror images (u -> -u) and a prohibitory
sign carries the same arrow as its mandatory counterpart (u_turn vs no_u_turn differ only in the
disc colours and the slash). Wear and occlusion are drawn per sign, independent of its class.

Draws come from their own random streams (the generator's ``_RNG_STYLE`` key), so the layout,
LiDAR and truth of a seed are the same in every style, except that ``random`` also draws element
sizes (a new layout stream) and so lays a different world.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass, field, replace
from typing import Optional

import numpy as np
from PIL import Image, ImageDraw, ImageFilter

from te_label.sample import glyphs

RGB = tuple[int, int, int]
STYLES = ("default", "random", "holdout")

# The default look (the renderer's constants; render.py imports them from here).
SKY_TOP_RGB = (92.0, 140.0, 206.0)
SKY_HORIZON_RGB = (204.0, 216.0, 228.0)
ROAD_RGB: RGB = (72, 72, 75)
SIDEWALK_RGB: RGB = (160, 157, 150)
MARKING_RGB: RGB = (232, 232, 226)
HOUSING_RGB: RGB = (24, 24, 26)
LAMP_ON_RGB: tuple[RGB, RGB, RGB] = ((255, 40, 28), (255, 196, 0), (30, 240, 120))  # red, yellow, green
LAMP_OFF_RGB: RGB = (52, 53, 50)
SUN_ROAD = (0.35, 0.45, 0.82)
JPEG_QUALITY = 90
NOISE_STD = 2.0

# Training randomisation ranges (the held-out look lies outside each of them).
RANDOM_SIZE_RANGE = (0.7, 1.4)
_HOUSING_FAMILIES: tuple[tuple[RGB, RGB], ...] = (
    ((10, 10, 10), (45, 45, 48)),  # black
    ((170, 130, 0), (235, 195, 40)),  # yellow
    ((85, 88, 90), (140, 142, 145)),  # grey
)
_LAMP_SHAPES_RANDOM = ("circle", "arrow", "ped")
# A fourth housing family: a dark colour of any hue but the band below (so that a model learns the
# housing's shape, not its colour), e.g. dark blue, aubergine, brown, rust. The band holds the
# held-out look's dark-green housings (hue ~130 deg), which training never draws.
_TINTED_HOUSING_PROB = 0.3
HOUSING_HUE_EXCLUDED_DEG = (75.0, 195.0)
_TINTED_HOUSING_SAT = (0.25, 0.6)
_TINTED_HOUSING_VALUE = (0.12, 0.3)


@dataclass(frozen=True)
class LightLook:
    """How one traffic light is drawn."""

    housing_rgb: RGB = HOUSING_RGB
    backplate: Optional[RGB] = None  # plate colour, None: no backplate
    backplate_border: Optional[RGB] = None
    shape: str = "circle"  # circle | arrow | ped | square
    arrow_dir: int = 0  # arrows: -1 left, 0 up, 1 right


@dataclass(frozen=True)
class SignLook:
    """Wear of one sign: ``fade`` blends its colours toward a washed-out grey, ``dirt`` darkens."""

    fade: float = 0.0
    dirt: float = 0.0


@dataclass(frozen=True)
class CameraLook:
    """Per-frame camera effects (the default: luminance noise only, JPEG 90)."""

    exposure: float = 1.0
    wb_gains: tuple[float, float, float] = (1.0, 1.0, 1.0)
    gamma: float = 1.0
    defocus_px: float = 0.0
    motion_px: float = 0.0
    motion_angle_deg: float = 0.0
    noise_std: float = NOISE_STD
    chroma_noise_std: float = 0.0
    vignette: float = 0.0
    texture_amp: float = 0.0
    jpeg_quality: int = JPEG_QUALITY

    @property
    def noise_only(self) -> bool:
        """Nothing but luminance noise (the default look, whatever its noise level)."""
        return replace(self, noise_std=NOISE_STD) == CameraLook()


@dataclass(frozen=True)
class SceneStyle:
    """Everything the renderer needs to know about the look of one scene (and its frames)."""

    name: str = "default"
    sky_top_rgb: tuple[float, float, float] = SKY_TOP_RGB
    sky_horizon_rgb: tuple[float, float, float] = SKY_HORIZON_RGB
    sun_road: tuple[float, float, float] = SUN_ROAD
    road_rgb: RGB = ROAD_RGB
    sidewalk_rgb: RGB = SIDEWALK_RGB
    marking_rgb: RGB = MARKING_RGB
    ground_rgb: Optional[RGB] = None  # None: the scene's own
    window_rgb: Optional[RGB] = None
    building_tint: tuple[float, float, float] = (1.0, 1.0, 1.0)  # per-channel gain on facade colours
    lamp_on_rgb: tuple[RGB, RGB, RGB] = LAMP_ON_RGB
    lamp_off_rgb: RGB = LAMP_OFF_RGB
    glow: float = 0.55  # weight of the lamp colour in its halo (the housing colour: the rest)
    halo_scale: float = 1.3
    sign_faces: dict = field(default_factory=lambda: glyphs.SIGN_FACES)
    lights: dict = field(default_factory=dict)  # te_index -> LightLook
    signs: dict = field(default_factory=dict)  # te_index -> SignLook
    occlusion_prob: float = 0.0
    size_range: tuple[float, float] = (1.0, 1.0)

    @property
    def halo_housing_weight(self) -> float:
        return round(1.0 - self.glow, 9)

    def light(self, te_index: int) -> LightLook:
        return self.lights.get(te_index, _DEFAULT_LIGHT)

    def sign(self, te_index: int) -> SignLook:
        return self.signs.get(te_index, _DEFAULT_SIGN)


_DEFAULT_LIGHT = LightLook()
_DEFAULT_SIGN = SignLook()
DEFAULT_STYLE = SceneStyle()


def check_style(name: str) -> str:
    if name not in STYLES:
        raise ValueError(f"unknown sample style {name!r} (known: {', '.join(STYLES)})")
    return name


def size_range(name: str) -> tuple[float, float]:
    """The element size factors a style draws (default: nominal sizes only)."""
    return {"random": RANDOM_SIZE_RANGE, "holdout": (0.75, 1.3)}.get(check_style(name), (1.0, 1.0))


def _rgb(rng: np.random.Generator, lo, hi) -> RGB:
    return tuple(int(v) for v in rng.integers(np.asarray(lo), np.asarray(hi) + 1))  # type: ignore[return-value]


def _grey(rng: np.random.Generator, lo: int, hi: int) -> RGB:
    v = int(rng.integers(lo, hi + 1))
    return (v, v, v)


def _tinted_housing(rng: np.random.Generator) -> RGB:
    """A dark housing colour of a hue outside ``HOUSING_HUE_EXCLUDED_DEG``."""
    lo, hi = HOUSING_HUE_EXCLUDED_DEG
    margin = 3.0  # the hue of the 8-bit colour may move by a degree or two from the one drawn
    hue = (hi + margin + rng.uniform(0.0, 360.0 - (hi - lo) - 2 * margin)) % 360.0
    rgb = colorsys.hsv_to_rgb(hue / 360.0, rng.uniform(*_TINTED_HOUSING_SAT), rng.uniform(*_TINTED_HOUSING_VALUE))
    return tuple(int(round(255 * c)) for c in rgb)  # type: ignore[return-value]


def _jitter(rgb: RGB, rng: np.random.Generator, amp: int) -> RGB:
    return tuple(int(np.clip(c + rng.integers(-amp, amp + 1), 0, 255)) for c in rgb)  # type: ignore[return-value]


def scene_style(name: str, rng: np.random.Generator, te_classes: list[int]) -> SceneStyle:
    """The look of one scene whose TEs have the classes ``te_classes`` (in the scene's TE order)."""
    check_style(name)
    if name == "default":
        return DEFAULT_STYLE
    if name == "holdout":
        return _holdout_scene(rng, te_classes)
    return _random_scene(rng, te_classes)


def _random_scene(rng: np.random.Generator, te_classes: list[int]) -> SceneStyle:
    top = _rgb(rng, (55, 105, 165), (130, 170, 240))
    horizon = _rgb(rng, (185, 195, 205), (240, 240, 245))
    sun = np.array([rng.uniform(-0.8, 0.8), rng.uniform(-0.8, 0.8), rng.uniform(0.25, 1.0)])
    sun /= np.linalg.norm(sun)
    lights, signs = {}, {}
    shapes = _LAMP_SHAPES_RANDOM
    for k, cid in enumerate(te_classes):
        if cid <= 3:
            lo, hi = _HOUSING_FAMILIES[int(rng.integers(len(_HOUSING_FAMILIES)))]
            housing = _tinted_housing(rng) if rng.random() < _TINTED_HOUSING_PROB else _rgb(rng, lo, hi)
            plate = rng.random()
            backplate = None if plate < 0.5 else _rgb(rng, (8, 8, 8), (30, 30, 30))
            border = None
            if backplate is not None and rng.random() < 0.6:
                border = (235, 235, 230) if rng.random() < 0.5 else (235, 190, 20)
            lights[k] = LightLook(
                housing_rgb=housing,
                backplate=backplate,
                backplate_border=border,
                shape=str(shapes[int(rng.integers(len(shapes)))]) if rng.random() < 0.5 else "circle",
                arrow_dir=int(rng.integers(-1, 2)),
            )
        else:
            signs[k] = SignLook(
                fade=float(rng.uniform(0.0, 0.35)) if rng.random() < 0.5 else 0.0, dirt=float(rng.uniform(0, 0.3))
            )
    art = glyphs.SignArtwork(
        shaft_width=float(rng.uniform(0.16, 0.26)),
        head_half_width=float(rng.uniform(0.25, 0.34)),
        head_length=float(rng.uniform(0.28, 0.4)),
        rim=float(rng.uniform(0.06, 0.14)),
        ring=float(rng.uniform(0.18, 0.3)),
        slash_width=float(rng.uniform(0.12, 0.2)),
        blue=_rgb(rng, (10, 50, 140), (45, 95, 205)),
        red=_rgb(rng, (170, 10, 15), (235, 50, 55)),
        white=_rgb(rng, (215, 215, 210), (250, 250, 248)),
    )
    on = tuple(_jitter(c, rng, 14) for c in LAMP_ON_RGB)
    return SceneStyle(
        name="random",
        sky_top_rgb=tuple(float(v) for v in top),  # type: ignore[arg-type]
        sky_horizon_rgb=tuple(float(v) for v in horizon),  # type: ignore[arg-type]
        sun_road=tuple(float(v) for v in sun),  # type: ignore[arg-type]
        road_rgb=_rgb(rng, (50, 50, 52), (110, 108, 105)),
        sidewalk_rgb=_rgb(rng, (125, 120, 110), (195, 190, 180)),
        marking_rgb=_rgb(rng, (200, 200, 190), (245, 245, 240)),
        ground_rgb=_rgb(rng, (80, 95, 60), (150, 150, 120)),
        window_rgb=_rgb(rng, (30, 35, 45), (110, 125, 140)),
        building_tint=tuple(float(v) for v in rng.uniform(0.7, 1.2, size=3)),  # type: ignore[arg-type]
        lamp_on_rgb=on,  # type: ignore[arg-type]
        lamp_off_rgb=_jitter(_grey(rng, 30, 75), rng, 3),  # neutral: a tinted off lamp would look lit
        glow=float(rng.uniform(0.2, 0.8)),
        halo_scale=float(rng.uniform(1.0, 1.7)),
        sign_faces=glyphs.sign_faces(art),
        lights=lights,
        signs=signs,
        occlusion_prob=0.15,
        size_range=RANDOM_SIZE_RANGE,
    )


HOLDOUT_ARTWORK = glyphs.SignArtwork(
    shaft_width=0.3,
    head_half_width=0.4,
    head_length=0.24,
    rim=0.04,
    ring=0.12,
    slash_width=0.1,
    blue=(0, 105, 130),
    red=(150, 0, 60),
    white=(255, 252, 225),
    notched=True,
)


def _holdout_scene(rng: np.random.Generator, te_classes: list[int]) -> SceneStyle:
    lights, signs = {}, {}
    for k, cid in enumerate(te_classes):
        if cid <= 3:
            lights[k] = LightLook(housing_rgb=_rgb(rng, (28, 52, 34), (40, 66, 44)), shape="square")
        else:
            signs[k] = SignLook(fade=float(rng.uniform(0.0, 0.2)))
    return SceneStyle(
        name="holdout",
        sky_top_rgb=(150.0, 140.0, 168.0),
        sky_horizon_rgb=(214.0, 200.0, 196.0),
        sun_road=(-0.6, 0.2, 0.55),
        road_rgb=(96, 84, 78),
        sidewalk_rgb=(176, 160, 140),
        marking_rgb=(236, 222, 160),
        ground_rgb=(126, 110, 86),
        window_rgb=(130, 110, 80),
        lamp_on_rgb=((255, 92, 48), (250, 240, 70), (40, 232, 215)),
        lamp_off_rgb=(24, 40, 30),
        glow=0.9,
        halo_scale=1.9,
        sign_faces=glyphs.sign_faces(HOLDOUT_ARTWORK),
        lights=lights,
        signs=signs,
        occlusion_prob=0.1,
        size_range=(0.75, 1.3),
    )


def camera_look(name: str, rng: np.random.Generator) -> CameraLook:
    """The camera effects of one frame."""
    check_style(name)
    if name == "default":
        return CameraLook()
    if name == "holdout":
        return CameraLook(
            exposure=float(rng.uniform(0.85, 1.1)),
            wb_gains=(1.06, 1.0, 0.9),
            gamma=1.1,
            defocus_px=0.6,
            noise_std=8.0,
            chroma_noise_std=4.0,
            vignette=0.25,
            texture_amp=0.05,
            jpeg_quality=30,
        )
    return CameraLook(
        exposure=float(np.exp(rng.uniform(np.log(0.6), np.log(1.5)))),
        wb_gains=tuple(float(g) for g in rng.uniform(0.88, 1.12, size=3)),  # type: ignore[arg-type]
        gamma=float(rng.uniform(0.8, 1.25)),
        defocus_px=float(rng.uniform(0.0, 1.2)) if rng.random() < 0.5 else 0.0,
        motion_px=float(rng.uniform(0.0, 4.0)) if rng.random() < 0.3 else 0.0,
        motion_angle_deg=float(rng.uniform(-30.0, 30.0)),
        noise_std=float(rng.uniform(0.0, 6.0)),
        chroma_noise_std=float(rng.uniform(0.0, 2.5)),
        vignette=float(rng.uniform(0.0, 0.45)),
        texture_amp=float(rng.uniform(0.0, 0.12)),
        jpeg_quality=int(rng.integers(20, 96)),
    )


def draw_occluders(
    image: Image.Image, boxes: list[tuple[int, int, int, int]], prob: float, rng: np.random.Generator
) -> Image.Image:
    """Partial occluders over some boxes: a foliage blob or a pole covering 10-35 % of the box from
    one side (never its centre, so the element stays recognisable and annotated)."""
    if prob <= 0 or not boxes:
        return image
    draw = ImageDraw.Draw(image)
    for x0, y0, x1, y1 in boxes:
        if rng.random() >= prob:
            continue
        w, h = x1 - x0 + 1, y1 - y0 + 1
        frac = rng.uniform(0.1, 0.35)
        side = int(rng.integers(4))
        if rng.random() < 0.5:  # foliage: an ellipse of leaf colour entering from one side
            color = _rgb(rng, (25, 55, 20), (80, 120, 60))
            if side < 2:
                depth = frac * w
                cx = x0 - 0.6 * w + depth if side == 0 else x1 + 0.6 * w - depth
                draw.ellipse([cx - 0.6 * w, y0 - 0.2 * h, cx + 0.6 * w, y1 + 0.2 * h], fill=color)
            else:
                depth = frac * h
                cy = y0 - 0.6 * h + depth if side == 2 else y1 + 0.6 * h - depth
                draw.ellipse([x0 - 0.2 * w, cy - 0.6 * h, x1 + 0.2 * w, cy + 0.6 * h], fill=color)
        else:  # a pole or post: a vertical bar over one edge
            color = _rgb(rng, (60, 60, 60), (130, 130, 135))
            bw = max(1.0, frac * w)
            xa = x0 - 0.3 * bw if side % 2 == 0 else x1 - 0.7 * bw
            draw.rectangle([xa, 0, xa + bw, image.height], fill=color)
    return image


def apply_camera(image: Image.Image, look: CameraLook, rng: np.random.Generator) -> Image.Image:
    """Exposure, white balance, gamma, texture, vignetting, blur and noise on a rendered frame.

    The JPEG quality is applied by the writer. With the default look this is the renderer's
    luminance noise (one draw per pixel, shared by the channels) and nothing else.
    """
    if look.noise_only:
        return _luminance_noise(image, look.noise_std, rng)
    arr = np.asarray(image, dtype=np.float32) / 255.0
    h, w = arr.shape[:2]
    if look.texture_amp > 0:
        # Low-frequency texture (stains on asphalt and facades, uneven light): a smooth random field.
        coarse = rng.standard_normal((max(2, h // 48), max(2, w // 48))).astype(np.float32)
        field_img = Image.fromarray(coarse).resize((w, h), Image.BICUBIC)
        arr *= (1.0 + look.texture_amp * np.asarray(field_img, dtype=np.float32))[:, :, None]
    arr *= np.float32(look.exposure) * np.asarray(look.wb_gains, dtype=np.float32)[None, None, :]
    if look.vignette > 0:
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (h / 2)) ** 2
        arr *= (1.0 - look.vignette * np.clip(r2 / 2.0, 0, 1))[:, :, None]
    np.clip(arr, 0.0, 1.0, out=arr)
    if look.gamma != 1.0:
        arr **= np.float32(1.0 / look.gamma)
    img = Image.fromarray(np.rint(arr * 255.0).astype(np.uint8), "RGB")
    if look.defocus_px > 0:
        img = img.filter(ImageFilter.GaussianBlur(look.defocus_px))
    if look.motion_px >= 1.0:
        img = _motion_blur(img, look.motion_px, look.motion_angle_deg)
    img = _luminance_noise(img, look.noise_std, rng)
    if look.chroma_noise_std > 0:
        a = np.asarray(img, dtype=np.float32)
        a += rng.standard_normal(a.shape, dtype=np.float32) * np.float32(look.chroma_noise_std)
        img = Image.fromarray(np.rint(np.clip(a, 0, 255)).astype(np.uint8), "RGB")
    return img


def _luminance_noise(img: Image.Image, std: float, rng: np.random.Generator) -> Image.Image:
    if std <= 0:
        return img
    arr = np.asarray(img, dtype=np.float32)
    arr += (rng.standard_normal(arr.shape[:2], dtype=np.float32) * np.float32(std))[:, :, None]
    np.clip(arr, 0.0, 255.0, out=arr)
    return Image.fromarray(np.rint(arr).astype(np.uint8), "RGB")


def _motion_blur(img: Image.Image, length_px: float, angle_deg: float) -> Image.Image:
    """A linear motion blur: the mean of copies shifted along the motion (numpy only; opencv is an
    optional dependency of the detector, and PIL has no arbitrary line kernel)."""
    arr = np.asarray(img, dtype=np.float32)
    n = max(2, int(np.ceil(length_px)) + 1)
    t = np.radians(angle_deg)
    acc = np.zeros_like(arr)
    h, w = arr.shape[:2]
    padded = np.pad(arr, ((n, n), (n, n), (0, 0)), mode="edge")
    for s in np.linspace(-length_px / 2, length_px / 2, n):
        dx, dy = int(round(s * np.cos(t))), int(round(s * np.sin(t)))
        acc += padded[n + dy : n + dy + h, n + dx : n + dx + w]
    return Image.fromarray(np.rint(acc / n).astype(np.uint8), "RGB")


def worn(color: RGB, look: SignLook) -> RGB:
    """A sign colour after fading (toward a pale grey) and dirt (darker)."""
    if look.fade == 0.0 and look.dirt == 0.0:
        return color
    c = np.asarray(color, dtype=np.float64)
    c = c * (1 - look.fade) + np.array([205.0, 200.0, 195.0]) * look.fade
    c = c * (1 - 0.5 * look.dirt)
    return tuple(int(v) for v in np.clip(c, 0, 255))  # type: ignore[return-value]
