"""Input and output: dataset adapters (``datasets``) and the shard files (``shards``).

Adapters turn each dataset's conventions into the one internal form (``Frame``) before data leaves
them. May import ``foundation`` only.
"""
