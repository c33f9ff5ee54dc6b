"""What reads a run folder: the planner training API (``planner``), statistics and inspection
(``stats``), rendering and reports (``render``, ``report``), and evaluation against ground truth
(``evaluation``: 3D, depth, detection, aggregation). Never imports the pipeline runner.
"""
