"""A plain boxes file, so that any detector's output can be lifted.

Formats: JSON lines (``.jsonl``), a JSON list (``.json``) or Parquet (``.parquet``); one row per
box with ``frame_token``, ``camera`` (default CAM_FRONT), ``x_min, y_min, x_max, y_max`` (pixels),
``class_id`` (0-12) or ``class_name``, optional ``score`` (default 1.0), ``te_id`` and ``kind``
(``traffic_light`` or ``road_sign``: the element's kind where it is known apart from its class, e.g.
an OpenLane-V2 ``category``; the lift then uses that kind's size prior and depth rules; absent or null:
the class's kind, so class 0 ``unknown`` is a light). ``te-label detect`` writes no ``kind``: a
detector only knows the class.
A row whose box fields are null marks a frame that was looked at and has no TE. Frames with no
row at all are "no annotation". A row with a non-empty ``error`` (``te-label detect`` writes one
when a frame's image is missing or cannot be decoded) marks a frame that could not be looked at:
lifting it gives that frame an ``error`` row naming the frame, the error and this file.

``BoxesWriter`` writes this format incrementally (what ``te-label detect`` emits).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Optional

from te_label.foundation.errors import ConfigError, DatasetError, FrameError
from te_label.foundation.records import KINDS, Box2D, Detection2D, Frame, UnknownClassError, te_class, te_class_by_name
from te_label.stages.detect import validated

BOX_FIELDS = ("x_min", "y_min", "x_max", "y_max")
COLUMNS = ("frame_token", "camera", *BOX_FIELDS, "class_id", "class_name", "score", "te_id", "error")
FORMATS = (".jsonl", ".ndjson", ".json", ".parquet")


def read_rows(path: Path) -> list[dict]:
    suffix = path.suffix.lower()
    try:
        if suffix == ".parquet":
            import pyarrow.parquet as pq

            return pq.read_table(path).to_pylist()
        if suffix == ".json":
            rows = json.loads(path.read_text())
            if not isinstance(rows, list):
                raise DatasetError(f"boxes file {path} must hold a JSON list of rows")
            return rows
        if suffix in (".jsonl", ".ndjson"):
            text = path.read_text()  # universal newlines, as iterating the open file splits them
            numbered = [(n, line.strip()) for n, line in enumerate(text.split("\n"), 1)]
            lines = [line for _, line in numbered if line]
            # One parse of all the lines as a JSON list (15k rows: 0.05 s against 0.16 s line by line), accepted only
            # when every line is one object: each starts with "{" and ends with "}" and the list has one dict per
            # line. Anything else is parsed line by line, which names the first line that is not JSON.
            if all(line[0] == "{" and line[-1] == "}" for line in lines):
                try:
                    rows = json.loads("[" + ",".join(lines) + "]")
                except ValueError:
                    rows = None
                if rows is not None and len(rows) == len(lines) and all(type(r) is dict for r in rows):
                    return rows
            rows = []
            for line_no, line in numbered:
                if line:
                    try:
                        rows.append(json.loads(line))
                    except ValueError as exc:
                        raise DatasetError(f"boxes file {path} line {line_no}: not JSON ({exc})") from None
            return rows
    except OSError as exc:
        raise DatasetError(f"boxes file {path} cannot be read: {exc}") from None
    raise ConfigError(f"boxes file {path}: unknown format {suffix!r} (use .jsonl, .json or .parquet)")


def _as_int(value: object) -> object:
    """An integral class id as int; anything else unchanged (te_class then refuses it)."""
    try:
        as_float = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return value
    return int(as_float) if as_float.is_integer() else value


def is_missing(value: object) -> bool:
    """None or NaN: a missing value (pandas writes an empty cell of a number column as NaN)."""
    return value is None or (isinstance(value, float) and math.isnan(value))


def _is_number(value: object) -> bool:
    """An int or float that is not a bool (JSON ``true`` is not 1 px)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


