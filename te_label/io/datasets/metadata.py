"""Keys of ``Frame.metadata`` that adapters fill and later stages read (the topology sources).

OpenLane-V2: the frame's info-file ``annotation`` object and the info file's path. Bench2Drive: the
annotated traffic elements and the ego lane id of the frame's anno file, and the frame's lane graph
from the town's HD map.
"""

META_OLV2_ANNOTATION = "openlanev2.annotation"
META_OLV2_INFO_PATH = "openlanev2.info_path"
META_B2D_TES = "bench2drive.traffic_elements"
META_B2D_EGO_LANE = "bench2drive.ego_lane_id"
META_B2D_MAP_GRAPH = "bench2drive.map_graph"  # a te_label.io.datasets.bench2drive_map.MapFrameGraph
