"""Planner-side reading: shards into per-frame arrays (filters, columns), the torch Dataset and DataLoader."""

import shutil
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import need
from consume_common import labelled_sample20

from te_label.consumers.planner import bev_grid, read_te_arrays
from te_label.io.shards.reader import read_table, shard_files


@pytest.fixture(scope="module")
def run_dir(sample20, tmp_path_factory):
    return labelled_sample20(sample20, tmp_path_factory)


def _rows(run_dir):
    return read_table(run_dir).to_pylist()


def test_arrays_equal_the_shard_rows(run_dir):
    rows = [r for r in _rows(run_dir) if r["status"] == "ok"]
    frames = read_te_arrays(
        run_dir,
        te_fields=("te_id", "box", "center_lidar_m", "lidar_depth_m", "num_lidar_points"),
        frame_columns=("world_SE3_ego",),
    )
    assert [f.key.frame_token for f in frames] == [r["frame_token"] for r in rows]  # only ok frames, shard order
    for f, r in zip(frames, rows):
        assert f.status == "ok" and f.key.scene == r["scene"] and f.key.timestamp_us == r["timestamp_us"]
        assert f.columns["world_SE3_ego"] == r["world_SE3_ego"]
        assert f.num_tes == r["num_tes"] == len(f.tes["te_id"])
        assert f.centers_ego_m.shape == (r["num_tes"], 3) and f.centers_ego_m.dtype == np.float64
        np.testing.assert_array_equal(f.centers_ego_m, np.array([t["center_ego_m"] for t in r["tes"]]).reshape(-1, 3))
        np.testing.assert_array_equal(
            f.tes["box"],
            np.array([[t["box"][k] for k in ("x_min_px", "y_min_px", "x_max_px", "y_max_px")] for t in r["tes"]]).reshape(-1, 4),
        )
        assert f.class_ids.tolist() == [t["class_id"] for t in r["tes"]] and f.class_ids.dtype == np.int64
        assert f.depth_sources.tolist() == [t["depth_source"] for t in r["tes"]]
        lidar = [t["center_lidar_m"] for t in r["tes"]]
        assert all((l is None) == bool(np.isnan(a).all()) for l, a in zip(lidar, f.tes["center_lidar_m"]))
    every = read_te_arrays(shard_files(run_dir), statuses=None)  # a list of files; every status
    assert len(every) == 20 and sum(f.status == "no_annotation" for f in every) == 2


def test_filters_select_what_they_say(run_dir):
    flat = [t for r in _rows(run_dir) if r["status"] == "ok" for t in r["tes"]]
    reds = read_te_arrays(run_dir, classes=["red", 2])
    assert sum(f.num_tes for f in reds) == sum(t["class_id"] in (1, 2) for t in flat) > 0
    assert all(set(f.class_ids.tolist()) <= {1, 2} for f in reds)
    lidar = read_te_arrays(run_dir, depth_sources={"lidar"}, min_score=0.5)
    assert sum(f.num_tes for f in lidar) == sum(t["depth_source"] == "lidar" and t["score"] >= 0.5 for t in flat)
    near = read_te_arrays(run_dir, distance_range_m=(0.0, 30.0))
    expect = sum(np.hypot(*t["center_ego_m"][:2]) <= 30.0 for t in flat)
    assert sum(f.num_tes for f in near) == expect and 0 < expect < len(flat)
    assert len(near) == len(read_te_arrays(run_dir))  # frames stay, their TE lists shrink
    with pytest.raises(Exception, match="not in the shard"):
        read_te_arrays(run_dir, te_fields=("no_such_field",))


def test_dataloader_batches_of_4_with_2_workers(run_dir):
    need("torch", extra="models")
    import torch
    from torch.utils.data import DataLoader

    from te_label.consumers.planner import TEDataset, collate_tes

    ds = TEDataset(run_dir)
    assert len(ds) == 18  # the ok frames
    grid = bev_grid(run_dir)
    assert ds.grid == grid and grid.shape == (13, 60, 60)
    loader = DataLoader(ds, batch_size=4, num_workers=2, collate_fn=collate_tes, shuffle=False)
    batches = list(loader)
    assert [b["heatmap"].shape[0] for b in batches] == [4, 4, 4, 4, 2]
    tokens = [t for b in batches for t in b["frame_token"]]
    assert tokens == [f.key.frame_token for f in ds.frames]
    for b, start in zip(batches, range(0, 18, 4)):
        frames = ds.frames[start : start + 4]
        n = max(f.num_tes for f in frames)
        bsz = len(frames)
        assert b["heatmap"].shape == (bsz, 13, 60, 60) and b["heatmap"].dtype == torch.float32
        assert b["centers_ego_m"].shape == (bsz, n, 3) and b["class_ids"].shape == (bsz, n) and b["scores"].shape == (bsz, n)
        assert b["te_mask"].sum().item() == sum(f.num_tes for f in frames)
        assert (b["class_ids"][~b["te_mask"]] == -1).all()
        for k, f in enumerate(frames):
            np.testing.assert_allclose(b["centers_ego_m"][k, : f.num_tes].numpy(), f.centers_ego_m, rtol=1e-6)
            inside = grid.targets(f.centers_ego_m, f.class_ids).drawn
            assert b["in_grid"][k, : f.num_tes].numpy().tolist() == inside.tolist()
            if inside.any():
                assert b["heatmap"][k].max().item() == 1.0
            else:
                assert b["heatmap"][k].max().item() == 0.0
        assert b["topology_embedding"] is None and b["topology_sentence"] == [None] * bsz
        assert b["key"][0]["dataset"] == "nuscenes"


def test_topology_table_is_joined_when_present(run_dir, tmp_path):
    need("torch", extra="models")  # TEDataset is a torch Dataset
    from te_label.consumers.planner import TEDataset, collate_tes

    run = tmp_path / "run"
    shutil.copytree(run_dir, run)
    frames = read_te_arrays(run)
    with_topo = [f.key.frame_token for f in frames[:3]]
    emb = pa.array([[float(i), 1.0, 2.0, 3.0] for i in range(3)], pa.list_(pa.float32(), 4))
    (run / "topology").mkdir()
    pq.write_table(
        pa.table({"frame_token": with_topo, "sentence": [f"There are {i} things." for i in range(3)], "embedding": emb}),
        run / "topology" / "part-0.parquet",
    )
    ds = TEDataset(run)
    item = ds[1]
    assert item["topology_sentence"] == "There are 1 things." and item["topology_embedding"].tolist() == [1.0, 1.0, 2.0, 3.0]
    assert ds[5]["topology_sentence"] is None and ds[5]["topology_embedding"] is None
    batch = collate_tes([ds[0], ds[5], ds[2]])
    assert batch["topology_embedding"].shape == (3, 4) and batch["topology_mask"].tolist() == [True, False, True]
    assert batch["topology_embedding"][1].abs().sum().item() == 0 and batch["topology_embedding"][2, 0].item() == 2.0
    # a topology table without the embedding column still joins its sentences
    pq.write_table(pa.table({"frame_token": with_topo, "sentence": ["a", "b", "c"]}), run / "topology" / "part-0.parquet")
    ds = TEDataset(run)
    assert ds[0]["topology_sentence"] == "a" and ds[0]["topology_embedding"] is None


def test_planner_imports_without_torch_or_the_cli():
    code = (
        "import sys, te_label.consumers.planner as p; p.read_te_arrays; p.bev_grid; "
        "assert 'torch' not in sys.modules and 'typer' not in sys.modules, sorted(m for m in sys.modules if m in ('torch', 'typer'))"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
