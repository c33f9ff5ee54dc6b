"""scripts/bad_tracks.py joins a run to its truth as eval-3d does: by te_id, else by 2D box (a detector's elements)."""

import importlib.util
import re
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

REPO = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location("bad_tracks", REPO / "scripts" / "bad_tracks.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _observations_over(capsys, *argv) -> int:
    assert _script().main([str(a) for a in argv]) == 0
    found = re.search(r"(\d+) observation\(s\) over", capsys.readouterr().out)
    assert found, "no summary line"
    return int(found.group(1))


def test_elements_whose_te_id_the_truth_does_not_know_are_joined_by_box(sample20, sample20_run, tmp_path, capsys):
    run, _ = sample20_run
    truth = pq.read_table(sample20 / "truth.parquet")
    by_id = _observations_over(capsys, run, sample20 / "truth.parquet", "--threshold-m", "0", "--all")
    assert by_id > 100  # threshold 0: every joined observation of every track is listed
    # the same truth with te_ids the run does not know (as for a detector's CAM_FRONT:3): only the boxes join
    renamed = truth.set_column(truth.schema.get_field_index("te_id"), "te_id", pa.array([f"x{i}" for i in range(len(truth))]))
    pq.write_table(renamed, tmp_path / "renamed.parquet")
    assert _observations_over(capsys, run, tmp_path / "renamed.parquet", "--threshold-m", "0", "--all") == by_id