class BoxesFile:
    name = "boxes"

    def __init__(self, path: str | Path, cameras: tuple[str, ...] = ("CAM_FRONT",), **_: object) -> None:
        self.path = Path(path).expanduser().resolve()
        if not self.path.is_file():
            raise DatasetError(f"boxes file does not exist: {self.path}")
        self.cameras = tuple(cameras)
        self._rows: dict[str, list[tuple[int, dict]]] = {}
        for i, row in enumerate(read_rows(self.path)):
            if not isinstance(row, dict) or "frame_token" not in row:
                raise DatasetError(f"boxes file {self.path} row {i + 1}: needs a frame_token ({row!r})")
            self._rows.setdefault(str(row["frame_token"]), []).append((i + 1, row))

    def boxes_for(self, frame: Frame) -> Optional[list[Detection2D]]:
        rows = self._rows.get(frame.key.frame_token)
        if rows is None:
            return None
        token = frame.key.frame_token
        for row_no, row in rows:
            error = row.get("error")
            if not is_missing(error) and str(error).strip():
                raise FrameError(token, f"row {row_no}: detection failed: {error}", self.path, "boxes")
        out, where = [], []
        for row_no, row in rows:
            vals = [row.get(k) for k in BOX_FIELDS]
            if all(is_missing(v) for v in vals):
                continue  # frame seen, no TE
            where_row = f"row {row_no}"
            bad = [k for k, v in zip(BOX_FIELDS, vals) if not _is_number(v)]
            if bad:  # true, "12" or null: never coerced to a pixel
                raise FrameError(token, f"{where_row}: {bad[0]} {row.get(bad[0])!r} is not a number", self.path, "boxes")
            box = Box2D(*(float(v) for v in vals))
            try:
                if row.get("class_id") is not None:
                    cls = te_class(_as_int(row["class_id"]))
                elif row.get("class_name") is not None:
                    cls = te_class_by_name(str(row["class_name"]))
                else:
                    raise FrameError(token, f"{where_row}: needs class_id or class_name", self.path, "boxes")
            except UnknownClassError as exc:
                raise FrameError(token, f"{where_row}: {exc}", self.path, "boxes") from None
            score = row.get("score")
            if score is not None and not (_is_number(score) and math.isfinite(score)):
                raise FrameError(token, f"{where_row}: score {score!r} is not a finite number", self.path, "boxes")
            te_id = row.get("te_id")
            kind = row.get("kind")
            if is_missing(kind):
                kind = None  # NaN: a missing value as pandas writes it (as for the box fields)
            if kind is not None and kind not in KINDS:
                raise FrameError(token, f"{where_row}: kind {kind!r} is not one of {', '.join(KINDS)}", self.path, "boxes")
            out.append(
                Detection2D(
                    camera=str(row.get("camera") or "CAM_FRONT"),
                    box=box,
                    class_id=cls.class_id,
                    score=1.0 if score is None else float(score),
                    te_id=None if te_id is None else str(te_id),
                    kind=kind,
                )
            )
            where.append(where_row)
        return validated(frame, out, self.path, where)


def _parquet_schema():
    import pyarrow as pa

    return pa.schema(
        [
            ("frame_token", pa.string()),
            ("camera", pa.string()),
            *[(k, pa.float64()) for k in BOX_FIELDS],
            ("class_id", pa.int64()),
            ("class_name", pa.string()),
            ("score", pa.float64()),
            ("te_id", pa.string()),
            ("error", pa.string()),
        ]
    )


def check_output(path: str | Path) -> Path:
    """The resolved output path of a boxes file, or ConfigError for an unknown format or a folder."""
    p = Path(path).expanduser().resolve()
    if p.suffix.lower() not in FORMATS:
        raise ConfigError(f"boxes output {p}: unknown format {p.suffix.lower()!r} (use .jsonl, .json or .parquet)")
    if p.is_dir():
        raise ConfigError(f"boxes output {p} is a folder; name a file (.jsonl, .json or .parquet)")
    return p


class BoxesWriter:
    """Writes boxes rows (``COLUMNS``) as they come to ``FILE.partial``, renamed to ``FILE`` on close.

    JSON lines are flushed per call; Parquet is written in row groups of ``row_group`` rows; a
    JSON list is streamed between its brackets. Memory holds at most one row group. When the
    writer is left by an exception the partial file stays (its name says so).
    """

    def __init__(self, path: str | Path, row_group: int = 4096) -> None:
        self.path = check_output(path)
        self.suffix = self.path.suffix.lower()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.partial = self.path.with_name(self.path.name + ".partial")
        self.rows_written = 0
        self._row_group = row_group
        self._buffer: list[dict] = []
        self._pq = None
        self._fh = None
        if self.suffix == ".parquet":
            import pyarrow.parquet as pq

            self._pq = pq.ParquetWriter(self.partial, _parquet_schema(), compression="zstd")
        else:
            self._fh = self.partial.open("w", encoding="utf-8")
            if self.suffix == ".json":
                self._fh.write("[\n")

    def write(self, rows: list[dict]) -> None:
        rows = [{k: r.get(k) for k in COLUMNS} for r in rows]
        if self._pq is not None:
            self._buffer.extend(rows)
            if len(self._buffer) >= self._row_group:
                self._flush_parquet()
        else:
            for r in rows:
                if self.suffix == ".json" and self.rows_written:
                    self._fh.write(",\n")
                self._fh.write(json.dumps(r))
                if self.suffix != ".json":
                    self._fh.write("\n")
                self.rows_written += 1
            self._fh.flush()
            return
        self.rows_written += len(rows)

    def _flush_parquet(self) -> None:
        import pyarrow as pa

        if self._buffer:
            self._pq.write_table(pa.Table.from_pylist(self._buffer, schema=_parquet_schema()))
            self._buffer = []

    def close(self) -> Path:
        if self._pq is not None:
            self._flush_parquet()
            self._pq.close()
            self._pq = None
        if self._fh is not None:
            if self.suffix == ".json":
                self._fh.write("\n]\n")
            self._fh.close()
            self._fh = None
        import os

        os.replace(self.partial, self.path)
        return self.path

    def __enter__(self) -> "BoxesWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            if self._pq is not None:
                self._flush_parquet()
                self._pq.close()
            if self._fh is not None:
                self._fh.close()
