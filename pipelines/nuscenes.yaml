# nuScenes with OpenLane-V2 subset_B 2D TE boxes (annotated in CAM_FRONT: no detector needed).
# Every option here can be given on the command line, which wins:
#   te-label run --pipeline pipelines/nuscenes.yaml --dataroot DATA/nuscenes --openlanev2 DATA/openlanev2 --out runs/nus
dataset: nuscenes
version: null            # the only v1.0-* folder in the dataroot, or e.g. v1.0-trainval
cameras: [CAM_FRONT]     # OpenLane-V2 TEs are annotated in CAM_FRONT only
box_source: openlanev2   # or: boxes (with boxes: FILE) to lift any detector's output
stages: [lift]
depth:
  backend: size-prior    # z = f * L / l_px; networks come with the depth stage
  light_long_side_m: 0.90
  sign_long_side_m: 0.75
fusion:
  method: robust         # surfaces scored by reference, size, place, count (reference: the method's 20% rule)
  tolerance_rel: 0.2     # accept LiDAR within max(tolerance_abs_m, tolerance_rel * reference)
  tolerance_abs_m: 1.0
  band_m: 0.5            # median of the points within band_m of the closest one
  min_depth_m: 1.0       # ignore LiDAR points closer than this to the camera
frames_per_shard: 500
# BEV heatmap targets read by te_label.consumers.planner (not part of the shards). Ego frame: x forward
# (longitudinal), y left (lateral), metres; the nuScenes grid of the planners
# trained with these targets (lateral [-15, 15] m, longitudinal [0, 30] m), 0.5 m cells (60 x 60).
bev:
  lateral_range_m: [-15.0, 15.0]
  longitudinal_range_m: [0.0, 30.0]
  resolution_m: 0.5
  radius_cells: 2        # CenterNet-style Gaussian, peak 1 at the center cell
  channels: per-class    # or grouped: unknown/red/green/yellow lights + one sign channel; or kind
