"""Passes over a finished run folder: multi-frame aggregation (``aggregate``), topology after the
fact (``topology``), corrupted copies for robustness studies (``corrupt``) and every table's schema
(``schemas``). May import ``pipeline`` (its config and run folder) and everything below.
"""
