"""`te-label corrupt`: severity 0 reproduces the input; at given severities the changed fractions match."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import run_cli
from consume_common import labelled_sample20

from te_label.foundation.errors import OutputError
from te_label.io.shards.reader import read_shard_metadata, read_table, shard_files
from te_label.runs.corrupt import INJECTED_PREFIX, CorruptionSpec, CorruptionTable, corrupt_run, fit_rigid


@pytest.fixture(scope="module")
def run_dir(sample20, tmp_path_factory):
    return labelled_sample20(sample20, tmp_path_factory)


def _by_frame(folder):
    return {r["frame_token"]: r for r in read_table(folder).to_pylist()}


def test_severity_zero_reproduces_the_input(run_dir, tmp_path):
    out = tmp_path / "c0"
    run_cli("corrupt", run_dir, out, "--seed", "3", check=True)
    a, b = shard_files(run_dir), shard_files(out)
    assert [p.name for p in a] == [p.name for p in b]
    for pa_, pb in zip(a, b):
        ta, tb = pq.read_table(pa_), pq.read_table(pb)
        assert ta.schema.remove_metadata() == tb.schema.remove_metadata()
        assert ta.replace_schema_metadata(None).equals(tb.replace_schema_metadata(None))
        meta = read_shard_metadata(pb)
        assert json.loads(meta["corruption"]) == {"depth_noise": 0.0, "drop": 0.0, "false_positives": 0.0, "seed": 3}
        assert meta["source_config_hash"] == read_shard_metadata(pa_)["config_hash"] != meta["config_hash"]
    comp = read_table(sorted((out / "corruption").glob("*.parquet"))).to_pylist()
    assert len(comp) == 20 and all(not (r["dropped_te_ids"] or r["noised_te_ids"] or r["injected_te_ids"]) for r in comp)
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["config"]["dataroot"] == json.loads((run_dir / "config.json").read_text())["config"]["dataroot"]


def test_changed_fractions_match_the_severities(run_dir, tmp_path):
    src = _by_frame(run_dir)
    n = sum(r["num_tes"] for r in src.values())
    out = tmp_path / "c1"
    proc = run_cli(
        "corrupt", run_dir, out, "--drop", "0.25", "--false-positives", "0.2", "--depth-noise", "0.1", "--seed", "7", check=True
    )
    got = _by_frame(out)
    assert got.keys() == src.keys()
    k_drop, k_fp = round(0.25 * n), round(0.2 * n)
    real_in = {(t, te["te_id"]) for t, r in src.items() for te in r["tes"]}
    real_out = {(t, te["te_id"]) for t, r in got.items() for te in r["tes"] if not te["te_id"].startswith(INJECTED_PREFIX)}
    injected = [(t, te) for t, r in got.items() for te in r["tes"] if te["te_id"].startswith(INJECTED_PREFIX)]
    assert real_out <= real_in and len(real_in - real_out) == k_drop  # exactly round(P * N) dropped
    assert len(injected) == k_fp and len({te["te_id"] for _, te in injected}) == k_fp
    assert all(got[t]["status"] == "ok" for t, _ in injected)
    assert all(r["num_tes"] == len(r["tes"]) for r in got.values())
    assert f"{k_drop} dropped" in proc.stdout and f"{k_fp} injected" in proc.stdout

    # depth noise: every kept element moved along its ray by s = depth'/depth, with std(s - 1) close to 0.1
    factors = []
    for t, r in got.items():
        before = {te["te_id"]: te for te in src[t]["tes"]}
        for te in r["tes"]:
            if te["te_id"].startswith(INJECTED_PREFIX):
                continue
            b = before[te["te_id"]]
            s = te["depth_m"] / b["depth_m"]
            factors.append(s)
            np.testing.assert_allclose(te["center_cam_m"], np.multiply(b["center_cam_m"], s), rtol=1e-9)
            assert te["box"] == b["box"] and te["reference_depth_m"] == b["reference_depth_m"]
    factors = np.array(factors)
    assert len(factors) == n - k_drop and np.all(factors != 1.0)
    assert abs(np.std(factors - 1) - 0.1) < 0.03 and abs(np.mean(factors - 1)) < 0.03

    # the corruption table says what was done, frame by frame
    comp = {r["frame_token"]: r for r in read_table(sorted((out / "corruption").glob("*.parquet"))).to_pylist()}
    assert sum(len(r["dropped_te_ids"]) for r in comp.values()) == k_drop
    assert sum(len(r["injected_te_ids"]) for r in comp.values()) == k_fp
    for t, te in injected:
        k = comp[t]["injected_te_ids"].index(te["te_id"])
        tpl_frame, tpl_id = comp[t]["injected_from"][k].split("/")
        tpl = next(x for x in src[tpl_frame]["tes"] if x["te_id"] == tpl_id)
        assert {k_: v for k_, v in te.items() if k_ != "te_id"} == {k_: v for k_, v in tpl.items() if k_ != "te_id"}
    for t, r in comp.items():
        for tid, f in zip(r["noised_te_ids"], r["depth_factors"]):
            te = next(x for x in got[t]["tes"] if x["te_id"] == tid)
            assert te["depth_m"] == pytest.approx(f * next(x for x in src[t]["tes"] if x["te_id"] == tid)["depth_m"])
    assert json.loads((out / "corruption.json").read_text())["camera_center_fits"] == {"(log, camera)": n - k_drop}

    # deterministic for a seed; another seed draws differently
    again = tmp_path / "c2"
    corrupt_run(run_dir, again, CorruptionSpec(depth_noise=0.1, drop=0.25, false_positives=0.2, seed=7))
    assert read_table(again).equals(read_table(out))
    other = tmp_path / "c3"
    corrupt_run(run_dir, other, CorruptionSpec(drop=0.25, seed=8))
    assert read_table(other).column("tes").to_pylist() != read_table(out).column("tes").to_pylist()


def test_noised_centers_stay_on_their_pixels(run_dir, sample20, tmp_path):
    """A noised center still projects onto its box center with the dataset's own calibration."""
    from te_label.io.datasets.nuscenes import NuScenesAdapter

    out = tmp_path / "c"
    corrupt_run(run_dir, out, CorruptionSpec(depth_noise=0.2, seed=1))
    adapter = NuScenesAdapter(sample20 / "nuscenes")
    keys = {k.frame_token: k for k in adapter.frame_keys()}
    checked = 0
    for r in read_table(out).to_pylist():
        if not r["tes"]:
            continue
        frame = adapter.load_frame(keys[r["frame_token"]])
        cam = frame.camera("CAM_FRONT").camera
        for te in r["tes"]:
            p_cam = cam.ego_SE3_cam.inverse().transform_points(np.array(te["center_ego_m"]))
            np.testing.assert_allclose(p_cam, te["center_cam_m"], atol=1e-6)
            uv, _ = cam.project_cam(p_cam)
            np.testing.assert_allclose(uv[0], [te["center_u_px"], te["center_v_px"]], atol=1e-6)
            if te["center_lidar_m"] is not None:  # the LiDAR center moved with it (rotation fitted across frames)
                p_lidar = frame.cam_SE3_lidar("CAM_FRONT").inverse().transform_points(p_cam)
                np.testing.assert_allclose(te["center_lidar_m"], p_lidar, atol=0.05)
            checked += 1
    assert checked > 50


