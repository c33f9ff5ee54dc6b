"""Fusion variants (lidar-cluster, lidar-median, mono), the LiDAR-only backend, and the oracle-reference study."""

import json

import numpy as np
import pytest
import test_depth_support  # noqa: F401  (offline environment first)
from conftest import run_cli
from test_depth_support import element_errors, truth_rows

from te_label.consumers.evaluation.lift3d import evaluate
from te_label.io.shards.reader import read_frames
from te_label.pipeline import load_config
from te_label.runs.job import run_job
from te_label.stages.depth import BACKENDS
from te_label.stages.lift import FusionParams
from te_label.stages.lift.fuse import dbscan, dbscan_scipy, fuse_lidar_cluster, fuse_lidar_median, fuse_mono, fuse_reference

P = FusionParams()


def _cluster(center, n, rng, spread=0.1):
    return np.asarray(center, dtype=np.float64) + rng.normal(0, spread, (n, 3))


def test_lidar_median_and_mono():
    depths = np.array([12.0, 30.0, 30.2, 45.0, 45.5])
    f = fuse_lidar_median(depths, 28.0, P)
    assert (f.source, f.depth_m, f.num_support_points) == ("lidar", 30.2, 5)
    assert fuse_lidar_median(np.zeros(0), 28.0, P).source == "mono"
    assert fuse_lidar_median(np.zeros(0), None, P) is None  # no reference, no point: nothing to give
    m = fuse_mono(depths, 28.0, P)
    assert (m.source, m.depth_m, m.lidar_depth_m, m.num_support_points) == ("mono", 28.0, 30.0, 0)
    with pytest.raises(ValueError, match="reference"):
        fuse_reference(depths, None, P)


def test_lidar_cluster_takes_the_cluster_nearest_the_ego():
    rng = np.random.default_rng(0)
    tree = _cluster([1.0, -0.5, 12.0], 6, rng)  # a tree in front of the light
    light = _cluster([1.5, -2.0, 30.0], 9, rng)
    wall = _cluster([2.5, -3.0, 45.0], 15, rng, 0.2)
    pts = np.concatenate([light, wall, tree])
    f = fuse_lidar_cluster(pts[:, 2], 29.0, P, points_cam_m=pts)
    assert f.source == "lidar" and f.num_support_points == 6
    assert f.depth_m == pytest.approx(tree[:, 2].mean())  # the centroid's depth, even though the reference says 29 m
    g = fuse_lidar_cluster(np.concatenate([light, wall])[:, 2], 29.0, P, points_cam_m=np.concatenate([light, wall]))
    assert g.depth_m == pytest.approx(light[:, 2].mean()) and g.num_support_points == 9
    lone = np.array([[0.0, 0.0, 20.0], [5.0, 0.0, 40.0]])  # two isolated points: no cluster of >= 2
    assert fuse_lidar_cluster(lone[:, 2], 25.0, P, points_cam_m=lone).source == "mono"
    assert fuse_lidar_cluster(lone[:, 2], None, P, points_cam_m=lone) is None


def test_dbscan_matches_open3d():
    """The scipy fallback gives open3d's clusters (``dbscan`` itself is open3d when it is installed)."""
    o3d = pytest.importorskip("open3d", reason="open3d (the pointcloud extra) is not installed")
    rng = np.random.default_rng(4)
    pts = np.concatenate(
        [_cluster(c, n, rng, 0.15) for c, n in [((0, 0, 10), 30), ((3, 0, 10), 20), ((0, 0, 25), 40)]]
        + [rng.uniform(-10, 10, (15, 3)) + [0, 0, 40]]
    )
    ours = dbscan_scipy(pts, 0.6, 3)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    theirs = np.asarray(pcd.cluster_dbscan(eps=0.6, min_points=3))
    np.testing.assert_array_equal(dbscan(pts, 0.6, 3), theirs)
    assert ours.max() == theirs.max() == 2
    # same partition (cluster numbers may differ): a bijection between labels
    pairs = set(zip(ours.tolist(), theirs.tolist()))
    assert len(pairs) == len(set(ours.tolist())) == len(set(theirs.tolist()))
    assert (ours == -1).sum() == (theirs == -1).sum() >= 10


