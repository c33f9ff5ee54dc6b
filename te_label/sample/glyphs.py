"""Road-sign faces as flat polygons in disc coordinates.

Disc coordinates: ``u`` to the viewer's right, ``v`` up, in units of the disc radius (the disc is
the unit circle). The renderer maps them onto the 3D disc and projects them, so glyphs get the
same perspective as the disc.

Designs (what a detector has to tell apart):

- mandatory signs (go_straight, turn_left, turn_right, u_turn, slight_left, slight_right): blue
  disc with a thin white rim and a white arrow;
- prohibitory signs (no_left_turn, no_right_turn, no_u_turn): white disc with a red ring, a red
  arrow and a red slash from the upper left to the lower right.

Left and right variants are exact mirror images (u -> -u) of each other's arrow.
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


def _arrow(points: list[tuple[float, float]]) -> list[np.ndarray]:
    """An arrow along a polyline whose head starts at the last point and points along the last segment."""
    pts = np.asarray(points, dtype=np.float64)
    d = pts[-1] - pts[-2]
    d = d / np.linalg.norm(d)
    n = np.array([-d[1], d[0]])
    base = pts[-1]
    head = np.array([base + n * _HEAD_HALF_WIDTH, base + d * _HEAD_LENGTH, base - n * _HEAD_HALF_WIDTH])
    return _thick_polyline(points, _SHAFT_WIDTH) + [head]


def _arc(center: tuple[float, float], radius: float, a0_deg: float, a1_deg: float, n: int) -> list[tuple[float, float]]:
    a = np.radians(np.linspace(a0_deg, a1_deg, n))
    return [(center[0] + radius * np.cos(t), center[1] + radius * np.sin(t)) for t in a]


def _mirror(polys: list[np.ndarray]) -> list[np.ndarray]:
    return [p * np.array([-1.0, 1.0]) for p in polys]


def _glyph_go_straight() -> list[np.ndarray]:
    return _arrow([(0.0, -0.62), (0.0, 0.26)])


def _glyph_turn_left() -> list[np.ndarray]:
    return _arrow([(0.22, -0.62), (0.22, 0.08), (-0.26, 0.08)])


def _glyph_slight_left() -> list[np.ndarray]:
    return _arrow([(0.14, -0.62), (0.14, -0.08), (-0.14, 0.2)])


def _glyph_u_turn() -> list[np.ndarray]:
    # Up on the right, over the top to the left, head pointing down on the left.
    path = [(0.26, -0.62), (0.26, 0.12)] + _arc((0.0, 0.12), 0.26, 0.0, 180.0, 10)[1:] + [(-0.26, -0.12)]
    return _arrow(path)


def _slash() -> list[np.ndarray]:
    return _thick_polyline([(-0.5, 0.5), (0.5, -0.5)], 0.15)


def _mandatory(glyph: list[np.ndarray]) -> SignFace:
    return SignFace(discs=((1.0, WHITE), (0.9, BLUE)), polygons=tuple((p, WHITE) for p in glyph))


def _prohibitory(glyph: list[np.ndarray]) -> SignFace:
    polys = [(p, RED) for p in glyph] + [(p, RED) for p in _slash()]
    return SignFace(discs=((1.0, RED), (0.76, WHITE)), polygons=tuple(polys))


def sign_faces() -> dict[int, SignFace]:
    """The face design of each sign class id (4..12)."""
    turn_left = _glyph_turn_left()
    slight_left = _glyph_slight_left()
    u_turn = _glyph_u_turn()
    return {
        4: _mandatory(_glyph_go_straight()),
        5: _mandatory(turn_left),
        6: _mandatory(_mirror(turn_left)),
        7: _prohibitory(turn_left),
        8: _prohibitory(_mirror(turn_left)),
        9: _mandatory(u_turn),
        10: _prohibitory(u_turn),
        11: _mandatory(slight_left),
        12: _mandatory(_mirror(slight_left)),
    }


SIGN_FACES: dict[int, SignFace] = sign_faces()
