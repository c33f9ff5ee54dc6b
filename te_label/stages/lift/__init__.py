"""Fuse LiDAR and monocular depth per box and back-project box centers to 3D."""

from te_label.stages.lift.fuse import (
    FUSION_METHODS,
    FusedDepth,
    FusionParams,
    fuse_lidar_cluster,
    fuse_lidar_median,
    fuse_mono,
    fuse_reference,
)
from te_label.stages.lift.lifter import lift_frame
from te_label.stages.lift.project import ProjectedPoints, frustum_cull, project_to_camera

__all__ = [
    "FUSION_METHODS",
    "FusedDepth",
    "FusionParams",
    "fuse_reference",
    "fuse_lidar_cluster",
    "fuse_lidar_median",
    "fuse_mono",
    "lift_frame",
    "ProjectedPoints",
    "frustum_cull",
    "project_to_camera",
]