def test_ideal_reference_beats_lidar_median_on_boxes_with_background_points(sample20, tmp_path, monkeypatch):
    """The oracle returns each element's rendered depth; then the reference rule must pick the element's points.

    Stated margin, on the boxes that hold points of a surface behind the element: the reference
    rule's mean 3D error is at least 1 m below lidar-median's and its p90 at most a fifth of it,
    while lidar-median is off by more than 0.5 m on at least 3 of them. Where the element itself
    has LiDAR returns, no such box is off by more than 0.3 m with the reference rule. Where it has
    none (the realistic sample's walls close behind a small far sign), the rule may only take a
    surface within its tolerance of the reference: the error is at most that tolerance along the
    ray (the ray is at most 1.1x the z-depth inside CAM_FRONT's field of view) plus the same 0.3 m.
    On the realistic sample, seed 0: 34 such boxes (28 with returns on the element), mean 0.10 m
    against 6.1 m, p90 0.05 m against 21 m, 0.12 m at most where the element has returns, 2 boxes
    (no returns, a wall 1.4-1.6 m behind a sign at 39-44 m) over 0.5 m against 12 with lidar-median.
    """
    monkeypatch.setitem(BACKENDS, "truth-oracle", "test_depth_support:TruthDepth")
    errors = {}
    for method in ("reference", "lidar-median"):
        out = tmp_path / method
        cfg = load_config(
            None,
            {
                "out": str(out),
                "dataroot": str(sample20 / "nuscenes"),
                "openlanev2": str(sample20 / "openlanev2"),
                "depth": {"backend": "truth-oracle", "model": str(sample20 / "truth.parquet")},
                "fusion": {"method": method},
                "progress": False,
            },
        )
        run_job(cfg, log=lambda m: None)
        errors[method] = element_errors(out, sample20)
    truth = truth_rows(sample20)
    bg = [k for k in errors["reference"] if truth[k]["has_background_points"]]
    assert len(bg) >= 10, "the sample must hold boxes with background points"
    ref = np.array([errors["reference"][k] for k in bg])
    med = np.array([errors["lidar-median"][k] for k in bg])
    assert ref.mean() + 1.0 <= med.mean(), (ref.mean(), med.mean())
    assert np.percentile(ref, 90) <= 0.2 * np.percentile(med, 90)
    assert (med > 0.5).sum() >= 3
    own = np.array([truth[k]["num_lidar_hits"] > 0 for k in bg])
    assert own.sum() >= 10, "the sample must hold boxes with points on the element and behind it"
    assert ref[own].max() <= 0.3, ref[own]
    tolerance = np.array([max(P.tolerance_abs_m, P.tolerance_rel * truth[k]["depth_m"]) for k in bg])
    assert np.all(ref[~own] <= 1.1 * tolerance[~own] + 0.3), (ref[~own], tolerance[~own])


def test_none_backend_reports_boxes_without_lidar_support(sample6, tmp_path):
    out = tmp_path / "lidar-only"
    cfg = load_config(
        None,
        {
            "out": str(out),
            "dataroot": str(sample6 / "nuscenes"),
            "openlanev2": str(sample6 / "openlanev2"),
            "depth": {"backend": "none"},
            "fusion": {"method": "lidar-median"},
            "progress": False,
        },
    )
    run_job(cfg, log=lambda m: None)
    records = [r for r in read_frames(out) if r.status == "ok"]
    lifted = [te for r in records for te in r.tes]
    unlifted = [u for r in records for u in r.unlifted]
    assert lifted and unlifted
    assert all(te.depth_source == "lidar" and te.reference_depth_m is None and te.reference_source == "none" for te in lifted)
    assert all(u.num_lidar_points == 0 and u.reason == "no_lidar_support" for u in unlifted)
    assert all(r.num_tes == len(r.tes) for r in records)
    truth = truth_rows(sample6)
    in_frames = {r.frame_token for r in records}
    n_truth = sum(1 for (tok, _) in truth if tok in in_frames)
    assert len(lifted) + len(unlifted) == n_truth  # every box is either lifted or reported, none guessed
    report = evaluate(out, sample6 / "truth.parquet")
    assert report["unlifted"] == len(unlifted) and report["matched"] == len(lifted)
    # the method's rule needs a reference: refused up front with a way out
    proc = run_cli(
        "lift",
        "--dataroot",
        sample6 / "nuscenes",
        "--openlanev2",
        sample6 / "openlanev2",
        "--out",
        tmp_path / "x",
        "--depth-backend",
        "none",
        "--no-progress",
    )
    assert proc.returncode == 2 and "lidar-median" in proc.stderr


def test_fusion_option_on_the_command_line(sample6, tmp_path):
    out = tmp_path / "cluster"
    proc = run_cli(
        "lift",
        "--dataroot",
        sample6 / "nuscenes",
        "--openlanev2",
        sample6 / "openlanev2",
        "--out",
        out,
        "--fusion",
        "lidar-cluster",
        "--no-progress",
        check=True,
    )
    assert "labelled 6 frame(s)" in proc.stdout
    cfg = json.loads((out / "config.json").read_text())["config"]
    assert cfg["fusion"]["method"] == "lidar-cluster"
    tes = [te for r in read_frames(out) for te in r.tes]
    assert any(te.depth_source == "lidar" for te in tes) and any(te.depth_source == "mono" for te in tes)
    assert all(te.num_support_points <= te.num_lidar_points for te in tes)
    bad = run_cli(
        "lift",
        "--dataroot",
        sample6 / "nuscenes",
        "--openlanev2",
        sample6 / "openlanev2",
        "--out",
        tmp_path / "y",
        "--fusion",
        "nearest",
        "--no-progress",
    )
    assert bad.returncode == 2 and "unknown fusion method 'nearest'" in bad.stderr
