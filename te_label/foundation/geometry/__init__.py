"""Rigid transforms and camera models, named by their frames (``target_SE3_src``).

This package imports nothing else of te_label.
"""

from te_label.foundation.geometry.camera import PinholeCamera
from te_label.foundation.geometry.se3 import SE3, GeometryError, quat_wxyz_to_rotation

__all__ = ["SE3", "GeometryError", "PinholeCamera", "quat_wxyz_to_rotation"]
