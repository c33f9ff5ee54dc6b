"""te-label: offline 3D traffic-element labels for driving datasets.

Flow: ``datasets/ -> records -> depth/ -> lift/ -> shards/`` chained by ``pipeline/``.
``geometry/`` imports nothing else of the package; ``records/`` imports only ``geometry/``.
"""

__version__ = "0.1.0"
