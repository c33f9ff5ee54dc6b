"""Per-frame stages, run inside the labelling workers: box sources and the detector (``detect``),
reference depth (``depth``), the LiDAR depth selection and back-projection (``lift``), and the lane
graph / topology component (``topo``). May import ``io`` and ``foundation``.
"""
