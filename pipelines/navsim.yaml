# NAVSIM / OpenScene: no TE boxes ship with it, so the detector labels the
# front camera, then depth + the merged LiDAR lift the boxes; no topology. The NAVSIM
# traffic_lights field (lane_connector_id, is_red) is written as-is to OUT/navsim/ (stage navsim-meta).
#
#   te-label run --pipeline pipelines/navsim.yaml --dataroot DATA/openscene --dataset-version trainval --out runs/navsim
#       (with detect.model below set to your weights)
#   te-label run --pipeline pipelines/navsim.yaml --dataroot DATA/openscene --boxes my_boxes.jsonl \
#       --out runs/mine              # lift your own boxes (camera: CAM_F0 in each row); the detect stage is dropped
#
# The dataroot holds navsim_logs/<split>/*.pkl and sensor_blobs/<split>/. Cameras are placed with
# cams[C].sensor2lidar_* (camera -> ego, as NAVSIM does; lidar2ego is only checked) and their lens
# distortion is applied. Pickles are loaded only
# from there (they execute code when loaded). Select logs with --log NAME (repeatable; key `logs`)
# and frames with --tokens FILE (one token per line; key `tokens`: a list or the file's path); the
# selections AND. `scenes` entries match log names, scene names/tokens and frame tokens.
dataset: navsim
version: null            # the split folder under navsim_logs/ (mini, trainval, test, ...); null: the only one present
cameras: [CAM_F0]        # any of CAM_F0 CAM_L0 CAM_L1 CAM_L2 CAM_R0 CAM_R1 CAM_R2 CAM_B0
box_source: detector
stages: [detect, lift, navsim-meta]
detect:
  model: null            # a weights file you trained (e.g. te-label train-detector), or a model yaml (random weights)
  imgsz: 1280            # tiny, distant lights want a large input
  conf: 0.25
depth:
  backend: size-prior    # or depth-anything / unidepth with --depth-model
fusion:
  method: robust
  tolerance_rel: 0.2
  tolerance_abs_m: 1.0
  band_m: 0.5
  min_depth_m: 1.0
# BEV heatmap targets read by te_label.consumers.planner (not part of the shards). Ego frame, rear-axle
# origin: x forward (longitudinal), y left (lateral). 0.25 m cells: 128 x 256 (TransFuser/LTF's grid).
bev:
  lateral_range_m: [-32.0, 32.0]
  longitudinal_range_m: [0.0, 32.0]
  resolution_m: 0.25
  radius_cells: 2
  channels: per-class    # or grouped: unknown/red/green/yellow lights + one sign channel
frames_per_shard: 500