def test_rigid_fit_and_bad_options(run_dir, tmp_path):
    rng = np.random.default_rng(0)
    a = rng.normal(size=(10, 3)) * 10
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    r = q * np.sign(np.linalg.det(q))
    r_fit, t_fit, resid = fit_rigid(a, a @ r.T + [1.0, 2.0, 3.0])
    np.testing.assert_allclose(r_fit, r, atol=1e-9)
    np.testing.assert_allclose(t_fit, [1, 2, 3], atol=1e-9)
    assert resid < 1e-9 and fit_rigid(a[:2], a[:2]) is None
    assert CorruptionTable.name == "corruption"
    proc = run_cli("corrupt", run_dir, tmp_path / "x", "--drop", "1.5")
    assert proc.returncode == 2 and "--drop is a fraction" in proc.stderr
    with pytest.raises(OutputError, match="must differ"):
        corrupt_run(run_dir, run_dir, CorruptionSpec())
    corrupt_run(run_dir, tmp_path / "y", CorruptionSpec(false_positives=0.5))
    with pytest.raises(OutputError, match="already holds an injected element"):
        corrupt_run(tmp_path / "y", tmp_path / "z", CorruptionSpec(drop=0.1))
    with pytest.raises(OutputError, match="already holds shards"):
        corrupt_run(run_dir, tmp_path / "y", CorruptionSpec())


def test_checked_in_corruption_schema_matches_the_record():
    from pathlib import Path

    from te_label.foundation.records.arrow import schema_of, schema_to_json

    path = Path(__file__).resolve().parents[1] / "schemas" / "corruption.v1.json"
    expect = {
        "table": CorruptionTable.name,
        "schema_version": CorruptionTable.schema_version,
        **schema_to_json(schema_of(CorruptionTable.record_type)),
    }
    assert json.loads(path.read_text()) == expect, "the corruption record changed: rewrite schemas/corruption.v1.json"
