# nuScenes with OpenLane-V2 subset_B 2D TE boxes (REFERENCE section 3: no detector needed).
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
  method: reference      # LiDAR depth closest to the monocular reference, else the reference
  tolerance_rel: 0.2     # accept LiDAR within max(tolerance_abs_m, tolerance_rel * reference)
  tolerance_abs_m: 1.0
  band_m: 0.5            # median of the points within band_m of the closest one
  min_depth_m: 1.0       # ignore LiDAR points closer than this to the camera
frames_per_shard: 500
