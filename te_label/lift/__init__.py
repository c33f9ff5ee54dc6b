"""Fuse LiDAR and monocular depth per box and back-project box centers to 3D."""

from te_label.lift.fuse import FusedDepth, FusionParams, fuse_reference
from te_label.lift.lifter import lift_frame
from te_label.lift.project import ProjectedPoints, project_to_camera

__all__ = ["FusedDepth", "FusionParams", "fuse_reference", "lift_frame", "ProjectedPoints", "project_to_camera"]
