# OpenLane-V2 on its own (subset_A or subset_B layout: <dataroot>/<split>/<segment>/info/<timestamp>.json),
# no nuScenes tables and no LiDAR: the lift uses the monocular reference only (every element says
# depth_source: mono). The TE boxes come from the same info files; the topo stage writes the lane
# graph, the ego-centric subgraph, the method's sentence and its embedding to OUT/topology/.
#
#   te-label run --pipeline pipelines/openlanev2.yaml --dataroot DATA/OpenLane-V2 --openlanev2 DATA/OpenLane-V2 --out runs/olv2
#   te-label topo runs/olv2 --encoder none        # or redo the topology afterwards with other options
#
# The box source joins frames by the front camera's timestamp and source_id: that works for
# subset_B; subset_A's nanosecond timestamps do not join yet (its frames come out no_annotation).
dataset: openlanev2
version: null            # a split folder to select (train, val, test); null: all
cameras: [CAM_FRONT]     # the front camera of either subset (subset_A: ring_front_center)
box_source: openlanev2
stages: [lift, topo]
depth:
  backend: size-prior    # a dense network (--depth-backend depth-anything --depth-model DIR) is the better reference here
  light_long_side_m: 0.90
  sign_long_side_m: 0.75
fusion:
  method: robust         # with no LiDAR this is the reference depth (with its 90% bound)
frames_per_shard: 500
