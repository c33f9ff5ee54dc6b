"""End to end on the generated sample, through the CLI."""

import json
import re

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import need, run_cli

from te_label.consumers.evaluation.lift3d import evaluate
from te_label.io.shards.reader import read_frames, read_shard_metadata, read_table, shard_files


@pytest.fixture(scope="module")
def sample_run(sample20_run):
    return sample20_run  # conftest's session run: te-label run --pipeline pipelines/nuscenes.yaml, 8 frames per shard


def test_accuracy_on_the_sample(sample_run, sample20):
    out, _ = sample_run
    report = evaluate(out, sample20 / "truth.parquet")
    lidar = report["by_depth_source"]["lidar"]
    mono = report["by_depth_source"]["mono"]
    assert lidar["n"] >= 10 and mono["n"] >= 10, report
    assert lidar["median_error_m"] <= 0.3, report
    # Mono elements rest on the size prior, z = f L_prior / l_px: an element k times the prior's size
    # is put at 1/k of its depth. The realistic sample draws real head and sign sizes (k 0.8-1.8,
    # in the truth's size_ratio_to_prior), so the bound is the median of that spread, |1/k - 1|,
    # plus the prior's own 10% (box pixels); with k known the depth is good to that 10%.
    truth = {(t["frame_token"], t["te_id"]): t for t in pq.read_table(sample20 / "truth.parquet").to_pylist()}
    monos = [(te, truth[(r.frame_token, te.te_id)]) for r in read_frames(out) for te in r.tes if te.depth_source == "mono"]
    assert len(monos) == mono["n"]
    k = np.array([g["size_ratio_to_prior"] for _, g in monos])
    assert mono["median_rel_depth_error"] <= np.median(np.abs(1 / k - 1)) + 0.10, report
    sized = [abs(te.depth_m * q - g["depth_m"]) / g["depth_m"] for (te, g), q in zip(monos, k)]
    assert np.median(sized) <= 0.10, np.median(sized)
    assert report["unmatched_predictions"] == 0
    assert report["matched"] == report["truth_elements"]


def test_frames_statuses_and_partitioning(sample_run, sample20):
    out, proc = sample_run
    files = shard_files(out)
    assert len(files) == 3  # 20 frames, 8 per shard
    table = read_table(out)
    assert table.num_rows == 20 and len(set(table.column("frame_token").to_pylist())) == 20
    status = table.column("status").to_pylist()
    truth = pq.read_table(sample20 / "truth.parquet").to_pylist()
    no_json = {t["frame_token"] for t in truth if not t["in_openlanev2"]}
    rows = table.to_pylist()
    for row in rows:
        if row["frame_token"] in no_json:
            assert row["status"] == "no_annotation" and row["num_tes"] == 0
    assert status.count("no_annotation") >= 1 and status.count("error") == 0
    assert any(r["status"] == "ok" and r["num_tes"] == 0 for r in rows), "an annotated frame with no TE stays ok"
    meta = read_shard_metadata(files[0])
    assert set(meta) >= {"schema_version", "version", "config_hash", "shard_id"}
    run_json = json.loads((out / "run.json").read_text())
    assert run_json["totals"]["frames"] == 20 and run_json["config_hash"] == meta["config_hash"]
    assert set(run_json["timers"]) >= {"load", "boxes", "image", "lidar", "lift", "write"}
    assert re.search(r"^frames +20 ", proc.stdout, re.M)


def test_every_element_reprojects_onto_its_box_center(sample_run, sample20):
    from te_label.io.datasets.nuscenes import NuScenesAdapter

    out, _ = sample_run
    adapter = NuScenesAdapter(sample20 / "nuscenes")
    keys = {k.frame_token: k for k in adapter.frame_keys()}
    for row in read_table(out).to_pylist():
        if not row["tes"]:
            continue
        frame = adapter.load_frame(keys[row["frame_token"]])
        cam = frame.camera("CAM_FRONT").camera
        for te in row["tes"]:
            uv, _ = cam.project_cam(cam.ego_SE3_cam.inverse().transform_points(np.array(te["center_ego_m"])))
            b = te["box"]
            np.testing.assert_allclose(
                uv[0], [(b["x_min_px"] + b["x_max_px"]) / 2, (b["y_min_px"] + b["y_max_px"]) / 2], atol=1e-6
            )


def test_shards_read_with_pandas_polars_duckdb(sample_run):
    out, _ = sample_run
    files = [str(f) for f in shard_files(out)]
    need("duckdb", "pandas", "polars", extra="readers")
    import duckdb
    import pandas as pd
    import polars as pl

    n_tes = sum(r["num_tes"] for r in read_table(out).to_pylist())
    df = pd.concat(pd.read_parquet(f) for f in files)
    assert len(df) == 20 and int(df["num_tes"].sum()) == n_tes
    pdf = pl.read_parquet(files)
    assert pdf.height == 20 and pdf.explode("tes").drop_nulls("tes").height == n_tes
    con = duckdb.connect()
    got = con.execute(
        f"SELECT count(*) FROM (SELECT unnest(tes) AS te FROM read_parquet({files!r})) WHERE te.depth_source IN ('lidar','mono')"
    ).fetchone()[0]
    assert got == n_tes


def test_inspect_and_eval_cli(sample_run, sample20, tmp_path):
    out, _ = sample_run
    proc = run_cli("inspect", out, check=True)
    assert re.search(r"^frames +20 ", proc.stdout, re.M) and re.search(r"^depth source +TEs +share$", proc.stdout, re.M)
    js = json.loads(run_cli("inspect", out, "--json", check=True).stdout)
    assert js["frames"] == 20 and sum(js["tes_per_class"].values()) == js["tes"]
    proc = run_cli("eval-3d", out, "--truth", sample20 / "truth.parquet", "--json", tmp_path / "e.json", check=True)
    assert "depth_source=lidar" in proc.stdout
    assert json.loads((tmp_path / "e.json").read_text())["matched"] > 0
