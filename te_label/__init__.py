"""te-label: offline 3D traffic-element labels for driving datasets.

Packages by role, lowest first (each imports only the ones before it; enforced by import-linter,
see pyproject.toml): ``foundation`` (geometry, records, errors) -> ``io`` (datasets, shards) ->
``stages`` (detect, depth, lift, topo) -> ``pipeline`` (config, runner) -> ``runs`` (post-passes)
-> ``consumers`` | ``sample`` -> ``training`` -> ``cli``.

``__version__`` below is the package's one version source (pyproject.toml reads it).
"""

__version__ = "0.1.0"
