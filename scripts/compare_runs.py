#!/usr/bin/env python3
"""Compare the Parquet tables of two run folders by content: same files, same schema, same rows.

Used to show that a change which should not alter behaviour (a refactor) leaves the labels as they
were: label the same input before and after, then

    python scripts/compare_runs.py RUN_BEFORE RUN_AFTER

File metadata that names the software (``te_label.version``) is ignored; the schema (fields,
types, nullability) and every row must be equal, and so must the config hash. Exit 0 when equal,
1 with the differences listed otherwise.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pyarrow.parquet as pq

IGNORED_META = {b"te_label.version"}


def tables(run: Path) -> dict[str, Path]:
    return {str(p.relative_to(run)): p for p in sorted(run.rglob("*.parquet"))}


def compare(a: Path, b: Path) -> list[str]:
    ta, tb = tables(a), tables(b)
    diffs = [f"only in {a}: {k}" for k in sorted(set(ta) - set(tb))]
    diffs += [f"only in {b}: {k}" for k in sorted(set(tb) - set(ta))]
    for name in sorted(set(ta) & set(tb)):
        x, y = pq.read_table(ta[name]), pq.read_table(tb[name])
        if not x.schema.remove_metadata().equals(y.schema.remove_metadata()):
            diffs.append(f"{name}: schemas differ:\n{x.schema.remove_metadata()}\n---\n{y.schema.remove_metadata()}")
            continue
        mx = {k: v for k, v in (x.schema.metadata or {}).items() if k not in IGNORED_META}
        my = {k: v for k, v in (y.schema.metadata or {}).items() if k not in IGNORED_META}
        if mx.get(b"te_label.config_hash") != my.get(b"te_label.config_hash"):
            diffs.append(f"{name}: config hash {mx.get(b'te_label.config_hash')} != {my.get(b'te_label.config_hash')}")
        if x.num_rows != y.num_rows:
            diffs.append(f"{name}: {x.num_rows} rows != {y.num_rows}")
        elif x.to_pylist() != y.to_pylist():
            rows = [i for i, (r, s) in enumerate(zip(x.to_pylist(), y.to_pylist())) if r != s]
            diffs.append(f"{name}: {len(rows)} row(s) differ, first at {rows[0]}")
    return diffs


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__.strip().splitlines()[0], file=sys.stderr)
        print("usage: compare_runs.py RUN_A RUN_B", file=sys.stderr)
        return 2
    a, b = Path(argv[0]), Path(argv[1])
    diffs = compare(a, b)
    n = len(tables(a))
    if diffs:
        print("\n".join(diffs))
        return 1
    print(f"equal: {n} table(s) in {a} and {b}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
