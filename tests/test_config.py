import pytest

from te_label.foundation.errors import ConfigError
from te_label.pipeline.config import load_config


def _yaml(tmp_path, text):
    p = tmp_path / "p.yaml"
    p.write_text(text)
    return p


def test_cli_overrides_yaml_and_nested_sections(tmp_path):
    p = _yaml(tmp_path, "dataroot: /a\nopenlanev2: /o\nframes_per_shard: 7\nfusion: {tolerance_rel: 0.3}\n")
    cfg = load_config(p, {"out": "/x", "frames_per_shard": 9, "fusion": {"band_m": 0.2}, "limit": None})
    assert cfg.frames_per_shard == 9  # the command line wins
    assert cfg.fusion.tolerance_rel == 0.3 and cfg.fusion.band_m == 0.2  # merged, not replaced
    assert cfg.dataroot == "/a"


def test_unknown_option_is_an_error(tmp_path):
    p = _yaml(tmp_path, "dataroot: /a\nopenlanev2: /o\nfusion: {tolerance: 0.3}\n")
    with pytest.raises(ConfigError, match="unknown option.*tolerance"):
        load_config(p, {"out": "/x"})


def test_boxes_file_selects_the_boxes_source():
    cfg = load_config(None, {"out": "/x", "dataroot": "/d", "boxes": "/b.jsonl"})
    assert cfg.box_source == "boxes"


def test_missing_box_source_is_explained():
    with pytest.raises(ConfigError, match="--openlanev2"):
        load_config(None, {"out": "/x", "dataroot": "/d"})


def test_hash_ignores_paths_but_not_method(tmp_path):
    a = load_config(None, {"out": "/x", "dataroot": "/d", "openlanev2": "/o"})
    b = load_config(None, {"out": "/y", "dataroot": "/e", "openlanev2": "/p", "progress": False})
    c = load_config(None, {"out": "/x", "dataroot": "/d", "openlanev2": "/o", "fusion": {"tolerance_rel": 0.5}})
    assert a.config_hash() == b.config_hash() != c.config_hash()


def test_shipped_pipeline_loads():
    cfg = load_config("pipelines/nuscenes.yaml", {"out": "/x", "dataroot": "/d", "openlanev2": "/o"})
    assert cfg.cameras == ("CAM_FRONT",) and cfg.depth.backend == "size-prior"


def test_all_none_section_from_the_command_line_keeps_defaults():
    cfg = load_config(None, {"out": "/x", "dataroot": "/d", "openlanev2": "/o", "depth": {"backend": None}, "fusion": {}})
    assert cfg.depth.backend == "size-prior" and cfg.fusion.method == "robust"


def test_hash_ignores_how_a_model_runs_but_not_what_it_is():
    base = {"out": "/x", "dataroot": "/d", "box_source": "detector", "stages": ["detect", "lift"]}
    a = load_config(None, base)
    same = [load_config(None, {**base, "detect": d}) for d in ({"batch": 8}, {"decode_workers": 4}, {"device": "auto"})]
    other = [load_config(None, {**base, "detect": d}) for d in ({"model": "m.pt"}, {"imgsz": 640}, {"conf": 0.5})]
    assert all(s.config_hash() == a.config_hash() for s in same)
    assert len({a.config_hash(), *(o.config_hash() for o in other)}) == 4
    assert a.detect.model is None  # the built-in detector, chosen when the detector opens


def test_the_box_centre_error_changes_the_hash_only_when_set():
    # added after runs existed: a run that does not set it keeps its hash (and resumes)
    base = {"out": "/x", "dataroot": "/d", "openlanev2": "/o"}
    a = load_config(None, base)
    zero = load_config(None, {**base, "fusion": {"box_center_sigma_rel": 0.0}})
    set_ = load_config(None, {**base, "fusion": {"box_center_sigma_rel": 0.03}})
    assert "box_center_sigma_rel" not in a.hashed_dict()["fusion"]
    assert a.config_hash() == zero.config_hash() != set_.config_hash()
    det = load_config("pipelines/detect.yaml", {"out": "/x", "dataroot": "/d"})
    assert det.fusion.box_center_sigma_rel == 0.03
