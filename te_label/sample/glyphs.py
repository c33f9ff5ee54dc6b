"""Road-sign faces as flat polygons in disc coordinates.

Disc coordinates: ``u`` to the viewer's right, ``v`` up, in units of the disc radius (the disc is
the unit circle). The renderer maps them onto the 3D disc and projects them, so glyphs get the
same perspective as the disc.

Designs (what a detector has to tell apart):

- mandatory signs (go_straight, turn_left, turn_right, u_turn, slight_left, slight_right): blue
  disc with a thin white rim and a white arrow;
- prohibitory signs (no_left_turn, no_right_turn, no_u_turn): white disc with a red ring, a red
  arrow and a red slash from the upper left to the lower right.

Left and right variants are exact mirror images (u -> -u) of each other's arrow, and a
prohibitory sign carries exactly the arrow of its mandatory counterpart. ``SignArtwork`` holds the
proportions and colours of one artwork (the default: the constants below); the sample's render
styles (``te_label.sample.style``) draw variants of it, one per scene, so the pairs keep holding.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RGB = tuple[int, int, int]

BLUE: RGB = (20, 70, 170)
WHITE: RGB = (240, 240, 236)
RED: RGB = (200, 25, 30)
SIGN_BACK: RGB = (150, 152, 156)

_SHAFT_WIDTH = 0.22
_HEAD_HALF_WIDTH = 0.3
_HEAD_LENGTH = 0.34


@dataclass(frozen=True)
class SignArtwork:
    """Proportions (disc radii) and colours of a sign artwork."""

    shaft_width: float = _SHAFT_WIDTH
    head_half_width: float = _HEAD_HALF_WIDTH
    head_length: float = _HEAD_LENGTH
    rim: float = 0.1  # white rim of mandatory discs (1 - inner blue radius)
    ring: float = 0.24  # red ring of prohibitory discs (1 - inner white radius)
    slash_width: float = 0.15
    blue: RGB = BLUE
    red: RGB = RED
    white: RGB = WHITE
    notched: bool = False  # arrowheads with a notched back


DEFAULT_ARTWORK = SignArtwork()


@dataclass(frozen=True)
class SignFace:
    """Layers of one sign face, drawn in order: (radius, colour) discs, then (polygon, colour)."""

    discs: tuple[tuple[float, RGB], ...]
    polygons: tuple[tuple[np.ndarray, RGB], ...]


def _thick_polyline(points: list[tuple[float, float]], width: float) -> list[np.ndarray]:
    """Quads (4, 2) covering a polyline of the given width, each segment extended by width/2."""
    pts = np.asarray(points, dtype=np.float64)
    quads = []
    half = 0.5 * width
    for a, b in zip(pts[:-1], pts[1:]):
        d = b - a
        d = d / np.linalg.norm(d)
        n = np.array([-d[1], d[0]])
        a2, b2 = a - d * half, b + d * half
        quads.append(np.array([a2 + n * half, b2 + n * half, b2 - n * half, a2 - n * half]))
    return quads


def _arrow(points: list[tuple[float, float]], art: SignArtwork = DEFAULT_ARTWORK) -> list[np.ndarray]:
    """An arrow along a polyline whose head starts at the last point and points along the last segment."""
    pts = np.asarray(points, dtype=np.float64)
    d = pts[-1] - pts[-2]
    d = d / np.linalg.norm(d)
    n = np.array([-d[1], d[0]])
    base = pts[-1]
    hw, hl = art.head_half_width, art.head_length
    if art.notched:
        head = np.array([base + n * hw - d * 0.4 * hl, base + d * hl, base - n * hw - d * 0.4 * hl, base])
    else:
        head = np.array([base + n * hw, base + d * hl, base - n * hw])
    return _thick_polyline(points, art.shaft_width) + [head]


def _arc(center: tuple[float, float], radius: float, a0_deg: float, a1_deg: float, n: int) -> list[tuple[float, float]]:
    a = np.radians(np.linspace(a0_deg, a1_deg, n))
    return [(center[0] + radius * np.cos(t), center[1] + radius * np.sin(t)) for t in a]


def _mirror(polys: list[np.ndarray]) -> list[np.ndarray]:
    return [p * np.array([-1.0, 1.0]) for p in polys]


def _glyph_go_straight(art: SignArtwork = DEFAULT_ARTWORK) -> list[np.ndarray]:
    return _arrow([(0.0, -0.62), (0.0, 0.26)], art)


def _glyph_turn_left(art: SignArtwork = DEFAULT_ARTWORK) -> list[np.ndarray]:
    return _arrow([(0.22, -0.62), (0.22, 0.08), (-0.26, 0.08)], art)


def _glyph_slight_left(art: SignArtwork = DEFAULT_ARTWORK) -> list[np.ndarray]:
    return _arrow([(0.14, -0.62), (0.14, -0.08), (-0.14, 0.2)], art)


def _glyph_u_turn(art: SignArtwork = DEFAULT_ARTWORK) -> list[np.ndarray]:
    # Up on the right, over the top to the left, head pointing down on the left.
    path = [(0.26, -0.62), (0.26, 0.12)] + _arc((0.0, 0.12), 0.26, 0.0, 180.0, 10)[1:] + [(-0.26, -0.12)]
    return _arrow(path, art)


def _slash(art: SignArtwork = DEFAULT_ARTWORK) -> list[np.ndarray]:
    return _thick_polyline([(-0.5, 0.5), (0.5, -0.5)], art.slash_width)


def _mandatory(glyph: list[np.ndarray], art: SignArtwork = DEFAULT_ARTWORK) -> SignFace:
    return SignFace(discs=((1.0, art.white), (1.0 - art.rim, art.blue)), polygons=tuple((p, art.white) for p in glyph))


def _prohibitory(glyph: list[np.ndarray], art: SignArtwork = DEFAULT_ARTWORK) -> SignFace:
    polys = [(p, art.red) for p in glyph] + [(p, art.red) for p in _slash(art)]
    return SignFace(discs=((1.0, art.red), (1.0 - art.ring, art.white)), polygons=tuple(polys))


def sign_faces(art: SignArtwork = DEFAULT_ARTWORK) -> dict[int, SignFace]:
    """The face design of each sign class id (4..12) in the artwork ``art``.

    Pairs share their geometry: 6/8/12 are the mirror images of 5/7/11, and 7, 8, 10 carry the
    arrows of 5, 6, 9 (only the disc colours and the slash tell them apart).
    """
    turn_left = _glyph_turn_left(art)
    slight_left = _glyph_slight_left(art)
    u_turn = _glyph_u_turn(art)
    return {
        4: _mandatory(_glyph_go_straight(art), art),
        5: _mandatory(turn_left, art),
        6: _mandatory(_mirror(turn_left), art),
        7: _prohibitory(turn_left, art),
        8: _prohibitory(_mirror(turn_left), art),
        9: _mandatory(u_turn, art),
        10: _prohibitory(u_turn, art),
        11: _mandatory(slight_left, art),
        12: _mandatory(_mirror(slight_left), art),
    }


SIGN_FACES: dict[int, SignFace] = sign_faces()
