# Bench2Drive (CARLA) routes: <dataroot>/<route>/anno/%05d.json.gz, camera/rgb_front/, lidar/*.laz.
# The native 3D lights are projected into CAM_FRONT as a boxes file, lifted with LiDAR and depth
# like any detector's boxes, and compared against the native centres:
#
#   te-label bench2drive-boxes DATA/bench2drive/v1 --out runs/b2d_native        # boxes.jsonl + truth.parquet
#   te-label run --pipeline pipelines/bench2drive.yaml --dataroot DATA/bench2drive/v1 \
#       --boxes runs/b2d_native/boxes.jsonl --out runs/b2d
#   te-label eval-3d runs/b2d --truth runs/b2d_native/truth.parquet
#
# The topo stage uses what the per-frame files give: the ego's lane (road/section/lane id) and the
# lights and signs that affect the ego; Bench2Drive ships no lane geometry or graph per frame.
dataset: bench2drive
cameras: [CAM_FRONT]     # any of CAM_FRONT CAM_FRONT_LEFT CAM_FRONT_RIGHT CAM_BACK CAM_BACK_LEFT CAM_BACK_RIGHT
box_source: boxes
boxes: null              # the boxes file of te-label bench2drive-boxes (or any detector's)
stages: [lift, topo]
depth:
  backend: size-prior
  light_long_side_m: 0.90
  sign_long_side_m: 0.75
fusion:
  method: robust
  tolerance_rel: 0.2
  tolerance_abs_m: 1.0
  band_m: 0.5
  min_depth_m: 1.0
frames_per_shard: 500
