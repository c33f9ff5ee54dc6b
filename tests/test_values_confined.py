"""``confined``: a sensor file named by a table must stay inside the dataroot (folders resolved once, files each time)."""

from __future__ import annotations

from pathlib import Path

import pytest

from te_label.foundation.errors import FrameError
from te_label.io.datasets.values import confined


def test_confined_accepts_files_inside_and_refuses_every_way_out(tmp_path: Path):
    root = tmp_path / "root"
    (root / "samples" / "CAM").mkdir(parents=True)
    (root / "samples" / "CAM" / "a.jpg").write_bytes(b"x")
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "b.jpg").write_bytes(b"y")
    (root / "inner_link").symlink_to(root / "samples")  # a link that stays inside
    table = root / "sample_data.json"
    assert confined(root, "samples/CAM/a.jpg", "f", table, "row") == root / "samples" / "CAM" / "a.jpg"
    assert confined(root, "inner_link/CAM/a.jpg", "f", table, "row") == root / "inner_link" / "CAM" / "a.jpg"
    # the folder was resolved (and cached) above; a file in it that links out is still refused
    (root / "samples" / "CAM" / "c.jpg").symlink_to(outside / "b.jpg")
    (root / "out_dir").symlink_to(outside)
    for bad in ("samples/CAM/c.jpg", "out_dir/b.jpg", "../outside/b.jpg", "samples/../../outside/b.jpg", "samples/CAM/../../.."):
        with pytest.raises(FrameError, match="resolves outside the dataroot"):
            confined(root, bad, "f", table, "row")
    with pytest.raises(FrameError, match="relative path"):
        confined(root, "", "f", table, "row")
    with pytest.raises(FrameError, match="outside the dataroot"):
        confined(root, str(outside / "b.jpg"), "f", table, "row")
