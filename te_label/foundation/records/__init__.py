"""Typed records. Imports only ``te_label.foundation.geometry`` (and pyarrow for schema derivation)."""

from te_label.foundation.records.boxes import Box2D, BoxError, Detection2D
from te_label.foundation.records.classes import (
    KIND_OF_CATEGORY,
    KINDS,
    LIGHT,
    NUM_CLASSES,
    SIGN,
    TE_CLASSES,
    TEClass,
    UnknownClassError,
    te_class,
    te_class_by_name,
)
from te_label.foundation.records.frame import CameraView, Frame, FrameKey, LidarSweep
from te_label.foundation.records.te3d import (
    DEPTH_LIDAR,
    DEPTH_MONO,
    STATUS_ERROR,
    STATUS_NO_ANNOTATION,
    STATUS_OK,
    CameraRef,
    FrameRecord,
    TrafficElement3D,
    Vec3,
)

__all__ = [
    "Box2D",
    "BoxError",
    "Detection2D",
    "KIND_OF_CATEGORY",
    "KINDS",
    "LIGHT",
    "SIGN",
    "NUM_CLASSES",
    "TE_CLASSES",
    "TEClass",
    "UnknownClassError",
    "te_class",
    "te_class_by_name",
    "CameraView",
    "Frame",
    "FrameKey",
    "LidarSweep",
    "DEPTH_LIDAR",
    "DEPTH_MONO",
    "STATUS_ERROR",
    "STATUS_NO_ANNOTATION",
    "STATUS_OK",
    "CameraRef",
    "FrameRecord",
    "TrafficElement3D",
    "Vec3",
]
