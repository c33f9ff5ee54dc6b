"""The hold-out-style check of the NAVSIM lift: a generated log with nuPlan-like lens distortion and a
non-identity lidar2ego, elements at known positions, lifted from a boxes file with pipelines/navsim.yaml."""

import pickle
from pathlib import Path

import navsim_fixture as nf
import numpy as np
import pytest
from conftest import run_cli

from te_label.io.shards.reader import read_table

REPO = Path(__file__).resolve().parents[1]


def _lift(ho: nf.HoldoutLog, out: Path):
    proc = run_cli(
        "run",
        "--pipeline",
        REPO / "pipelines" / "navsim.yaml",
        "--dataroot",
        ho.root,
        "--boxes",
        ho.boxes,
        "--out",
        out,
        "--no-progress",
        "--no-aggregate",
        check=True,
    )
    errors = {}
    for r in read_table(out).to_pylist():
        assert r["status"] == "ok", r["error"]
        for te in r["tes"]:
            errors[te["te_id"]] = (
                te["depth_source"],
                float(np.linalg.norm(np.array(te["center_ego_m"]) - ho.truth_ego[te["te_id"]])),
            )
    assert set(errors) == set(ho.truth_ego)  # every box lifted
    return errors, proc


def _lidar_errors(errors):
    return np.array([e for source, e in errors.values() if source == "lidar"])


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("holdout")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TE_LABEL_CACHE_DIR", str(tmp / "cache"))  # the NAVSIM index cache of these runs
        yield _runs(tmp)


def _runs(tmp):
    distorted = nf.write_holdout_log(tmp / "distorted")
    pinhole = nf.write_holdout_log(tmp / "pinhole", distortion=None)
    return distorted, _lift(distorted, tmp / "run-d"), _lift(pinhole, tmp / "run-p"), tmp


def test_lidar_supported_elements_land_within_5_cm(runs):
    distorted, (err_d, proc), (err_p, _), _ = runs
    assert "detect stage is dropped" in proc.stderr and "lidar2ego is not the identity" in proc.stderr
    lid_d, lid_p = _lidar_errors(err_d), _lidar_errors(err_p)
    supported = sum(distorted.has_lidar.values())
    assert len(lid_d) == supported == len(lid_p) > 40  # every element with LiDAR on its face keeps it, also near the corners
    print(
        f"distorted: n={len(lid_d)} median={np.median(lid_d):.4f} p90={np.percentile(lid_d, 90):.4f} "
        f">0.5 m={np.mean(lid_d > 0.5):.3f}; pinhole: median={np.median(lid_p):.4f} p90={np.percentile(lid_p, 90):.4f}"
    )
    assert np.median(lid_d) <= 0.05 and np.percentile(lid_d, 90) <= 0.05
    assert np.mean(lid_d > 0.5) <= np.mean(lid_p > 0.5)
    # the others get the size prior, solved on the distorted boxes: their faces are the prior's size here
    mono_d = np.array([e for source, e in err_d.values() if source == "mono"])
    assert len(mono_d) == len(err_d) - supported and np.median(mono_d) <= 0.05


def test_ignoring_the_distortion_would_fail_the_check(runs):
    """The control: the same images and boxes, but the pickle's coefficients zeroed (the old pinhole reading)."""
    distorted, (err_d, _), _, tmp = runs
    pkl = distorted.root / "navsim_logs" / nf.SPLIT / f"{nf.HOLDOUT_LOG}.pkl"
    frames = pickle.loads(pkl.read_bytes())
    for f in frames:
        for cam in f["cams"].values():
            cam["distortion"] = np.zeros(5)
    blind_root = tmp / "blind"
    import shutil

    shutil.copytree(distorted.root, blind_root)
    (blind_root / "navsim_logs" / nf.SPLIT / pkl.name).write_bytes(pickle.dumps(frames))
    blind = nf.HoldoutLog(blind_root, blind_root / "boxes.jsonl", distorted.truth_ego, distorted.has_lidar)
    err_b, _ = _lift(blind, tmp / "run-b")
    lid_b = _lidar_errors(err_b)
    assert len(lid_b) < 0.7 * len(_lidar_errors(err_d))  # LiDAR support lost towards the borders
    assert np.median(lid_b) > 0.05


def test_workers_label_the_same_from_the_lazy_loader(runs):
    """Two worker processes, each reading the frame dicts it needs from the pickles: the same rows as one."""
    distorted, _, _, tmp = runs
    out = tmp / "run-j2"
    run_cli(
        "run",
        "--pipeline",
        REPO / "pipelines" / "navsim.yaml",
        "--dataroot",
        distorted.root,
        "--boxes",
        distorted.boxes,
        "--out",
        out,
        "--no-progress",
        "--no-aggregate",
        "--workers",
        "2",
        check=True,
    )
    one = read_table(tmp / "run-d").to_pylist()
    two = read_table(out).to_pylist()
    assert [r["frame_token"] for r in two] == [r["frame_token"] for r in one]
    assert [r["tes"] for r in two] == [r["tes"] for r in one]


def test_an_unwritable_index_cache_only_costs_time(tmp_path):
    from te_label.io.datasets.navsim import NavsimAdapter

    ho = nf.write_holdout_log(tmp_path / "d", frames=2, per_frame=2)
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("x")
    a = NavsimAdapter(ho.root, index_cache=blocker / "navsim-index")
    b = NavsimAdapter(ho.root, index_cache=blocker / "navsim-index")
    assert a.index_pickles_read == b.index_pickles_read == 1 and a.frame_keys() == b.frame_keys()
    assert b.load_frame(b.frame_keys()[0]).camera("CAM_F0").camera.distortion is not None
