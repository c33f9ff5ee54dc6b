"""SE(3) rigid transforms.

A transform is named ``target_SE3_src``: it maps coordinates expressed in frame ``src`` to
frame ``target``, ``p_target = R @ p_src + t``. Composition reads right to left like the names:
``target_SE3_src.compose(src_SE3_x)`` is ``target_SE3_x``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

_ORTHO_TOL = 1e-4


class GeometryError(ValueError):
    """A transform or camera model is not physically valid (non-finite, singular, not a rotation)."""


def quat_wxyz_to_rotation(q_wxyz: Sequence[float]) -> np.ndarray:
    """Rotation matrix of a (w, x, y, z) quaternion (the nuScenes convention); normalises it."""
    q = np.asarray(q_wxyz, dtype=np.float64).reshape(-1)
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise GeometryError(f"quaternion must be 4 finite numbers (w, x, y, z), got {q_wxyz!r}")
    norm = float(np.linalg.norm(q))
    if norm < 1e-8:
        raise GeometryError(f"quaternion has zero norm: {q_wxyz!r}")
    w, x, y, z = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_to_quat_wxyz(rotation: np.ndarray) -> np.ndarray:
    """(w, x, y, z) quaternion with w >= 0 of a rotation matrix."""
    r = np.asarray(rotation, dtype=np.float64)
    tr = np.trace(r)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    qa = np.asarray(q, dtype=np.float64)
    qa /= np.linalg.norm(qa)
    return qa if qa[0] >= 0 else -qa


def rotation_from_rpy(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """R = Rz(yaw) @ Ry(pitch) @ Rx(roll), right-handed, angles in radians."""
    cr, sr = np.cos(roll_rad), np.sin(roll_rad)
    cp, sp = np.cos(pitch_rad), np.sin(pitch_rad)
    cy, sy = np.cos(yaw_rad), np.sin(yaw_rad)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


@dataclass(frozen=True, eq=False)
class SE3:
    """A rigid transform ``p_target = rotation @ p_src + translation`` (metres)."""

    rotation: np.ndarray
    translation: np.ndarray

    def __post_init__(self) -> None:
        r = np.array(self.rotation, dtype=np.float64)
        t = np.array(self.translation, dtype=np.float64).reshape(-1)
        if r.shape != (3, 3) or t.shape != (3,):
            raise GeometryError(f"SE3 needs a 3x3 rotation and a 3-vector, got {r.shape} and {t.shape}")
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(t))):
            raise GeometryError("SE3 rotation or translation is not finite")
        if np.abs(r @ r.T - np.eye(3)).max() > _ORTHO_TOL or np.linalg.det(r) < 0:
            raise GeometryError(f"not a rotation matrix (R R^T != I or det < 0): {r.tolist()}")
        r.setflags(write=False)
        t.setflags(write=False)
        object.__setattr__(self, "rotation", r)
        object.__setattr__(self, "translation", t)

    @classmethod
    def _trusted(cls, rotation: np.ndarray, translation: np.ndarray) -> "SE3":
        """An SE3 from parts known to be valid (products and inverses of valid transforms)."""
        obj = object.__new__(cls)
        r, t = np.asarray(rotation, dtype=np.float64), np.asarray(translation, dtype=np.float64)
        r.setflags(write=False)
        t.setflags(write=False)
        object.__setattr__(obj, "rotation", r)
        object.__setattr__(obj, "translation", t)
        return obj

    @classmethod
    def identity(cls) -> "SE3":
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_matrix(cls, matrix: np.ndarray) -> "SE3":
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape != (4, 4):
            raise GeometryError(f"expected a 4x4 matrix, got {m.shape}")
        if not np.all(np.isfinite(m)) or np.abs(m[3] - [0, 0, 0, 1]).max() > 1e-9:
            raise GeometryError(f"not a homogeneous rigid transform: last row {m[3].tolist()}")
        return cls(m[:3, :3], m[:3, 3])

    @classmethod
    def from_quat_wxyz(cls, q_wxyz: Sequence[float], translation_m: Sequence[float]) -> "SE3":
        # the rotation of a normalised quaternion is orthonormal by construction: only the translation is
        # checked here (the orthonormality test of __post_init__ was ~40 us of each frame's two poses)
        t = np.array(translation_m, dtype=np.float64).reshape(-1)
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise GeometryError(f"SE3 translation must be 3 finite numbers, got {np.asarray(translation_m).tolist()}")
        return cls._trusted(quat_wxyz_to_rotation(q_wxyz), t)

    @property
    def matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.translation
        return m

    def inverse(self) -> "SE3":
        r_t = self.rotation.T
        return SE3._trusted(r_t.copy(), -r_t @ self.translation)

    def compose(self, right: "SE3") -> "SE3":
        """``self ∘ right``: with self = a_SE3_b and right = b_SE3_c, returns a_SE3_c."""
        return SE3._trusted(self.rotation @ right.rotation, self.rotation @ right.translation + self.translation)

    def transform_points(self, points_src: np.ndarray) -> np.ndarray:
        """Map an (N, 3) array of points from ``src`` to ``target``."""
        p = np.asarray(points_src, dtype=np.float64)
        if p.ndim == 1:
            return self.rotation @ p + self.translation
        return p @ self.rotation.T + self.translation

    def quat_wxyz(self) -> np.ndarray:
        return rotation_to_quat_wxyz(self.rotation)

    def allclose(self, other: "SE3", atol: float = 1e-9) -> bool:
        return bool(np.allclose(self.matrix, other.matrix, atol=atol))

    def __repr__(self) -> str:  # compact, for error messages
        return f"SE3(t={np.round(self.translation, 4).tolist()}, q_wxyz={np.round(self.quat_wxyz(), 5).tolist()})"
