"""Built-in synthetic sample: a nuScenes v1.0 dataroot, OpenLane-V2 TE annotations and exact truth.

``generate_sample(out_dir, frames=20, seed=0, frames_per_scene=10)`` lays out straight-road
scenes with traffic lights, road signs, buildings, trees and vans, renders CAM_FRONT through the
real nuScenes calibration, simulates LIDAR_TOP sweeps by ray casting, and writes

- ``out_dir/nuscenes/`` (tables in ``v1.0-mini/``, files in ``samples/``),
- ``out_dir/openlanev2/train/<segment_id>/...`` (per-frame info JSON with TE boxes, lane
  centerlines, LCLC and LCTE, and an image copy),
- ``out_dir/truth.parquet`` (one row per annotated TE per frame, ``TRUTH_SCHEMA``).

``realism``: ``realistic`` (the default; ``realism``: real element sizes, poles, walls close
behind, occluders, box jitter) or ``easy`` (every element at the size prior's size).

Modules: ``sensors`` (calibration, beam pattern), ``world`` (primitives, layout, ego motion),
``raycast``, ``render`` (PIL painter's renderer), ``glyphs`` (sign faces), ``lidar``,
``annotate`` (boxes and truth), ``realism`` (the realistic setting), ``lanes`` (centerlines,
intersections, LCLC, LCTE), ``writer`` (nuScenes / OpenLane-V2 / Parquet), ``generate``.
"""

from te_label.sample.generate import SampleExistsError, SampleOptionError, SampleSummary, generate_sample
from te_label.sample.writer import NUSCENES_VERSION, TRUTH_SCHEMA, load_truth

__all__ = [
    "generate_sample",
    "SampleSummary",
    "SampleExistsError",
    "SampleOptionError",
    "load_truth",
    "TRUTH_SCHEMA",
    "NUSCENES_VERSION",
]
