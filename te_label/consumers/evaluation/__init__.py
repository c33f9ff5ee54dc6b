"""Label-quality evaluation against ground truth: 3D centers (``lift3d``), depth (``depth``),
detection (``detect``: COCO mAP, DET_t) and aggregated positions (``aggregate``)."""
