# A dataset without TE boxes: a YOLO detector labels the front camera, then depth + LiDAR lift
# the boxes. Set detect.model to your weights (te-label train-detector
# writes OUT/model.pt); left null it is the built-in te-label-sample, which only knows te-label's
# generated sample. The same `detect:` section drives `te-label detect --pipeline`.
#   te-label detect --pipeline pipelines/detect.yaml --dataroot DATA/nuscenes --model model.pt --out boxes.jsonl
#   te-label lift --dataroot DATA/nuscenes --boxes boxes.jsonl --out runs/det
dataset: nuscenes
version: null
cameras: [CAM_FRONT]
box_source: detector
stages: [detect, lift]
detect:
  model: null            # Ultralytics weights (.pt) on disk (nothing is downloaded); null: te-label-sample
  imgsz: null            # null: the model card's size (beside the weights), else 1280 (tiny lights want a large input)
  conf: 0.25
  iou: 0.6
  max_det: 100
  device: cpu            # cpu | cuda | cuda:N | auto
  tta_scales: null       # e.g. [0.7, 1.0, 1.4]: the method's multi-scale TTA (no flip), fused below
  tta_fusion: wbf        # wbf (weighted box fusion) | nms
  tta_iou: 0.55
  batch: null            # images per model call; null: 1 on CPU, 16 on CUDA
  decode_workers: null   # threads decoding images ahead of the model (te-label detect); null: 1 on CPU, 4 on CUDA
  tile: null             # e.g. 640: tiled inference, windows of this side at native resolution, fused with the image
  tile_overlap: null     # px shared by neighbouring windows; null: tile / 4
  tile_zoom: null        # window input = tile * zoom px; null: 1 (native resolution)
  threshold: null        # card: each class's score threshold from the model card (te-label calibrate-detect)
depth:
  backend: size-prior
fusion:
  method: robust
  # the detector's box-centre error (share of the box's long side, 1 sigma) widens the 90% bounds, which were fitted
  # on annotated boxes; 0.03: te-label-sample on its in-style held-out set (te-label eval-detect prints it for yours)
  box_center_sigma_rel: 0.03
frames_per_shard: 500
